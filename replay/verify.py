"""`dslp-replay verify`: a full scan of a replay store; every record decodes and makes sense, indexes and counts
agree."""

from __future__ import annotations

import logging
import zlib
from collections import Counter
from pathlib import Path

import lmdb

from core.errors import CodecError, ReplayError
from replay import codec
from replay.layout import STATE_KEY, Entry, State, from_u64, open_env, region_key, split_key
from replay.schema import Sample
from replay.validate import refusal

log = logging.getLogger(__name__)

_MAX_LISTED = 20  # problems listed per check before the rest are only counted


def verify(path: Path) -> list[str]:
    """Every problem found in the store at `path` (empty when it is sound); one read transaction."""
    env, dbs = open_env(Path(path), readonly=True)
    try:
        with env.begin(buffers=True) as txn:
            return _Scan(txn, dbs, Path(path)).run()
    except lmdb.Error as e:
        raise ReplayError(f"cannot read the replay store at {path}: {e}") from None
    finally:
        env.close()


class _Scan:
    """One pass over every database of the store."""

    def __init__(self, txn: lmdb.Transaction, dbs: dict, path: Path) -> None:
        self._txn, self._dbs, self._path = txn, dbs, path
        self.problems: list[str] = []
        self._listed: Counter[str] = Counter()

    def run(self) -> list[str]:
        """Check records, then indexes, then counters."""
        state = State.unpack(self._txn.get(STATE_KEY, db=self._dbs["meta"]), self._path)
        entries = {bytes(k): Entry.unpack(bytes(v)) for k, v in self._txn.cursor(db=self._dbs["entries"])}
        self._check_samples(entries)
        self._check_indexes(entries)
        self._check_state(state, entries)
        return self.problems

    def _problem(self, check: str, text: str) -> None:
        self._listed[check] += 1
        if self._listed[check] <= _MAX_LISTED:
            self.problems.append(f"{check}: {text}")
        elif self._listed[check] == _MAX_LISTED + 1:
            self.problems.append(f"{check}: more problems of this kind not listed")

    def _check_samples(self, entries: dict[bytes, Entry]) -> None:
        seen = set()
        for k, blob in self._txn.cursor(db=self._dbs["samples"]):
            key = bytes(k)
            seen.add(key)
            entry = entries.get(key)
            if entry is None:
                self._problem("samples", f"{split_key(key)} has no index entry")
                continue
            if len(blob) != entry.nbytes or zlib.crc32(blob) != entry.crc32:
                self._problem("samples", f"{split_key(key)}: bytes differ from those stored (CRC-32)")
            try:
                s = codec.decode(blob, Sample)
            except CodecError as e:
                self._problem("samples", f"{split_key(key)} does not decode: {e}")
                continue
            if (why := refusal(s)) is not None:  # the daemon's rules: a store older than them may hold such
                self._problem("samples", f"{split_key(key)} is refused ({why.reason}): {why.detail}")
            if (s.robot_id, s.seq, s.region, s.stamp_ns) != (*split_key(key), entry.region, entry.stamp_ns):
                self._problem("samples", f"{split_key(key)} holds sample ({s.robot_id}, {s.seq}) of region "
                                         f"{s.region!r}; the index says region {entry.region!r}")
        for key in entries.keys() - seen:
            self._problem("entries", f"{split_key(key)} is indexed but not stored")

    def _check_indexes(self, entries: dict[bytes, Entry]) -> None:
        order = {from_u64(bytes(k)): bytes(v) for k, v in self._txn.cursor(db=self._dbs["order"])}
        if order != {e.insert_no: k for k, e in entries.items()}:
            self._problem("order", f"insertion index ({len(order)} rows) disagrees with the entries")
        slots = {from_u64(bytes(k)): bytes(v) for k, v in self._txn.cursor(db=self._dbs["slots"])}
        if slots != {e.slot: k for k, e in entries.items()} or set(slots) != set(range(len(entries))):
            self._problem("slots", f"slot index ({len(slots)} rows) is not dense over {len(entries)} entries")
        regions = {bytes(k) for k in self._txn.cursor(db=self._dbs["regions"]).iternext(values=False)}
        if regions != {region_key(e.region, k) for k, e in entries.items()}:
            self._problem("regions", f"region index ({len(regions)} rows) disagrees with the entries")

    def _check_state(self, state: State, entries: dict[bytes, Entry]) -> None:
        robots: Counter[str] = Counter(split_key(k)[0] for k in entries)
        want = {
            "count": len(entries),
            "bytes": sum(e.nbytes for e in entries.values()),
            "recent_count": sum(e.insert_no >= state.recent_head for e in entries.values()),
            "regions": dict(Counter(e.region for e in entries.values())),
        }
        for name, value in want.items():
            if getattr(state, name) != value:
                self._problem("state", f"{name} is {getattr(state, name)}, the records say {value}")
        if any(state.robots.get(r, [0])[0] != n for r, n in robots.items()) or \
                sum(c for c, _ in state.robots.values()) != len(entries):
            self._problem("state", "per-robot counts disagree with the records")
        for key in entries:
            robot_id, seq = split_key(key)
            if seq > state.robots.get(robot_id, [0, -1])[1]:
                self._problem("state", f"({robot_id}, {seq}) is above the robot's highest seq")
        if entries and max(e.insert_no for e in entries.values()) >= state.next_insert:
            self._problem("state", "an insertion number is not below next_insert")
        if state.count != state.inserted - state.evicted:
            self._problem("state", f"count {state.count} != inserted {state.inserted} - evicted")
