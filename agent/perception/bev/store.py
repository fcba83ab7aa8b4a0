"""Bounded storage for the BEV map: world tiles and per-node rasters, spilled to disk or dropped.

Both are dicts of numpy arrays keyed by a small tuple; entries far from the robot leave memory
(`evict`), and with a spill directory they come back from disk when asked for again. Files are
written by a thread: a node raster is ~25 MB, and saving it in the frame loop stalled the loop at
every new node.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Hashable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


class SpillStore:
    """A dict of arrays with disk spill; `get` reloads a spilled entry, `evict` pushes entries out."""

    def __init__(self, spill_dir: Path | None, prefix: str, replaced_only: bool = False) -> None:
        """`replaced_only`: entries are never changed in place, only replaced by `put`, so one read back and
        evicted unchanged still has its file and is not written again (node rasters: a rebuild reads tens)."""
        self._dir = spill_dir
        self._prefix = prefix
        self._mem: dict[Hashable, dict[str, np.ndarray]] = {}
        self._on_disk: set[Hashable] = set()
        self._clean: set[Hashable] = set()  # replaced_only: in memory, and the same as its file
        self._replaced_only = replaced_only
        self._writing: dict[Hashable, tuple[dict[str, np.ndarray], Future]] = {}  # spilled, file maybe not yet written
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="dslp-bev-spill") if spill_dir is not None else None
        if spill_dir is not None:
            spill_dir.mkdir(parents=True, exist_ok=True)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._mem or key in self._on_disk

    def keys(self) -> set[Hashable]:
        """Every key, in memory or on disk."""
        return set(self._mem) | self._on_disk

    def in_memory(self) -> int:
        """Entries held in memory."""
        return len(self._mem)

    def get(self, key: Hashable) -> dict[str, np.ndarray] | None:
        """The entry (loaded back from disk if spilled), or None."""
        if key in self._mem:
            return self._mem[key]
        if key in self._on_disk:
            if key in self._writing:  # the newest copy is still in memory
                entry, write = self._writing.pop(key)
                saved = write.done() and write.exception() is None
            else:
                with np.load(self._path(key)) as z:
                    entry = {k: z[k] for k in z.files}
                saved = True
            if saved and self._replaced_only:
                self._clean.add(key)
            self._on_disk.discard(key)
            self._mem[key] = entry
            return entry
        return None

    def put(self, key: Hashable, entry: dict[str, np.ndarray]) -> None:
        """Store or replace an entry in memory."""
        self._mem[key] = entry
        self._on_disk.discard(key)
        self._clean.discard(key)

    def drop(self, key: Hashable) -> None:
        """Forget an entry everywhere."""
        self._mem.pop(key, None)
        self._clean.discard(key)
        if key in self._writing:
            self._writing.pop(key)[1].result()  # the file must exist before it can be removed for good
        if key in self._on_disk:
            self._on_disk.discard(key)
            self._path(key).unlink(missing_ok=True)

    def clear(self) -> int:
        """Forget every entry, in memory and on disk; returns how many there were."""
        keys = self.keys()
        for key in keys:
            self.drop(key)
        return len(keys)

    def evict(self, far: Callable[[Hashable], bool]) -> int:
        """Move (or drop, without a spill directory) every in-memory entry for which far(key) holds."""
        self._writing = {k: w for k, w in self._writing.items() if not w[1].done()}
        gone = [k for k in self._mem if far(k)]
        for k in gone:
            entry = self._mem.pop(k)
            if k in self._clean:  # its file is current
                self._clean.discard(k)
                self._on_disk.add(k)
            elif self._writer is not None:  # one writer thread: the last write of a key lands last
                self._writing[k] = (entry, self._writer.submit(_save, self._path(k), entry))
                self._on_disk.add(k)
        return len(gone)

    def _path(self, key: Hashable) -> Path:
        name = "_".join(str(int(p)) for p in (key if isinstance(key, tuple) else (key,)))
        return self._dir / f"{self._prefix}_{name}.npz"


def _save(path: Path, entry: dict[str, np.ndarray]) -> None:
    np.savez(path, **entry)
