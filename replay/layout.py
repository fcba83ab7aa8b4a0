"""The on-disk layout of the replay store: its named LMDB databases, their keys and values.

    samples  b"<robot>/" + seq (>Q)  -> codec bytes of the Sample as sent (uint8 layers LZ4, replay/codec.py)
    entries  the same key            -> `Entry`: insertion number, slot, region, size, CRC-32, stamp
    order    insertion number (>Q)   -> sample key     insertion order: newest-N, oldest and newest
    slots    slot (>Q), 0..count-1   -> sample key     dense, so index i is one lookup (random access)
    regions  region + b"\\0" + key    -> b""            the by-region index
    meta     b"state"                -> `State`         schema version, counters, per-region and robot counts

The by-robot index is `samples` itself: its keys start with the robot id and sort by seq.
Big-endian integer keys sort numerically (docs/libraries.md §3).
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass, field
from pathlib import Path

import lmdb
import msgpack

from core.errors import ReplayError
from replay.schema import SCHEMA_VERSION

DB_NAMES = (b"samples", b"entries", b"order", b"slots", b"regions", b"meta")
STATE_KEY = b"state"
DATA_FILE = "data.mdb"
MAX_KEY_BYTES = 511  # LMDB's default key limit (mdb_env_get_maxkeysize); a longer key fails with MDB_BAD_VALSIZE

_U64 = struct.Struct(">Q")


def u64(n: int) -> bytes:
    """An unsigned integer as a key that sorts numerically."""
    return _U64.pack(n)


def from_u64(b: bytes) -> int:
    """The inverse of `u64`."""
    return _U64.unpack(b)[0]


def sample_key(robot_id: str, seq: int) -> bytes:
    """The key of sample (robot_id, seq); robot ids never contain '/'."""
    return robot_id.encode() + b"/" + u64(seq)


def split_key(key: bytes) -> tuple[str, int]:
    """(robot_id, seq) of a sample key."""
    return bytes(key[:-9]).decode(), from_u64(bytes(key[-8:]))


def region_key(region: str, key: bytes) -> bytes:
    """A key of the by-region index."""
    return region.encode() + b"\0" + key


@dataclass(frozen=True, slots=True)
class Entry:
    """Where one stored sample sits in the indexes, and what verify checks its bytes against."""

    insert_no: int  # position in insertion order, never reused
    slot: int  # index in `slots`, 0..count-1; moves when another sample is evicted
    region: str
    nbytes: int  # size of the stored codec bytes
    crc32: int  # zlib.crc32 of those bytes
    stamp_ns: int  # Sample.stamp_ns

    def pack(self) -> bytes:
        """Bytes for the `entries` database."""
        return msgpack.packb([getattr(self, name) for name in self.__slots__])  # astuple deep-copies, many times slower

    @classmethod
    def unpack(cls, blob: bytes) -> Entry:
        """The inverse of `pack`."""
        return cls(*msgpack.unpackb(blob))


@dataclass(slots=True)
class State:
    """The store's counters, rewritten by every write transaction."""

    schema: int = SCHEMA_VERSION
    count: int = 0  # samples stored now
    bytes: int = 0  # their codec bytes
    next_insert: int = 0  # the next insertion number
    recent_head: int = 0  # insertion number where the recent tier starts (eviction.py)
    recent_count: int = 0  # samples in the recent tier
    graduated: int = 0  # samples that ever left the recent tier
    inserted: int = 0  # samples ever stored
    duplicates: int = 0  # re-sent samples that were already stored
    conflicts: int = 0  # samples refused because another sample with other bytes holds their (robot_id, seq)
    evicted: int = 0  # samples ever evicted
    regions: dict[str, int] = field(default_factory=dict)  # region -> samples stored
    robots: dict[str, list[int]] = field(default_factory=dict)  # robot -> [samples stored, highest seq ever]

    def pack(self) -> bytes:
        """Bytes for the `meta` database."""
        return msgpack.packb(dataclasses.asdict(self))

    @classmethod
    def unpack(cls, blob: bytes | None, path: Path) -> State:
        """The stored state of the store at `path`; refuses another schema version."""
        if blob is None:
            raise ReplayError(f"{path} has no replay state record: it is not a dslp replay store")
        raw = msgpack.unpackb(blob)
        if raw.get("schema") != SCHEMA_VERSION:
            raise ReplayError(f"replay store at {path} has schema {raw.get('schema')}, this program reads "
                              f"{SCHEMA_VERSION}: point it at a store written by this version")
        return cls(**raw)


def open_env(path: Path, *, readonly: bool, map_size: int = 10 << 20) -> tuple[lmdb.Environment, dict]:
    """Open the store's LMDB environment and its named databases (once per process, docs/libraries.md §3)."""
    if readonly and not (path / DATA_FILE).is_file():
        raise ReplayError(f"no replay store at {path}: run `dslp-replay serve --replay {path}` or fix the path")
    try:
        # Fully durable defaults (sync, metasync; safe against kill -9 and power loss, docs/libraries.md §3) and no
        # writemap: with 0.8 MiB samples and fsync per transaction, writemap cost more CPU per insert (msync of the
        # dirty map pages; tools/bench_replay.py).
        env = lmdb.open(str(path), map_size=map_size, max_dbs=len(DB_NAMES), readonly=readonly,
                        lock=True, create=not readonly, writemap=False, lib_version=0)
        dbs = {name.decode(): env.open_db(name, create=not readonly) for name in DB_NAMES}
    except lmdb.Error as e:
        raise ReplayError(f"cannot open the replay store at {path}: {e}") from None
    return env, dbs
