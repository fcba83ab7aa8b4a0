"""Lidar odometry: kiss-icp on each sweep, deskewed with per-point times (docs/architecture.md, stage 2)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import gtsam
import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP
from kiss_icp.voxelization import voxel_down_sample
from pydantic import Field

from core.config import Section
from core.errors import SensorError
from replay.schema import Frame

log = logging.getLogger(__name__)


class OdometryConfig(Section):
    """`[agent.odometry]`: kiss-icp settings (docs/libraries.md §4)."""

    voxel_size_m: float = Field(1.5, gt=0)
    max_range_m: float = Field(80.0, gt=0)
    min_range_m: float = Field(2.0, ge=0)
    deskew: bool = True
    max_points_per_voxel: int = Field(5, ge=1)
    source_voxel_factor: float = Field(2.0, gt=0)
    convergence_criterion: float = Field(1e-2, gt=0)  # ICP stops once an update is below this (kiss-icp: 1e-4)
    threads: int = Field(1, ge=0)
    min_points: int = Field(500, ge=1)
    min_inlier_fraction: float = Field(0.5, ge=0, le=1)  # less of the sweep where the last one was: failed
    max_model_deviation_m: float = Field(3.0, gt=0)  # ICP moving the pose further (and past 3 sigma) off its prediction


@dataclass(frozen=True, slots=True)
class OdometryHealth:
    """kiss-icp's own account of one registration (agent/slam/continuity.py judges it)."""

    inlier_fraction: float  # registered source points landing in a voxel the previous sweep occupied, 0..1
    model_deviation_m: float  # how far ICP moved the pose off the constant-velocity prediction
    sigma_m: float  # kiss-icp's adaptive correspondence threshold for this sweep
    failed: str = ""  # why the registration failed (the pose is then the prediction, the map restarted); "" if not


@dataclass(frozen=True, slots=True)
class OdometryStep:
    """One registered sweep: the odometry pose and every input point deskewed to the sweep end."""

    stamp_ns: int
    T_odom_base: np.ndarray  # (4, 4) float64, base at stamp_ns in the odometry frame (first base pose)
    points_base: np.ndarray  # (N, 3) float64, all sweep points deskewed to stamp_ns, base frame
    health: OdometryHealth | None = None  # None where the step did not come from kiss-icp


