"""The agent's spool: samples sent to the replay daemon and not yet acked, in one bounded LMDB file.

It outlives the agent process, so samples pending at a crash are re-sent by the next run with the
same spool path. Past `max_samples` the oldest pending sample is dropped, with a counter and a
warning: a daemon that stays away (or a full disk behind it) costs the oldest data, never the agent.
"""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

import lmdb

from core.errors import ReplayError
from replay.layout import from_u64, u64

log = logging.getLogger(__name__)

# the highest seq this spool ever held, under a key above every seq (seqs are below 2^63): where the
# robot resumes, from its own record rather than from what any bus peer stored under its id
_HIGHEST = u64(2**64 - 1)


class Spool:
    """Pending samples by seq, at most `max_samples` of at most `max_sample_bytes` each."""

    def __init__(self, path: Path, max_samples: int, max_sample_bytes: int) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._max = max_samples
        self.dropped = 0  # pending samples given up because the spool was full
        try:
            # the file grows with data; the map only bounds it (twice the payload leaves room for page churn)
            map_size = 2 * max_samples * max_sample_bytes + (16 << 20)
            self._env = lmdb.open(str(self.path), subdir=False, map_size=map_size, lib_version=0)
            self._db = self._env.open_db()
        except lmdb.Error as e:
            raise ReplayError(f"cannot open spool {self.path}: {e}; check [replay] spool_path") from None

    def __len__(self) -> int:
        with self._env.begin() as txn:
            return txn.stat(self._db)["entries"] - (txn.get(_HIGHEST) is not None)

    def highest(self) -> int | None:
        """The highest seq this spool ever held (acked ones too); None for a new spool."""
        with self._env.begin() as txn:
            blob = txn.get(_HIGHEST)
        return None if blob is None else from_u64(blob)

    def add(self, items: list[tuple[int, bytes]]) -> None:
        """Keep (seq, codec bytes) until acked, in one transaction; drop the oldest pending if full.

        Raises ReplayError when the spool cannot be written (its disk is full): nothing of `items` is kept."""
        try:
            over, gone = self._add(items)
        except lmdb.Error as e:
            raise ReplayError(f"cannot write spool {self.path}: {e}; free its disk or move [replay] spool_path") \
                from None
        if over > 0:
            self.dropped += over
            log.warning("replay spool full (%d samples): dropped unacked sample(s) %s; %d dropped so far",
                        self._max, gone, self.dropped)

    def _add(self, items: list[tuple[int, bytes]]) -> tuple[int, list[int]]:
        with self._env.begin(write=True) as txn:
            top = txn.get(_HIGHEST)
            highest = max([seq for seq, _ in items] + ([from_u64(top)] if top is not None else []))
            for seq, blob in items:
                txn.put(u64(seq), blob)
            txn.put(_HIGHEST, u64(highest))
            over = txn.stat(self._db)["entries"] - 1 - self._max
            gone = [from_u64(k) for k in itertools.islice(txn.cursor().iternext(values=False), max(over, 0))]
            for s in gone:
                txn.delete(u64(s))
        return over, gone

    def remove(self, seqs: list[int]) -> int:
        """Forget acked samples; returns how many were pending."""
        with self._env.begin(write=True) as txn:
            return sum(txn.delete(u64(s)) for s in seqs)

    def pending(self) -> list[int]:
        """Seqs of the pending samples, oldest first."""
        with self._env.begin() as txn:
            return [from_u64(k) for k in txn.cursor().iternext(values=False) if k != _HIGHEST]

    def get(self, seq: int) -> bytes | None:
        """The codec bytes of a pending sample (None once acked or dropped)."""
        with self._env.begin() as txn:
            return txn.get(u64(seq))

    def close(self) -> None:
        """Close the file; what is pending stays for the next run."""
        self._env.close()
