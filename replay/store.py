"""The LMDB replay store: `ReplayWriter` (the daemon, its only writer) and `ReplayReader` (any process).

Samples are keyed by (robot_id, seq), so a re-sent sample is stored once. Writes go in
transactions of `batch_samples` (one fsync each); the map doubles whenever it fills; readers in
other processes adopt the new size on `MapResizedError` (docs/libraries.md §3). The layout is
in layout.py, the eviction policy in eviction.py.
"""

from __future__ import annotations

import logging
import os
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import lmdb
import numpy as np

from core.errors import ReplayError, SampleError
from core.malloc import keep_freed_memory
from replay import codec
from replay.config import ReplayConfig
from replay.eviction import EvictionPolicy, Member
from replay.layout import STATE_KEY, Entry, State, from_u64, open_env, region_key, sample_key, split_key, u64
from replay.schema import Sample
from replay.validate import refusal

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Encoded:
    """A Sample's codec bytes and what the store indexes it by, so that what arrived on the bus is stored without
    encoding again. The decoded arrays are not kept: the store needs none of them, and a batch of 32 would hold
    27 MiB of them until it commits."""

    robot_id: str
    seq: int
    stamp_ns: int
    region: str
    blob: bytes  # codec bytes of the Sample
    crc32: int  # zlib.crc32 of blob

    @classmethod
    def of(cls, sample: Sample) -> Encoded:
        """Encode a sample."""
        return cls._of(sample, codec.encode(sample))

    @classmethod
    def parse(cls, blob: bytes) -> Encoded:
        """Decode bytes that must hold a sensible Sample (raises CodecError; SampleError, a CodecError, when it
        decodes and breaks a rule of replay/validate.py)."""
        blob = bytes(blob)
        sample = codec.decode(blob, Sample)
        if (why := refusal(sample)) is not None:
            raise SampleError(why.reason, why.detail)
        return cls._of(sample, blob)

    @classmethod
    def _of(cls, s: Sample, blob: bytes) -> Encoded:
        # the CRC right after the codec pass, while the bytes are still in the CPU cache
        return cls(s.robot_id, s.seq, s.stamp_ns, s.region, blob, zlib.crc32(blob))


class ReplayWriter:
    """Appends samples to the store at `path`, evicting to stay within capacity."""

    def __init__(self, path: Path, cfg: ReplayConfig, rng: np.random.Generator | None = None) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        keep_freed_memory()
        self._env, self._dbs = open_env(self.path, readonly=False, map_size=cfg.initial_map_mib << 20)
        self._batch = cfg.batch_samples
        # without the reservoir the recent tier is the whole capacity: FIFO (the continual-learning ablation)
        self._policy = EvictionPolicy(cfg.capacity_samples, int(cfg.capacity_gib * 2**30),
                                      cfg.recent_share if cfg.reservoir else 1.0,
                                      cfg.region_floor_samples if cfg.reservoir else 0)
        self._rng = rng if rng is not None else np.random.default_rng()
        self._env.reader_check()  # clear read slots that dead readers left behind
        with self._env.begin(write=True) as txn:
            blob = txn.get(STATE_KEY, db=self._dbs["meta"])
            if blob is None:
                txn.put(STATE_KEY, State().pack(), db=self._dbs["meta"])  # a new store
            else:
                State.unpack(blob, self.path)  # refuses a store of another schema version

    def append(self, items: Sequence[Encoded]) -> list[bool | None]:
        """Store samples; per item True if newly stored, False if the same bytes were already there, None (a
        conflict, nothing written) if another sample holds its (robot_id, seq)."""
        stored: list[bool | None] = []
        for i in range(0, len(items), self._batch):
            stored += self._commit(items[i : i + self._batch])
        return stored

    def stats(self) -> dict[str, Any]:
        """Counts, size, oldest and newest sample, per robot and per region (JSON-ready)."""
        with self._env.begin() as txn:
            return summary(txn, self._dbs, self.path)

    def close(self) -> None:
        """Close the environment (committed data is already on disk)."""
        self._env.close()

    def _commit(self, chunk: Sequence[Encoded]) -> list[bool | None]:
        while True:
            try:
                with self._env.begin(write=True) as txn:
                    view = _WriteView(txn, self._dbs, self.path)
                    stored = []
                    for item in chunk:
                        stored.append(view.insert(item))
                        self._policy.enforce(view, self._rng)
                    view.save()
                return stored
            except lmdb.MapFullError:
                self._grow()  # the txn is already aborted: grow and redo it whole (docs/libraries.md §3)
            except lmdb.BadValsizeError as e:  # a key over LMDB's limit: that sample's fault, not the disk's
                raise SampleError("bad_key", f"LMDB refused a key of this batch: {e}") from None
            except lmdb.Error as e:
                raise ReplayError(f"cannot write the replay store at {self.path}: {e}") from None

    def _grow(self) -> None:
        size = self._env.info()["map_size"] * 2
        self._env.set_mapsize(size)
        log.info("replay store map grown to %.1f GiB", size / 2**30)


