"""Trajectories in the TUM format: one line `t x y z qx qy qz qw` per pose (t in seconds)."""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

import numpy as np
from scipy.spatial.transform import Rotation


class TumWriter:
    """Appends poses to a TUM file as they come, flushed line by line."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: TextIO = path.open("w")

    def write(self, stamp_ns: int, T: np.ndarray) -> None:
        """Append one pose (a (4, 4) transform) at `stamp_ns`."""
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
        x, y, z = T[:3, 3]
        self._file.write(f"{stamp_ns * 1e-9:.9f} {x:.6f} {y:.6f} {z:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
        self._file.flush()

    def close(self) -> None:
        """Close the file."""
        self._file.close()


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,) float64 seconds, poses (N, 4, 4) float64) from a TUM file."""
    data = np.loadtxt(path, ndmin=2)
    T = np.tile(np.eye(4), (len(data), 1, 1))
    if len(data):
        T[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
        T[:, :3, 3] = data[:, 1:4]
    return data[:, 0] if len(data) else np.zeros(0), T
