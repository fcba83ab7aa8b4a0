"""A source for the KITTI odometry layout: velodyne/*.bin sweeps, times.txt, poses, calib.txt.

For measuring odometry and loop closures on public data a user has. The official layout is
ROOT/sequences/NN/{velodyne/*.bin, times.txt, calib.txt} with the ground truth in ROOT/poses/NN.txt
(`sequence_dir`); a folder with its own poses.txt also reads. The base frame is the lidar
frame; KITTI's camera-frame ground truth is moved into it with calib.txt's `Tr` (identity without
the file) and expressed relative to the first pose, the run's world frame (docs/architecture.md, "Run directory").
Per-point times come from the azimuth, as the sweep is cut behind the sensor.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from agent.sources.base import SourceCounts, SourceSummary
from core.config import Section
from core.errors import ConfigError, SensorError
from replay.schema import Frame, SimTruth, Sweep

log = logging.getLogger(__name__)

LAYOUT = "ROOT/sequences/NN/{velodyne/*.bin, times.txt, optional calib.txt}, optional ROOT/poses/NN.txt"


def sequence_dir(root: Path, sequence: str) -> Path:
    """ROOT/sequences/NN for sequence "NN" (digits; "0" -> "00"), checked to hold scans."""
    if not sequence.isdigit():
        raise ConfigError(f"--sequence {sequence!r}: a KITTI sequence is a number, e.g. 00 or 7")
    path = root / "sequences" / f"{int(sequence):02d}"
    if not any((path / "velodyne").glob("*.bin")):
        raise ConfigError(f"--kitti {root}: no {path / 'velodyne'}/*.bin; the KITTI odometry layout is {LAYOUT}")
    return path


def poses_file(seq_dir: Path) -> Path | None:
    """The ground truth of a sequence folder: its poses.txt, else the official ROOT/poses/NN.txt; None without."""
    official = seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt"
    for path in (seq_dir / "poses.txt", official if seq_dir.parent.name == "sequences" else None):
        if path is not None and path.is_file():
            return path
    return None


class KittiConfig(Section):
    """`[agent.kitti]`."""

    sequence_dir: str = ""
    scan_period_s: float = Field(0.1, gt=0)


@dataclass(frozen=True, slots=True)
class KittiSummary(SourceSummary):
    """The summary.json entries of a recorded sequence."""

    sequence_dir: str


class KittiSource:
    """A `Source` (agent/sources/base.py): iterate the `Frame`s of one sequence, in order."""

    def __init__(self, cfg: KittiConfig) -> None:
        self._sequence_dir = cfg.sequence_dir
        self._dir = Path(cfg.sequence_dir)
        self._period_s = cfg.scan_period_s
        self._scans = sorted((self._dir / "velodyne").glob("*.bin"))
        if not self._scans:
            raise SensorError(f"no velodyne/*.bin under {self._dir}: set [agent.kitti] sequence_dir to a "
                              "KITTI odometry sequence folder")
        times = self._dir / "times.txt"
        if not times.is_file():
            raise SensorError(f"{times} is missing: the KITTI layout needs one time (s) per scan")
        self._times_s = np.atleast_1d(np.loadtxt(times))
        if len(self._times_s) != len(self._scans):
            raise SensorError(f"{times} has {len(self._times_s)} lines for {len(self._scans)} scans")
        self._gt = self._ground_truth()
        self._taken = self._points_last = 0
        log.info("KITTI sequence %s: %d scans", self._dir, len(self._scans))

    def __len__(self) -> int:
        return len(self._scans)

    def __iter__(self) -> Iterator[Frame]:
        for k, path in enumerate(self._scans):
            frame = self._frame(k, np.fromfile(path, dtype=np.float32).reshape(-1, 4))
            self._taken, self._points_last = k + 1, len(frame.sweep.points)
            yield frame

    def close(self) -> None:
        """Nothing to release: each scan file is read and closed in turn."""

    def counts(self) -> SourceCounts:
        """Frames read so far (a recording drops none) and the last one's points."""
        return SourceCounts(self._taken, 0, self._points_last)

    def summary(self) -> KittiSummary:
        """The sequence and the frames read from it."""
        return KittiSummary("kitti", self._taken, 0, self._sequence_dir)

    def timing_ms(self) -> Mapping[str, float]:
        """No stage times: a scan is one file read."""
        return {}

    def gt_lanes(self) -> None:
        """None: KITTI odometry sequences have no lanes."""
        return None

    def _frame(self, k: int, raw: np.ndarray) -> Frame:
        pts = raw[:, :3].astype(np.float64)
        # the scan starts and ends behind the sensor (azimuth +-pi) and turns counter-clockwise
        frac = (np.arctan2(pts[:, 1], pts[:, 0]) + np.pi) / (2 * np.pi)
        stamp_ns = int(round((self._times_s[k] + self._period_s / 2) * 1e9))  # times.txt marks mid-sweep
        n = len(pts)
        sweep = Sweep(stamp_ns=stamp_ns, points=pts, point_time_s=frac * self._period_s,
                      intensity=np.clip(raw[:, 3], 0, 1).astype(np.float32), ring=np.zeros(n, np.uint8),
                      rgb=np.zeros((n, 3), np.uint8), road_prob=np.full(n, np.nan, np.float32))
        truth = None
        if self._gt is not None:
            truth = SimTruth(T_world_base=self._gt[k], vehicle_ids=(), vehicle_pose=np.zeros((0, 3)))
        return Frame(seq=k, stamp_ns=stamp_ns, sweep=sweep, detections=(), T_base_lidar=np.eye(4),
                     truth=truth)

    def _ground_truth(self) -> np.ndarray | None:
        poses = poses_file(self._dir)
        if poses is None:
            return None
        rows = np.atleast_2d(np.loadtxt(poses))
        if rows.shape != (len(self._scans), 12):
            raise SensorError(f"{poses}: expected {len(self._scans)} lines of 12 numbers, got {rows.shape}")
        T_cam = np.tile(np.eye(4), (len(rows), 1, 1))
        T_cam[:, :3, :4] = rows.reshape(-1, 3, 4)
        Tr = self._calibration()
        T_lidar = np.linalg.inv(Tr) @ T_cam @ Tr
        return np.linalg.inv(T_lidar[0]) @ T_lidar

    def _calibration(self) -> np.ndarray:
        """calib.txt's `Tr` (velodyne -> camera 0), or identity without the file."""
        Tr = np.eye(4)
        calib = self._dir / "calib.txt"
        if calib.is_file():
            for line in calib.read_text().splitlines():
                if line.startswith("Tr:"):
                    Tr[:3, :4] = np.array(line.split()[1:], np.float64).reshape(3, 4)
        return Tr