def summary(txn: lmdb.Transaction, dbs: dict, path: Path) -> dict[str, Any]:
    """What `dslp-replay stats` and the daemon's stats queryable show, read in one transaction."""
    st = State.unpack(txn.get(STATE_KEY, db=dbs["meta"]), path)
    ends = {}
    cur = txn.cursor(db=dbs["order"])
    for name, move in (("oldest", cur.first), ("newest", cur.last)):
        if move():
            entry = Entry.unpack(bytes(txn.get(bytes(cur.value()), db=dbs["entries"])))
            ends[name] = {"key": list(split_key(bytes(cur.value()))), "stamp_ns": entry.stamp_ns}
    return {
        "path": str(path), "schema": st.schema, "count": st.count, "bytes": st.bytes,
        "recent_count": st.recent_count, "inserted": st.inserted, "duplicates": st.duplicates,
        "conflicts": st.conflicts, "evicted": st.evicted, "oldest": ends.get("oldest"), "newest": ends.get("newest"),
        "robots": {r: {"count": c, "max_seq": m} for r, (c, m) in st.robots.items()},
        "regions": st.regions,
    }


class _WriteView:
    """The store inside one write transaction: inserts, and the `Holdings` the eviction policy works on."""

    def __init__(self, txn: lmdb.Transaction, dbs: dict, path: Path) -> None:
        self._txn, self._dbs = txn, dbs
        self._state = State.unpack(txn.get(STATE_KEY, db=dbs["meta"]), path)

    count = property(lambda self: self._state.count)
    bytes = property(lambda self: self._state.bytes)
    recent_count = property(lambda self: self._state.recent_count)
    graduated = property(lambda self: self._state.graduated)

    def insert(self, item: Encoded) -> bool | None:
        """Put one sample into every index; nothing is written if its key is already stored: False when the
        stored bytes are the same (a re-send), None when they differ (a conflict: another sender's sample)."""
        st, txn = self._state, self._txn
        key = sample_key(item.robot_id, item.seq)
        if (old := txn.get(key, db=self._dbs["entries"])) is not None:
            held = Entry.unpack(bytes(old))
            if (held.nbytes, held.crc32) != (len(item.blob), item.crc32):
                st.conflicts += 1
                return None
            st.duplicates += 1
            return False
        entry = Entry(st.next_insert, st.count, item.region, len(item.blob), item.crc32, item.stamp_ns)
        txn.put(key, item.blob, db=self._dbs["samples"])
        txn.put(key, entry.pack(), db=self._dbs["entries"])
        txn.put(u64(entry.insert_no), key, db=self._dbs["order"])
        txn.put(u64(entry.slot), key, db=self._dbs["slots"])
        txn.put(region_key(item.region, key), b"", db=self._dbs["regions"])
        st.next_insert += 1
        st.count += 1
        st.recent_count += 1
        st.inserted += 1
        st.bytes += entry.nbytes
        st.regions[item.region] = st.regions.get(item.region, 0) + 1
        robot = st.robots.setdefault(item.robot_id, [0, item.seq])
        robot[0], robot[1] = robot[0] + 1, max(robot[1], item.seq)
        return True

    def save(self) -> None:
        """Write the counters back (before the transaction commits)."""
        self._txn.put(STATE_KEY, self._state.pack(), db=self._dbs["meta"])

    def region_count(self, region: str) -> int:
        """Samples of `region` stored now."""
        return self._state.regions.get(region, 0)

    def graduate(self) -> Member:
        """Move the oldest sample of the recent tier into the reservoir."""
        cur = self._txn.cursor(db=self._dbs["order"])
        if not cur.set_range(u64(self._state.recent_head)):
            raise ReplayError("replay store indexes disagree (no recent tier): run `dslp-replay verify`")
        key = bytes(cur.value())
        self._state.recent_head = from_u64(bytes(cur.key())) + 1
        self._state.recent_count -= 1
        self._state.graduated += 1
        return Member(key, self._entry(key).region)

    def random_reservoir_member(self, rng: np.random.Generator) -> Member | None:
        """A uniform draw over all slots; None when it lands in the recent tier."""
        key = bytes(self._txn.get(u64(int(rng.integers(self._state.count))), db=self._dbs["slots"]))
        entry = self._entry(key)
        return Member(key, entry.region) if entry.insert_no < self._state.recent_head else None

    def reservoir_members(self) -> Iterator[Member]:
        """Every reservoir member, oldest first."""
        for no, key in self._txn.cursor(db=self._dbs["order"]):
            if from_u64(bytes(no)) >= self._state.recent_head:
                return
            yield Member(bytes(key), self._entry(bytes(key)).region)

    def evict(self, key: bytes) -> None:
        """Delete a sample from every index; the last slot moves into its slot so slots stay dense."""
        txn, dbs, st = self._txn, self._dbs, self._state
        entry = self._entry(key)
        last = st.count - 1
        if entry.slot != last:
            moved = bytes(txn.get(u64(last), db=dbs["slots"]))
            txn.put(u64(entry.slot), moved, db=dbs["slots"])
            txn.put(moved, replace(self._entry(moved), slot=entry.slot).pack(), db=dbs["entries"])
        txn.delete(u64(last), db=dbs["slots"])
        for db, k in (("samples", key), ("entries", key), ("order", u64(entry.insert_no)),
                      ("regions", region_key(entry.region, key))):
            txn.delete(k, db=dbs[db])
        st.count -= 1
        st.bytes -= entry.nbytes
        st.evicted += 1
        st.recent_count -= entry.insert_no >= st.recent_head
        st.regions[entry.region] -= 1
        if not st.regions[entry.region]:
            del st.regions[entry.region]
        st.robots[split_key(key)[0]][0] -= 1

    def _entry(self, key: bytes) -> Entry:
        return Entry.unpack(self._txn.get(key, db=self._dbs["entries"]))


