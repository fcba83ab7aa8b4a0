"""The mapping stages between the source and the live loop: odometry -> pose graph -> tracker -> BEV map -> samples.

`agent/pipeline.py` owns the frame loop and calls `step` once per frame and `finish` at the end; `Mapping`
only chains the stages (docs/architecture.md, "The agent, stage by stage", stages 2-6) and keeps their timings
and outputs.
"""

from __future__ import annotations

import bisect
import json
import logging
import time
from pathlib import Path

import numpy as np

from agent.eval.slam import ate_rmse_segments, false_closures, tracker_metrics
from agent.eval.truth_log import TruthLog
from agent.perception.bev.map import BevMap, classify_points
from agent.perception.detection import frame_ground, make_detector
from agent.perception.tracker import Tracker
from agent.perception.trajectories import WorldPath, ego_path, track_path
from agent.records import MappingSummary, TruthScores
from agent.samples.builder import LaneTruth, SampleBuilder, SampleSink
from agent.slam.continuity import Continuity
from agent.slam.loop_closure import LoopCloser
from agent.slam.odometry import Odometry
from agent.slam.odometry_worker import Registered
from agent.slam.pose_graph import PoseGraph
from agent.slam.tum import TumWriter
from core.errors import SensorError
from core.growable import Growable
from replay.schema import Frame

log = logging.getLogger(__name__)

STAGES = ("odometry", "pose_graph", "tracker", "bev", "samples")
EVICT_EVERY = 10  # frames between BEV memory checks
TRACK_EVAL_RANGE_M = 40.0  # ground-truth vehicles this close to the ego count in the tracker metrics
JUMPS_LISTED = 20  # pose jumps listed in the summary (all are counted)


