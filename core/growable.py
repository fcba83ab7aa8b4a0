"""An appendable numpy array: per-frame records kept for a whole run at their raw size (bounded memory).

A Python list of small arrays or floats costs 3-30x the data (object headers, pointers); over an
hour of frames that is what grows RSS. Capacity doubles, so appends are amortised O(1).
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


class Growable:
    """Verb: `append` one row of shape `row_shape`; `view()` is the (n, *row_shape) filled part."""

    def __init__(self, row_shape: tuple[int, ...] = (), dtype: type | np.dtype = np.float64) -> None:
        self._data = np.zeros((64, *row_shape), dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, row) -> None:
        """Add one row (copied)."""
        if self._n == len(self._data):
            self._data = np.concatenate([self._data, np.zeros_like(self._data)])
        self._data[self._n] = row
        self._n += 1

    def view(self) -> np.ndarray:
        """The rows so far; a view, valid until the next append."""
        return self._data[: self._n]
