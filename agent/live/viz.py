"""The rerun dashboard behind one seam (DESIGN.md stage 8): `RerunViz`, or `NullViz` when `[viz] rerun = "off"`.

All rerun calls live here (LIBRARIES.md 2: 0.41 names, never spawn, serve on loopback only).
Entities mirror the world frame: `world/sweep` (current points), `world/ego` (pose), `world/ego_path`,
`world/tracks`, `world/lane_graph`, `world/lane_map`; `field/slp` and `field/dp` (the DP as a colour
wheel: hue = mean direction, value = SLP) of the latest inference; `metrics/*` time series.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agent.config import VizConfig
from agent.lanes.raster import bin_centres
from agent.live.inference import InferenceResult

log = logging.getLogger(__name__)

SERVE_PORT = 9876  # gRPC port of "serve" (loopback); a web viewer connects to rerun+http://127.0.0.1:9876/proxy
PATH_EVERY = 10  # frames between ego-path updates


def blueprint() -> rrb.Blueprint:
    """3D world on the left; SLP, DP wheel and the time series on the right."""
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="world"),
        rrb.Vertical(rrb.Horizontal(rrb.Spatial2DView(origin="field/slp", name="SLP"),
                                    rrb.Spatial2DView(origin="field/dp", name="DP (colour wheel)")),
                     rrb.TimeSeriesView(origin="metrics", name="timings and rates")),
        column_shares=[3, 2],
    ))


def dp_wheel(slp: np.ndarray, dp: np.ndarray) -> np.ndarray:
    """(N, N, 3) uint8 RGB: hue = circular mean of the DP (METHOD.md 4 angles), value = SLP."""
    c = bin_centres(dp.shape[0])
    theta = np.arctan2(np.tensordot(np.sin(c), dp, 1), np.tensordot(np.cos(c), dp, 1)) % (2 * np.pi)
    hsv = np.stack([theta / (2 * np.pi) * 180, np.full_like(theta, 255), np.clip(slp, 0, 1) * 255], -1)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)


class NullViz:
    """The dashboard when it is off: every verb does nothing."""

    def log_frame(self, seq: int, stamp_ns: int, T_world_base: np.ndarray, points_lidar: np.ndarray,
                  T_base_lidar: np.ndarray, tracks_xy: dict[int, np.ndarray]) -> None:
        """Nothing (the sweep is not even moved into the world frame: 30k points a frame, issue 3)."""

    def log_inference(self, result: InferenceResult) -> None:
        """Nothing."""

    def log_metrics(self, stamp_ns: int, values: dict[str, float]) -> None:
        """Nothing."""

    def close(self) -> None:
        """Nothing."""


class RerunViz(NullViz):
    """Verbs: `log_frame`, `log_inference`, `log_metrics`; `close` flushes the sinks."""

    def __init__(self, cfg: VizConfig, run_dir: Path, robot_id: str) -> None:
        self._rec = rr.RecordingStream(f"dslp-{robot_id}")
        bp = blueprint()
        if cfg.rerun == "save":
            self._rec.save(run_dir / "recording.rrd", default_blueprint=bp)
        elif cfg.rerun == "serve":
            self._rec.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=SERVE_PORT),
                                rr.FileSink(str(run_dir / "recording.rrd")))
            self._rec.send_blueprint(bp)
            log.info("rerun: serving on rerun+http://127.0.0.1:%d/proxy", SERVE_PORT)
        else:
            self._rec.connect_grpc(default_blueprint=bp)
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._path: list[np.ndarray] = []

    def log_frame(self, seq: int, stamp_ns: int, T_world_base: np.ndarray, points_lidar: np.ndarray,
                  T_base_lidar: np.ndarray, tracks_xy: dict[int, np.ndarray]) -> None:
        """The current sweep, the ego pose and path, and the confirmed tracks with their ids."""
        self._time(stamp_ns, seq)
        T_world_lidar = T_world_base @ T_base_lidar
        points_world = points_lidar @ T_world_lidar[:3, :3].T + T_world_lidar[:3, 3]
        self._rec.log("world/ego", rr.Transform3D(translation=T_world_base[:3, 3], mat3x3=T_world_base[:3, :3]),
                      rr.TransformAxes3D(axis_length=2.0))
        self._rec.log("world/sweep", rr.Points3D(points_world.astype(np.float32), radii=0.03))
        self._path.append(T_world_base[:3, 3].copy())
        if seq % PATH_EVERY == 0:
            self._rec.log("world/ego_path", rr.LineStrips3D([np.asarray(self._path)]))
        ids = sorted(tracks_xy)
        xyz = np.array([[*tracks_xy[i], 0.5] for i in ids]).reshape(-1, 3)
        self._rec.log("world/tracks", rr.Points3D(xyz, radii=0.8, labels=[str(i) for i in ids]))

    def log_inference(self, result: InferenceResult) -> None:
        """SLP, DP wheel, the local graph and (when it changed) the global lane map."""
        self._time(result.job.stamp_ns, result.job.seq)
        self._rec.log("field/slp", rr.Image((np.clip(result.slp, 0, 1) * 255).astype(np.uint8)))
        self._rec.log("field/dp", rr.Image(dp_wheel(result.slp, result.dp)))
        self._rec.log("world/lane_graph", rr.LineStrips3D([_lift(lane.xy_m) for lane in result.lanes_world],
                                                          colors=[0, 200, 255]))
        if result.lane_map is not None:
            self._rec.log("world/lane_map", rr.LineStrips3D([_lift(lane.xy_m) for lane in result.lane_map],
                                                            colors=[255, 160, 0]))
        self.log_metrics(result.job.stamp_ns, result.timing_ms)

    def log_metrics(self, stamp_ns: int, values: dict[str, float]) -> None:
        """One scalar series per key under metrics/."""
        self._rec.set_time("stamp", timestamp=stamp_ns * 1e-9)
        for name, value in values.items():
            if value is None:
                continue
            self._rec.log(f"metrics/{name}", rr.Scalars(float(value)))

    def close(self) -> None:
        """Flush and close the sinks."""
        self._rec.flush()
        self._rec.disconnect()

    def _time(self, stamp_ns: int, seq: int) -> None:
        self._rec.set_time("stamp", timestamp=stamp_ns * 1e-9)
        self._rec.set_time("frame", sequence=seq)


def _lift(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.full(len(xy), 0.1)]).astype(np.float32)


def make_viz(cfg: VizConfig, run_dir: Path, robot_id: str) -> NullViz:
    """`RerunViz` unless `[viz] rerun = "off"`, chosen once (STYLE.md, Null objects)."""
    return NullViz() if cfg.rerun == "off" else RerunViz(cfg, run_dir, robot_id)