class Odometry:
    """kiss-icp wrapper; the odometry frame is the robot's first base pose."""

    def __init__(self, cfg: OdometryConfig) -> None:
        self._cfg = cfg
        # kiss-icp gets already deskewed sweeps (deskew off inside): one deskew serves both the
        # registration and the map, which needs every point with its attributes aligned
        kiss_cfg = KISSConfig(
            data={"max_range": cfg.max_range_m, "min_range": cfg.min_range_m, "deskew": False},
            mapping={"voxel_size": cfg.voxel_size_m, "max_points_per_voxel": cfg.max_points_per_voxel},
            registration={"max_num_threads": cfg.threads, "convergence_criterion": cfg.convergence_criterion},
        )
        self._icp = _KissICP(kiss_cfg, cfg.min_range_m, cfg.max_range_m, cfg.source_voxel_factor)
        self._T_base_lidar: np.ndarray | None = None
        self._last_ns: int | None = None
        self._period_ns: int | None = None  # the shortest gap between sweeps seen: one sensor period
        self._velocity = np.zeros(6)  # Pose3 tangent [rot, trans] of the lidar motion per period

    def register(self, frame: Frame) -> OdometryStep:
        """Register one sweep; raises SensorError on a sweep too sparse to register."""
        return self.register_sweep(frame.seq, frame.stamp_ns, frame.T_base_lidar, frame.sweep.points,
                                   frame.sweep.point_time_s)

    def register_sweep(self, seq: int, stamp_ns: int, T_base_lidar: np.ndarray, points: np.ndarray,
                       point_time_s: np.ndarray) -> OdometryStep:
        """`register` on the parts of a frame it reads: (N, 3) lidar-frame points and their (N,) times."""
        if len(points) < self._cfg.min_points:
            raise SensorError(f"sweep {seq} has {len(points)} points, "
                              f"fewer than [agent.odometry] min_points = {self._cfg.min_points}")
        if self._T_base_lidar is None:
            self._T_base_lidar = np.asarray(T_base_lidar, np.float64)
        # the pybind conversion needs a writeable array; decoded frames are read-only views
        points = np.require(points, np.float64, ("C", "W"))
        deskewed = deskew(points, point_time_s, self._velocity) if self._cfg.deskew else points
        # kiss-icp predicts with the last delta between registered sweeps; after dropped frames the
        # gap spans several periods, so the prediction is scaled to it (and measured back per period)
        periods = self._periods(stamp_ns)
        self._icp.last_delta = gtsam.Pose3.Expmap(periods * self._velocity).matrix()
        self._icp.register_frame(deskewed, np.array([]))
        if failed := self._failure(self._icp.health):
            # a failed registration would poison the local map: the sweep starts a new one at the predicted pose
            log.warning("sweep %d: registration failed (%s); the local map restarts", seq, failed)
            self._icp.restart()
            self._icp.health = replace(self._icp.health, failed=failed)
        if self._last_ns is not None:
            self._velocity = gtsam.Pose3.Logmap(gtsam.Pose3(self._icp.last_delta)) / periods
        self._last_ns = stamp_ns
        T_bl = self._T_base_lidar
        T_odom_base = T_bl @ self._icp.last_pose @ np.linalg.inv(T_bl)
        points_base = deskewed @ T_bl[:3, :3].T + T_bl[:3, 3]
        return OdometryStep(stamp_ns=stamp_ns, T_odom_base=T_odom_base, points_base=points_base,
                            health=self._icp.health)

    def _failure(self, health: OdometryHealth) -> str:
        """Why kiss-icp's outputs say the registration failed, or ""."""
        c = self._cfg
        if health.inlier_fraction < c.min_inlier_fraction:
            return (f"{100 * health.inlier_fraction:.0f} % of the sweep landed where the last one was "
                    f"(min_inlier_fraction {c.min_inlier_fraction:g})")
        # past kiss-icp's own correspondence gate (3 sigma) the result no longer follows from the prediction
        if health.model_deviation_m > max(c.max_model_deviation_m, 3 * health.sigma_m):
            return (f"ICP moved the pose {health.model_deviation_m:.1f} m off its prediction "
                    f"(max_model_deviation_m {c.max_model_deviation_m:g}, 3 sigma {3 * health.sigma_m:.1f} m)")
        return ""

    def _periods(self, stamp_ns: int) -> float:
        """Sensor periods since the last registered sweep (1 for consecutive sweeps)."""
        if self._last_ns is None:
            return 1.0
        gap = stamp_ns - self._last_ns
        self._period_ns = gap if self._period_ns is None else min(self._period_ns, gap)
        return max(gap / self._period_ns, 1.0)


