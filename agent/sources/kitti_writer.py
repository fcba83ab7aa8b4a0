"""Write sweeps as a KITTI odometry sequence, the layout `agent/sources/kitti.py` reads.

For turning simulated drives into the public dataset's format (tools/kitti_from_sim.py) and for tests.
The official layout is ROOT/sequences/NN/{velodyne/NNNNNN.bin, times.txt, calib.txt} with the ground
truth in ROOT/poses/NN.txt: camera-0 poses relative to the first, 12 numbers (a 3x4 matrix) a line.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from core.errors import SensorError

log = logging.getLogger(__name__)

# velodyne -> camera 0 axes as in KITTI (x forward, y left, z up -> x right, y down, z forward)
TR_CAM_VELO = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64)


class KittiWriter:
    """Append sweeps one by one; `close()` writes times.txt, calib.txt and the poses."""

    def __init__(self, sequence_dir: Path, poses_path: Path | None = None, scan_period_s: float = 0.1) -> None:
        """Args:
        sequence_dir: the sequence folder (velodyne/, times.txt, calib.txt go there).
        poses_path: the ground-truth file; None: none is written.
        scan_period_s: one sweep's duration; times.txt marks mid-sweep, as the reader assumes.
        """
        self._dir, self._poses_path, self._period_s = Path(sequence_dir), poses_path, scan_period_s
        (self._dir / "velodyne").mkdir(parents=True, exist_ok=False)
        self._times_s: list[float] = []
        self._T_world_lidar: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._times_s)

    def write(self, stamp_ns: int, points: np.ndarray, intensity: np.ndarray,
              T_world_lidar: np.ndarray | None = None) -> None:
        """One sweep.

        Args:
            stamp_ns: the end of the sweep.
            points: (N, 3) lidar frame, as scanned (not deskewed), starting behind the sensor.
            intensity: (N,) 0..1, KITTI's reflectance.
            T_world_lidar: (4, 4) the lidar pose at `stamp_ns`; needed for every sweep or none.
        """
        raw = np.column_stack([points, intensity]).astype(np.float32)  # (N, 4) x, y, z, reflectance
        raw.tofile(self._dir / "velodyne" / f"{len(self._times_s):06d}.bin")
        self._times_s.append(stamp_ns * 1e-9 - self._period_s / 2)
        if T_world_lidar is not None:
            self._T_world_lidar.append(np.asarray(T_world_lidar, np.float64))

    def close(self) -> None:
        """Write the per-sequence files."""
        np.savetxt(self._dir / "times.txt", np.asarray(self._times_s), fmt="%.6e")
        (self._dir / "calib.txt").write_text("Tr: " + " ".join(f"{v:.12e}" for v in TR_CAM_VELO[:3].ravel()) + "\n")
        if self._poses_path is None or not self._T_world_lidar:
            return
        if len(self._T_world_lidar) != len(self._times_s):
            raise SensorError(f"{len(self._T_world_lidar)} poses for {len(self._times_s)} sweeps: give every sweep "
                             "its pose or none")
        T_lidar = np.stack(self._T_world_lidar)
        T_cam = TR_CAM_VELO @ np.linalg.inv(T_lidar[0]) @ T_lidar @ np.linalg.inv(TR_CAM_VELO)  # first = identity
        self._poses_path.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(self._poses_path, T_cam[:, :3, :].reshape(len(T_cam), 12), fmt="%.9e")
        log.info("KITTI sequence %s: %d sweeps, poses in %s", self._dir, len(self), self._poses_path)
