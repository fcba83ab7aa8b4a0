"""The rerun dashboard behind one seam (docs/architecture.md, stage 8): `RerunViz`, or `NullViz` with `rerun = "off"`.

All rerun calls live here (docs/libraries.md §2: 0.41 names; spawn only when the user asks and a display
exists; serve binds `[viz] address`, loopback by default). Entities mirror the world frame: `world/sweep`
(current points), `world/ego` (pose), `world/ego_path`, `world/tracks`, `world/lane_graph`, `world/lane_map`;
`bev/map` (the accumulated BEV map north-up around the robot, the map the samples are cut from) with
`bev/lane_map` and `bev/ego` drawn over it; `field/slp` and `field/dp` (the DP as a colour wheel: hue = mean
direction, value = SLP) of the latest inference; `learning/*` (the learner's loss, the version maps' GEO F1)
and `metrics/*` time series.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agent.config import VizConfig
from agent.lanes.raster import bin_centres
from agent.live.inference import InferenceResult
from agent.perception.bev.map import BevMap
from agent.status_view import LearnerProgress
from core.errors import ConfigError

log = logging.getLogger(__name__)

PATH_EVERY = 10  # frames between ego-path updates
BEV_EVERY_S = 5.0  # sensor seconds between BEV map images
BEV_PX = 640  # side of the BEV map image
BEV_RES_M = 0.4  # its cell side: 256 m around the robot


def blueprint() -> rrb.Blueprint:
    """3D world on the left; SLP, DP wheel and the time series on the right."""
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="world"),
        rrb.Vertical(rrb.Spatial2DView(origin="bev", name="BEV map and lane map"),
                     rrb.Horizontal(rrb.Spatial2DView(origin="field/slp", name="SLP"),
                                    rrb.Spatial2DView(origin="field/dp", name="DP (colour wheel)")),
                     rrb.Horizontal(rrb.TimeSeriesView(origin="learning", name="learning curve"),
                                    rrb.TimeSeriesView(origin="metrics", name="timings and rates"))),
        column_shares=[3, 2],
    ))


def dp_wheel(slp: np.ndarray, dp: np.ndarray) -> np.ndarray:
    """(N, N, 3) uint8 RGB: hue = circular mean of the DP (docs/method.md §4 angles), value = SLP."""
    c = bin_centres(dp.shape[0])
    theta = np.arctan2(np.tensordot(np.sin(c), dp, 1), np.tensordot(np.cos(c), dp, 1)) % (2 * np.pi)
    hsv = np.stack([theta / (2 * np.pi) * 180, np.full_like(theta, 255), np.clip(slp, 0, 1) * 255], -1)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)


class NullViz:
    """The dashboard when it is off: every verb does nothing."""

    def log_frame(self, seq: int, stamp_ns: int, T_world_base: np.ndarray, points_lidar: np.ndarray,
                  T_base_lidar: np.ndarray, tracks_xy: dict[int, np.ndarray]) -> None:
        """Nothing (the sweep is not even moved into the world frame: 30k points a frame)."""

    def log_inference(self, result: InferenceResult) -> None:
        """Nothing."""

    def log_bev(self, stamp_ns: int, T_world_base: np.ndarray, bev: BevMap) -> None:
        """Nothing (no crop is cut)."""

    def log_learning(self, stamp_ns: int, learner: LearnerProgress | None, lane_f1: tuple[str, float] | None) -> None:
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
        url = f"rerun+http://{cfg.address}:{cfg.port}/proxy"
        if cfg.rerun == "save":
            self._rec.save(run_dir / "recording.rrd", default_blueprint=bp)
        elif cfg.rerun == "serve":
            self._rec.set_sinks(rr.GrpcServerSink(bind_ip=cfg.address, port=cfg.port),
                                rr.FileSink(str(run_dir / "recording.rrd")))
            self._rec.send_blueprint(bp)
            log.info("rerun: serving on %s; view it with `rerun --connect %s` (also recorded to recording.rrd)",
                     url, url)
        elif cfg.rerun == "spawn":
            _need_display()
            self._rec.spawn(port=cfg.port, default_blueprint=bp)
        else:
            self._rec.connect_grpc(url, default_blueprint=bp)
            log.info("rerun: streaming to the viewer at %s", url)
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._path: list[np.ndarray] = []
        self._lane_map: list[np.ndarray] = []  # the newest fused lane map's lanes, world xy (m)
        self._next_bev_ns: int | None = None
        self._learning: tuple[LearnerProgress | None, tuple[str, float] | None] = (None, None)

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
            self._lane_map = [lane.xy_m for lane in result.lane_map]
            self._rec.log("world/lane_map", rr.LineStrips3D([_lift(xy) for xy in self._lane_map],
                                                            colors=[255, 160, 0]))
        self.log_metrics(result.job.stamp_ns, result.timing_ms)

    def log_bev(self, stamp_ns: int, T_world_base: np.ndarray, bev: BevMap) -> None:
        """Every BEV_EVERY_S of sensor time: the accumulated BEV map north-up around the robot, the lane map over it."""
        if self._next_bev_ns is not None and stamp_ns < self._next_bev_ns:
            return
        self._next_bev_ns = stamp_ns + int(BEV_EVERY_S * 1e9)
        T_north_up = np.eye(4)
        T_north_up[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # heading +y: crop columns run along world x
        T_north_up[:2, 3] = T_world_base[:2, 3]
        crop = bev.mosaic(T_north_up, BEV_PX, BEV_RES_M).layers()  # its own copy: the crops' buffer stays small
        rgb = np.where((crop.count > 0)[..., None], np.moveaxis(crop.maps[2:5], 0, -1), 0).astype(np.uint8)
        self._rec.set_time("stamp", timestamp=stamp_ns * 1e-9)
        self._rec.log("bev/map", rr.Image(rgb).compress(jpeg_quality=80))
        to_px = _world_to_pixels(T_world_base[:2, 3])
        self._rec.log("bev/lane_map", rr.LineStrips2D([to_px(xy) for xy in self._lane_map], colors=[255, 160, 0]))
        self._rec.log("bev/ego", rr.Points2D(to_px(T_world_base[None, :2, 3]), radii=4.0, colors=[255, 0, 0]))

    def log_learning(self, stamp_ns: int, learner: LearnerProgress | None, lane_f1: tuple[str, float] | None) -> None:
        """The learning curve: the learner's newest loss, and the GEO F1 of the newest version map scored."""
        if (learner, lane_f1) == self._learning:
            return  # a point only when either changed
        self._learning = (learner, lane_f1)
        self._rec.set_time("stamp", timestamp=stamp_ns * 1e-9)
        if learner is not None and np.isfinite(learner.loss):
            self._rec.log("learning/loss", rr.Scalars(learner.loss))
        if lane_f1 is not None:
            self._rec.log("learning/lane_map_geo_f1", rr.Scalars(lane_f1[1]))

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


def _world_to_pixels(xy_centre: np.ndarray):
    """World xy (m) -> (col, row) of the north-up BEV image centred at `xy_centre`."""

    def to_px(xy: np.ndarray) -> np.ndarray:
        d = (np.asarray(xy, np.float64) - xy_centre) / BEV_RES_M
        return np.column_stack([d[:, 0] + BEV_PX / 2, BEV_PX / 2 - d[:, 1]]).astype(np.float32)

    return to_px


def _need_display() -> None:
    """`spawn` opens a native viewer window: without a display it fails slowly and keeps printing errors."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError("--viz spawn needs a display (DISPLAY is not set); on a headless robot use --viz serve "
                          "and connect a viewer to it, or --viz save")


def make_viz(cfg: VizConfig, run_dir: Path, robot_id: str) -> NullViz:
    """`RerunViz` unless `[viz] rerun = "off"`, chosen once (docs/architecture.md, Conventions)."""
    return NullViz() if cfg.rerun == "off" else RerunViz(cfg, run_dir, robot_id)