def deskew(points: np.ndarray, times: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Every point moved to the end-of-sweep pose under the constant-velocity motion `xi` of one sweep.

    kiss-icp's own deskew (docs/libraries.md §4), to 1e-13 m: point i at normalised time s_i - 1 in
    [-1, 0] maps through exp((s_i - 1) xi). exp of a scaled twist is closed form, so the whole sweep is
    a few array products: R(s) p = p + a W p + b W^2 p and V(s) s v = s v + b W v + d W^2 v, with W the
    rotation's skew matrix and per-point scalars a, b, d. Its C++ is slower on the sim's sweeps,
    mostly converting the points to and from Eigen vectors.
    xi: Pose3 tangent [rotation, translation] (gtsam order) of the lidar motion over one sweep.
    """
    lo, hi = float(times.min()), float(times.max())
    if hi <= lo:
        return points
    s = (times - lo) * (1.0 / (hi - lo)) - 1.0
    w, v = xi[:3], xi[3:]
    th = float(np.linalg.norm(w))
    if th < 1e-9:  # the series of a, b, d at theta -> 0
        a, b, d = s, 0.5 * s * s, s**3 / 6.0
    else:
        st = s * th
        sin = np.sin(st)
        a, b, d = sin / th, (1.0 - np.cos(st)) / th**2, (st - sin) / th**3
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    W2 = W @ W
    pw = points @ np.hstack([W.T, W2.T])
    shift = np.stack([b, s, d], axis=1) @ np.stack([W @ v, v, W2 @ v])
    return points + a[:, None] * pw[:, :3] + b[:, None] * pw[:, 3:] + shift


class _RangeFilter:
    """kiss-icp's preprocessing step for sweeps we already deskewed: only the range limits of registration.

    kiss-icp's own C++ preprocessor with deskew off spends its time converting the points to
    and from Eigen vectors, for the same result.
    """

    def __init__(self, min_range_m: float, max_range_m: float) -> None:
        self._min2, self._max2 = min_range_m**2, max_range_m**2

    def preprocess(self, frame: np.ndarray, timestamps: np.ndarray, relative_motion: np.ndarray) -> np.ndarray:
        r2 = np.einsum("ij,ij->i", frame, frame)
        return np.ascontiguousarray(frame[(r2 > self._min2) & (r2 < self._max2)])


class _KissICP(KissICP):
    """KissICP registering a coarser source: points on a `source_factor` x voxel grid (kiss-icp: 1.5 x).

    At 2.0 x a sweep registers faster and the odometry ATE is lower on the sim's 32-beam lidar; at 2.5 x the ATE
    grows. The map keeps 0.5 x voxel points.
    """

    def __init__(self, config: KISSConfig, min_range_m: float, max_range_m: float, source_factor: float) -> None:
        super().__init__(config=config)
        self.preprocessor = _RangeFilter(min_range_m, max_range_m)
        self._source_voxel_m = config.mapping.voxel_size * source_factor
        self._last_cells: np.ndarray | None = None  # sorted voxel keys of the previous sweep, odometry frame
        self.health: OdometryHealth | None = None
        self._before: tuple[np.ndarray, np.ndarray] = (np.eye(4), np.eye(4))  # the last prediction and delta
        self._frame = np.zeros((0, 3))  # the last sweep registered

    def register_frame(self, frame: np.ndarray, timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """kiss-icp's registration, then its health from the same outputs: the prediction's deviation, the
        adaptive threshold, and how much of the registered sweep lands where the previous one was."""
        sigma = float(self.adaptive_threshold.get_threshold())
        predicted = self.last_pose @ self.last_delta
        self._before = (predicted, self.last_delta)
        frame, source = super().register_frame(frame, timestamps)
        self._frame = frame
        deviation = np.linalg.inv(predicted) @ self.last_pose
        cells = self._cells(source @ self.last_pose[:3, :3].T + self.last_pose[:3, 3])
        last, self._last_cells = self._last_cells, np.unique(cells)
        inliers = 1.0 if last is None or not len(cells) or not len(last) else _share_in(cells, last)
        self.health = OdometryHealth(inliers, float(np.linalg.norm(deviation[:3, 3])), sigma)
        return frame, source

    def restart(self) -> None:
        """Undo the last registration: its pose becomes the prediction, and its sweep the whole local map."""
        predicted, delta = self._before
        self.local_map.clear()
        self.local_map.update(voxel_down_sample(self._frame, self.config.mapping.voxel_size * 0.5), predicted)
        self.last_pose, self.last_delta = predicted, delta
        self._last_cells = None

    def _cells(self, points: np.ndarray) -> np.ndarray:
        """(N,) int64 keys of the voxels, of twice the source voxel size, holding (N, 3) points."""
        ijk = np.floor(points / (2 * self._source_voxel_m)).astype(np.int64) + (1 << 20)
        return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]

    def voxelize(self, iframe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        frame_downsample = voxel_down_sample(iframe, self.config.mapping.voxel_size * 0.5)
        return voxel_down_sample(frame_downsample, self._source_voxel_m), frame_downsample


def _share_in(keys: np.ndarray, sorted_keys: np.ndarray) -> float:
    """The fraction of `keys` found in `sorted_keys`."""
    at = np.clip(np.searchsorted(sorted_keys, keys), 0, len(sorted_keys) - 1)
    return float(np.mean(sorted_keys[at] == keys))
