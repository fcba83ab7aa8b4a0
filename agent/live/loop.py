"""The live half of the agent: inference, hot-swap, publishing and the dashboard, built once from the settings.

`agent/pipeline.py` calls `step` after the front end on every frame and `close` at the end. Per
frame it publishes the optimised pose and logs the sweep; at `[agent.inference] rate_hz` of sensor
time it crops the present BEV heading-up around the pose and offers it to the inference thread;
once a second of wall time it publishes status (docs/architecture.md, stages 7 and 8), with the state of the
learner and the replay daemon, so that a user sees when either is gone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from agent.config import AgentSettings
from agent.eval.version_maps import make_version_maps
from agent.lanes.raster import Grid
from agent.learner_link import LearnerLink
from agent.live.completion import CompletedInput, make_dslp_input, trajectory_cells
from agent.live.inference import Inference, InferenceResult, Job, inference_device, live_model, make_live_model
from agent.live.lane_worker import LaneWorker
from agent.live.publishers import AgentBus
from agent.live.viz import make_viz
from agent.mapping import Mapping
from agent.perception.bev.input import live_bev
from agent.records import Lag, LiveSummary, Status
from agent.replay_link import ReplayLink
from agent.run_dir import write_run_geojson
from agent.sources.base import SourceCounts
from agent.weights.watch import WeightsWatcher, hmac_key_from_env
from core.errors import ConfigError
from replay.schema import Frame

log = logging.getLogger(__name__)


class LiveLoop:
    """Verbs: `step` once per frame, `close` at the end (returns the summary's part)."""

    def __init__(self, settings: AgentSettings, session: zenoh.Session, run_dir: Path, weights: Path | None,
                 stop: threading.Event, *, learners: LearnerLink, replay: ReplayLink,
                 source_counts: Callable[[], SourceCounts] = SourceCounts,
                 odometry_restarts: Callable[[], int] = lambda: 0) -> None:
        """`source_counts`: the source's counters (frames, dropped, points...) for the status;
        `odometry_restarts`: how often the odometry child was restarted (agent/slam/odometry_worker.py)."""
        cfg = settings.agent.inference
        self._source_counts = source_counts
        self._odometry_restarts = odometry_restarts
        self._cfg, self._run_dir = cfg, run_dir
        self._learners, self._replay = learners, replay
        self._robot = settings.agent.robot_id
        self._bev_res_m = settings.agent.bev.resolution_m
        self._factor = round(cfg.resolution_m / self._bev_res_m)
        if self._factor < 1 or abs(self._factor * self._bev_res_m - cfg.resolution_m) > 1e-9:
            raise ConfigError(f"[agent.inference] resolution_m = {cfg.resolution_m} must be a whole multiple of "
                              f"[agent.bev] resolution_m = {self._bev_res_m}")
        key = hmac_key_from_env(cfg.hmac_key_env)
        self._device = inference_device(cfg)  # where the DSLP net runs; a missing GPU fails here, at start
        model = make_live_model(weights, key, self._device)
        self.start_weights = str(weights) if weights is not None else "untrained (random init, seed 0)"
        grid = Grid(cfg.grid_px, cfg.resolution_m)
        self._grid, self._past_ns = grid, int(settings.agent.world_model.trajectory_past_s * 1e9)
        dslp_input = make_dslp_input(settings.agent.world_model, weights, key, grid)
        self.bus = AgentBus(session, self._robot, cfg.resolution_m)
        self.viz = make_viz(settings.viz, run_dir, self._robot)
        self.version_maps = make_version_maps(settings.agent.lanes, grid, run_dir / "gt" / "lanes.geojson")
        self._lanes = LaneWorker(settings.agent.lanes, grid, cfg.lane_map_max_refits, cfg.lanes_nice)
        self.inference = Inference(cfg, self._lanes, model, self._publish, stop, dslp_input=dslp_input)
        # a learner's directory this process can read: the bytes need not cross the bus
        local = [d for d in (weights if weights is not None and weights.is_dir() else None, learners.weights_dir)
                 if d is not None]  # the child's directory may not exist yet
        current = model.manifest.version if model.manifest else 0
        self.watcher = WeightsWatcher(session, self._offer_dslp, current=current, hmac_key=key,
                                      timeout_s=cfg.fetch_timeout_s, local_dirs=local,
                                      model_args=model.net.args.to_dict(), crops=self.inference.recent_crops,
                                      reference=self.inference.reference)
        # the world model's own version line, swapped like the DSLP weights; none without it
        self.world_watcher = (WeightsWatcher(session, dslp_input.offer, current=dslp_input.manifest.version,
                                             hmac_key=key, timeout_s=cfg.fetch_timeout_s, local_dirs=local,
                                             kind="world_model", model_args=dslp_input.manifest.model_args)
                              if isinstance(dslp_input, CompletedInput) else None)
        self._next_infer_ns: int | None = None
        self._next_status_s = time.monotonic() + 1.0
        self._frames = 0
        self._start_s = time.monotonic()

    def step(self, frame: Frame, mapping: Mapping) -> None:
        """Publish the pose, log the frame, offer inference when due, status once a second."""
        graph = mapping.graph
        T_world_base = graph.world_pose(graph.anchors[-1])
        idx = len(graph.anchors) - 1
        self._frames += 1
        self.bus.publish_pose(frame.stamp_ns, T_world_base)
        if mapping.moved:
            self.inference.reanchor(mapping.moved)
        tracks = {t.track_id: t.x[:2] for t in mapping.tracker.all_tracks() if t.last_ns == frame.stamp_ns}
        self.viz.log_frame(idx, frame.stamp_ns, T_world_base, frame.sweep.points, frame.T_base_lidar, tracks)
        self.viz.log_bev(frame.stamp_ns, T_world_base, mapping.bev)
        if self._next_infer_ns is None or frame.stamp_ns >= self._next_infer_ns:
            self._next_infer_ns = frame.stamp_ns + int(1e9 / self._cfg.rate_hz)
            if self.inference.waiting:
                self.inference.skip()
            else:
                self._offer(frame, mapping, T_world_base, idx)
        if time.monotonic() >= self._next_status_s:
            self._next_status_s = time.monotonic() + 1.0
            status = self.status(mapping)
            self.bus.publish_status(status)
            self.viz.log_metrics(frame.stamp_ns, {"frame_hz": status.frame_hz,
                                                  "inference_lag_s": status.inference_lag_s,
                                                  "frames_skipped_by_inference": status.frames_skipped_by_inference})
            self.viz.log_learning(frame.stamp_ns, self._learners.progress(), self.version_maps.latest())

    def _offer(self, frame: Frame, mapping: Mapping, T_world_base: np.ndarray, idx: int) -> None:
        """Crop around the pose, cropped at the map's resolution and resampled like the learner's crops
        (bev_input.py), and hand the job to the inference thread."""
        graph = mapping.graph
        f, n = self._factor, self._cfg.grid_px
        crop = mapping.bev.crop_layers(T_world_base, n * f, self._bev_res_m)
        seen = crop.count.reshape(n, f, n, f).max(axis=(1, 3)) > 0  # a net cell with any seen map cell
        paths = mapping.paths(frame.stamp_ns - self._past_ns, frame.stamp_ns)
        traj = trajectory_cells(paths, T_world_base, frame.stamp_ns, self._past_ns, self._grid)
        node = graph.anchors[-1].node_id
        self.inference.offer(Job(idx, frame.stamp_ns, T_world_base, live_bev(crop, f), time.monotonic(),
                                 seen, traj, node, graph.T_world_node(node).copy(), mapping.continuity.segment))

    def status(self, mapping: Mapping) -> Status:
        """Rates, lag, counts and the live model version (the `dslp/<robot>/status` JSON)."""
        inf = self.inference
        wall_s = max(time.monotonic() - self._start_s, 1e-9)
        return Status(
            robot_id=self._robot, wall_s=round(wall_s, 3), frames=self._frames,
            frame_hz=round(self._frames / wall_s, 3), inferences=inf.done, inference_hz=round(inf.done / wall_s, 3),
            inference_lag_s=round(float(np.median(inf.lag_s[-10:])), 3) if inf.lag_s else None,
            frames_skipped_by_inference=inf.skipped, samples=mapping.samples.finalised,
            loop_closures=len(mapping.graph.accepted), distance_m=round(mapping.graph.odometer_m, 1),
            model_version=inf.model.version or "untrained", start_weights=self.start_weights,
            versions_live=tuple(inf.live), versions_refused=self.watcher.refused_total, source=self._source_counts(),
            world_model_version=inf.dslp_input.version or None,
            world_model_versions_live=tuple(inf.dslp_input.versions_live),
            learner=self._learners.state(), replay=self._replay.state(), worker_restarts=self.worker_restarts(mapping))

    def worker_restarts(self, mapping: Mapping) -> dict[str, int]:
        """Restarts of each child that is restarted when it dies (core/worker.py `restart`), by process name."""
        return {"dslp-odometry": self._odometry_restarts(), "dslp-loops": mapping.loop_closer_restarts,
                "dslp-lanes": self._lanes.restarts, "dslp-scorer": self.version_maps.restarts}

    def close(self, mapping: Mapping) -> LiveSummary:
        """Stop the watcher and the thread, write lane_map.geojson, close viz and bus; the summary's part."""
        self.watcher.close()
        if self.world_watcher is not None:
            self.world_watcher.close()
        self.inference.close()
        self.inference.reanchor(mapping.moved)  # the closures `mapping.finish` applied (the thread has stopped)
        by_version = self.version_maps.close()
        geojson = self.bus.publish_lane_map(self.inference.final_map())
        self._lanes.close()
        write_run_geojson(self._run_dir / "lane_map.geojson", geojson, self._run_dir)  # WGS84 where geo-referenced
        self.viz.close()
        status = self.status(mapping)
        self.bus.close()
        lag = self.inference.lag_s
        lag_s = Lag(round(float(np.median(lag)), 3), round(float(np.percentile(lag, 95)), 3)) if lag else None
        return LiveSummary(
            start_weights=self.start_weights, model_version=status.model_version,
            versions_live=tuple(self.inference.live), versions_refused=tuple(self.watcher.refused),
            world_model_version=status.world_model_version, world_model_versions_live=status.world_model_versions_live,
            world_model_versions_refused=tuple(self.world_watcher.refused) if self.world_watcher else (),
            inferences=self.inference.done, inference_offered=self.inference.offered,
            frames_skipped_by_inference=self.inference.skipped,
            inference_lag_s=lag_s,
            lane_map_by_version=tuple(by_version))

    def _offer_dslp(self, net, manifest, arrival) -> None:
        # on the weights worker: a verified net goes to the inference thread
        self.inference.offer_weights(live_model(net, manifest, self._device), arrival)

    def _publish(self, result: InferenceResult) -> None:
        # on the inference thread: bus, dashboard, and the version's own lane map
        self.bus.publish_inference(result)
        self.viz.log_inference(result)
        self.version_maps.add(result)