class ReplayReader:
    """Read-only access to a store from any process; opens on first use, once per process.

    Pickles as its path, so each DataLoader worker opens its own handle (docs/libraries.md §3).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._env: lmdb.Environment | None = None
        self._dbs: dict = {}
        self._pid = 0

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"])

    def __len__(self) -> int:
        return self.state().count

    def get(self, i: int) -> Sample:
        """The sample in slot i (0 <= i < len): uniform random access for the learner."""

        def read(txn: lmdb.Transaction) -> Sample:
            key = txn.get(u64(i), db=self._dbs["slots"]) if i >= 0 else None
            if key is None:
                raise IndexError(f"replay index {i} is out of range")
            return codec.decode(txn.get(bytes(key), db=self._dbs["samples"]), Sample)

        return self._read(read)

    def load(self, robot_id: str, seq: int) -> Sample:
        """The sample (robot_id, seq); KeyError if it is not stored."""

        def read(txn: lmdb.Transaction) -> Sample:
            blob = txn.get(sample_key(robot_id, seq), db=self._dbs["samples"])
            if blob is None:
                raise KeyError(f"sample ({robot_id}, {seq}) is not in the replay store")
            return codec.decode(blob, Sample)  # copies out of the map: arrays stay valid after the txn

        return self._read(read)

    def region_keys(self, region: str) -> list[tuple[str, int]]:
        """(robot_id, seq) of every sample of `region`."""
        prefix = region.encode() + b"\0"

        def read(txn: lmdb.Transaction) -> list[tuple[str, int]]:
            cur = txn.cursor(db=self._dbs["regions"])
            keys = []
            if cur.set_range(prefix):
                for k in cur.iternext(values=False):
                    if not bytes(k).startswith(prefix):
                        break
                    keys.append(split_key(bytes(k)[len(prefix):]))
            return keys

        return self._read(read)

    def newest_keys(self, n: int) -> list[tuple[str, int]]:
        """(robot_id, seq) of the newest n samples, newest first."""

        def read(txn: lmdb.Transaction) -> list[tuple[str, int]]:
            cur = txn.cursor(db=self._dbs["order"])
            keys: list[tuple[str, int]] = []
            if cur.last():
                for key in cur.iterprev(keys=False):
                    if len(keys) == n:
                        break
                    keys.append(split_key(bytes(key)))
            return keys

        return self._read(read)

    def state(self) -> State:
        """The store's counters, per-region and per-robot counts."""
        return self._read(lambda txn: State.unpack(txn.get(STATE_KEY, db=self._dbs["meta"]), self.path))

    def stats(self) -> dict[str, Any]:
        """Counts, size, oldest and newest sample, per robot and per region (JSON-ready)."""
        return self._read(lambda txn: summary(txn, self._dbs, self.path))

    def close(self) -> None:
        """Close this process's handle."""
        if self._env is not None and self._pid == os.getpid():
            _release(self.path)
        self._env = None

    def _read(self, fn: Callable[[lmdb.Transaction], T]) -> T:
        env = self._open()
        try:
            with env.begin(buffers=True) as txn:
                return fn(txn)
        except lmdb.MapResizedError:
            env.set_mapsize(0)  # the writer grew the map: adopt its size and retry (docs/libraries.md §3)
            with env.begin(buffers=True) as txn:
                return fn(txn)

    def _open(self) -> lmdb.Environment:
        if self._env is None:
            keep_freed_memory()
            self._env, self._dbs = _acquire(self.path)
            self._pid = os.getpid()
        elif self._pid != os.getpid():
            raise ReplayError(f"ReplayReader of {self.path} was opened in process {self._pid} and used in "
                              f"forked process {os.getpid()}: open it in each worker, not before forking")
        return self._env


# LMDB allows one handle per path and process (docs/libraries.md §3): readers of the same store in one process
# (the trainer's, a loader running in-process, the validator) share it, counted.
_READ_ENVS: dict[tuple[str, int], list] = {}


def _acquire(path: Path) -> tuple[lmdb.Environment, dict]:
    key = (str(Path(path).resolve()), os.getpid())
    if key not in _READ_ENVS:
        _READ_ENVS[key] = [*open_env(path, readonly=True), 0]
    entry = _READ_ENVS[key]
    entry[2] += 1
    return entry[0], entry[1]


def _release(path: Path) -> None:
    key = (str(Path(path).resolve()), os.getpid())
    entry = _READ_ENVS.get(key)
    if entry is None:
        return
    entry[2] -= 1
    if entry[2] <= 0:
        entry[0].close()
        del _READ_ENVS[key]