class Mapping:
    """Verbs: `step` one frame, `finish` the run (closures drained, poses and summary written)."""

    def __init__(self, cfg, robot_id: str, sink: SampleSink, run_dir: Path, lanes: LaneTruth | None = None,
                 first_seq: int = 0) -> None:
        """cfg is the `[agent]` section; each stage gets only its own sub-table; `lanes`: the source's ground truth."""
        loops = cfg.pose_graph.loop_closure
        self._closer = LoopCloser(loops, cfg.pose_graph.local_map_range_m) if loops.enabled else None
        self._box_margin_m = cfg.bev.box_margin_m
        self._odometry_cfg = cfg.odometry
        self._odometry: Odometry | None = None  # in this process, made on first use (not with OdometryProcess)
        self.graph = PoseGraph(cfg.pose_graph, self._closer)
        self.continuity = Continuity(cfg.continuity)
        self._segment = Growable((), np.int32)  # per registered frame: its segment between pose jumps
        self._detection_cfg = cfg.detection  # its ground settings give the frame's ground grid
        self.detector = make_detector(cfg.detection)  # the source's boxes or the lidar's ([agent.detection])
        self.tracker = Tracker(cfg.tracker)
        self.bev = BevMap(cfg.bev, run_dir / "bev_spill")
        self.samples = SampleBuilder(cfg.samples, robot_id, sink, lanes, first_seq)
        self._run_dir = run_dir
        self.timings_s: dict[str, Growable] = {s: Growable() for s in STAGES}
        self.skipped = 0
        self.moved: dict[int, np.ndarray] = {}  # {node: new T_world_node} of the last closure (the lane map follows)
        self._truth = TruthLog(TRACK_EVAL_RANGE_M)

    @property
    def loop_closer_restarts(self) -> int:
        """Loop-closure processes started in place of one that died (agent/slam/loop_closure.py)."""
        return self._closer.restarts if self._closer is not None else 0

    def step(self, frame: Frame, registered: Registered | None = None) -> dict[str, float]:
        """Process one frame; returns the seconds each stage took (empty if the frame was skipped).

        `registered`: the frame's odometry from `agent/slam/odometry_worker.py` (its stage time is the child's
        CPU time); None registers the frame here.
        """
        t = {s: 0.0 for s in STAGES}
        t0 = time.perf_counter()
        try:
            if registered is None:
                if self._odometry is None:
                    self._odometry = Odometry(self._odometry_cfg)
                odom = self._odometry.register(frame)
            elif isinstance(registered.odometry, SensorError):
                raise registered.odometry
            else:
                odom = registered.odometry
        except SensorError as e:
            log.warning("frame %d skipped: %s", frame.seq, e)
            self.skipped += 1
            return {}
        t1 = time.perf_counter()
        # a pose that broke the physical limits splits the run: nothing below joins its two sides
        truth = frame.truth.T_world_base if frame.truth is not None else None
        if self.continuity.check(frame.stamp_ns, odom.T_odom_base, odom.health, truth) is not None:
            self.graph.split()
            self.samples.split(self.graph.odometer_m)
            self.bev.split()
        self._segment.append(self.continuity.segment)
        anchor = self.graph.add(odom)
        idx = len(self.graph.anchors) - 1
        T_before = self.graph.world_pose(anchor)
        moved = self.graph.close_loops()
        self.moved = {n: self.graph.T_world_node(n) for n in moved}
        if moved:
            self.bev.reanchor(moved, self.graph.T_world_node)
            self.tracker.shift(self.graph.world_pose(anchor) @ np.linalg.inv(T_before))
        T_world_base = self.graph.world_pose(anchor)
        t2 = time.perf_counter()
        # the ground once a frame, for the lidar detector and the BEV's lidar layers (docs/method.md §2)
        ground = frame_ground(self._detection_cfg, odom.points_base)
        detections = self.detector.boxes(frame, odom.points_base, T_world_base, ground)
        step = self.tracker.update(idx, frame.stamp_ns, detections, T_world_base @ frame.T_base_lidar,
                                   frame.T_base_lidar)
        t3 = time.perf_counter()
        tracked = [i for i, tid in enumerate(step.track_ids) if tid >= 0]
        T_lidar_base = np.linalg.inv(frame.T_base_lidar)
        p_lidar = odom.points_base @ T_lidar_base[:3, :3].T + T_lidar_base[:3, 3]
        cls = classify_points(p_lidar, tuple(detections[i] for i in tracked), step.moving[tracked],
                              self._box_margin_m)
        height_m = odom.points_base[:, 2] - ground.at(odom.points_base[:, :2])
        self.bev.accumulate(frame.sweep, odom.points_base, cls, T_world_base, anchor, height_m)
        self.bev.rebuild(T_world_base[:2, 3], self.graph.T_world_node)  # what closures made stale, a budget a frame
        if idx % EVICT_EVERY == 0:
            self.bev.evict(T_world_base[:2, 3], self.graph.T_world_node)
        t4 = time.perf_counter()
        self.samples.advance(idx, frame.stamp_ns, self.graph.odometer_m, T_world_base, self.bev,
                             self._frame_pose, self.paths)
        t5 = time.perf_counter()
        if frame.truth is not None:
            self._truth.add(frame.truth)
        odometry_s = t1 - t0 if registered is None else registered.cpu_ms / 1e3
        for name, dt in zip(STAGES, (odometry_s, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
            t[name] = dt
            self.timings_s[name].append(dt)
        return t

    def paths(self, t0_ns: int, t1_ns: int) -> list[WorldPath]:
        """Ego and confirmed tracks overlapping [t0, t1], resolved through the current poses.

        Only the frames from the window's (or an overlapping track's) first one on are resolved: all
        of them each time made this stage grow with the length of the run.
        """
        tracks = [tr for tr in self.tracker.all_tracks()
                  if tr.moving and tr.stamps_ns[-1] >= t0_ns and tr.stamps_ns[0] <= t1_ns]
        stamps = self.graph.stamps_ns
        lo = min([bisect.bisect_left(stamps, t0_ns), *(tr.frames[0] for tr in tracks)])
        poses = self._world_poses(lo)
        out = [ego_path(np.asarray(stamps[lo:]), poses)]
        for tr in tracks:
            out.append(track_path(tr.track_id, tr.label, tr.stamps_ns, np.asarray(tr.frames) - lo, tr.p_base.view(),
                                  poses))
        return out

    def _world_poses(self, first: int) -> np.ndarray:
        """(F - first, 4, 4) optimised T_world_base of the frames from `first` on."""
        anchors = self.graph.anchors[first:]
        nodes = np.array([a.node_id for a in anchors], np.int64)
        T_node = {int(n): self.graph.T_world_node(int(n)) for n in np.unique(nodes)}
        T_world_node = np.stack([T_node[int(n)] for n in nodes]) if len(nodes) else np.zeros((0, 4, 4))
        return T_world_node @ np.stack([a.T_node_base for a in anchors]) if len(nodes) else T_world_node

    def finish(self, closure_timeout_s: float = 60.0) -> MappingSummary:
        """Finish the samples in the making, apply the last closures, write poses_odom.tum / poses.tum and
        slam_summary.json; return the summary's part."""
        self.samples.close()
        moved = self.graph.finish(closure_timeout_s)
        self.moved = {n: self.graph.T_world_node(n) for n in moved}
        if moved:
            self.bev.reanchor(moved, self.graph.T_world_node)
        if self._closer is not None:
            self._closer.close()
        stamps = np.asarray(self.graph.stamps_ns)
        est = self.graph.world_poses()
        odom = np.stack(self.graph.T_odom_base) if stamps.size else np.zeros((0, 4, 4))
        self._run_dir.mkdir(parents=True, exist_ok=True)
        for name, poses in (("poses_odom.tum", odom), ("poses.tum", est)):
            tum = TumWriter(self._run_dir / name)
            for s, T in zip(stamps.tolist(), poses, strict=True):
                tum.write(s, T)
            tum.close()
        truth = self._against_truth(stamps, est, odom) if len(self._truth) == len(stamps) and len(stamps) > 1 else None
        summary = MappingSummary(
            frames=len(stamps), frames_skipped=self.skipped, distance_m=round(self.graph.odometer_m, 1),
            pose_graph_nodes=self.graph.num_nodes, loop_closures_accepted=len(self.graph.accepted),
            loop_closures_rejected=self.graph.rejected, samples=self.samples.finalised,
            samples_rejected=self.samples.rejected, tracks=len(self.tracker.all_tracks()),
            stage_median_ms={s: round(1e3 * float(np.median(v.view())), 2)
                             for s, v in self.timings_s.items() if len(v)},
            truth=truth, pose_jumps=len(self.continuity.jumps), segments=self.continuity.segment + 1,
            loop_closures_refused_across_jumps=self.graph.rejected_across_jumps,
            jumps=tuple(j.to_json() for j in self.continuity.jumps[:JUMPS_LISTED]))
        (self._run_dir / "slam_summary.json").write_text(json.dumps(summary.to_json(), indent=2))
        return summary

    def _against_truth(self, stamps: np.ndarray, est: np.ndarray, odom: np.ndarray) -> TruthScores:
        gt = self._truth.poses()
        first = {}
        for i, a in enumerate(self.graph.anchors):
            first.setdefault(a.node_id, gt[i])
        # every confirmed track (a car seen only while it waits at a light is still tracked), resolved
        # through the true poses (the tracker on its own) and through the optimised ones (with SLAM error)
        metrics, slam = (
            tracker_metrics([track_path(t.track_id, t.label, t.stamps_ns, t.frames, t.p_base.view(), poses)
                             for t in self.tracker.all_tracks()], stamps, gt[:, :2, 3], self._truth.vehicle_ids,
                            self._truth.vehicle_pose, range_m=TRACK_EVAL_RANGE_M)
            for poses in (gt, est))
        segment = self._segment.view()
        ate_m, ate_segments_m = ate_rmse_segments(est, gt, segment)
        return TruthScores(
            ate_alignment="SE(3) Umeyama, no scale, per segment between pose jumps", ate_rmse_m=round(ate_m, 3),
            ate_rmse_odom_m=round(ate_rmse_segments(odom, gt, segment)[0], 3),
            loop_closures_false=false_closures(self.graph.accepted, first),
            tracked_path_coverage=metrics["tracked_path_coverage"], identity_switches=metrics["identity_switches"],
            gt_path_positions=metrics["gt_path_positions"],
            tracked_path_coverage_slam_poses=slam["tracked_path_coverage"],
            identity_switches_slam_poses=slam["identity_switches"], ate_rmse_segments_m=ate_segments_m)

    def _frame_pose(self, idx: int) -> np.ndarray:
        return self.graph.world_pose(self.graph.anchors[idx])
