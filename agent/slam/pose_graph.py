"""Pose graph: a node per local map, odometry between-factors, verified loop closures, iSAM2.

Every frame pose is kept relative to its node (`Anchor`), so the trajectory, the BEV map and the
tracks move with the optimised nodes (docs/architecture.md, stage 3; gtsam facts in docs/libraries.md §6).
A ground robot's base is level on average, so each node gets a weak roll/pitch prior (what an IMU's
gravity would give): on the simulated towns kiss-icp drifts in pitch, metres of
height over a drive, which would otherwise put revisits metres apart vertically.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from pydantic import Field

from agent.slam.loop_closure import LoopCloser, LoopClosureConfig, LoopResult
from agent.slam.odometry import OdometryStep
from agent.slam.poses import planar_pose, pose_distance, yaw_of
from core.config import Section

log = logging.getLogger(__name__)


class PoseGraphConfig(Section):
    """`[agent.pose_graph]`: nodes, factor noise and the closure gate."""

    node_spacing_m: float = Field(20.0, gt=0)
    local_map_range_m: float = Field(60.0, gt=0)
    odom_sigma_trans_per_m: float = Field(0.02, gt=0)
    odom_sigma_rot_rad_per_m: float = Field(0.001, gt=0)
    odom_sigma_min_trans_m: float = Field(0.02, gt=0)
    odom_sigma_min_rot_rad: float = Field(0.002, gt=0)
    loop_sigma_trans_m: float = Field(0.2, gt=0)
    loop_sigma_rot_rad: float = Field(0.02, gt=0)
    loop_kernel: Literal["cauchy", "huber"] = "cauchy"
    loop_kernel_scale: float = Field(3.0, gt=0)
    extra_iterations: int = Field(10, ge=0)
    gate_drift_per_m: float = Field(0.05, ge=0)
    gate_min_m: float = Field(3.0, ge=0)
    moved_threshold_m: float = Field(0.02, gt=0)
    level_sigma_rad: float = Field(0.01, ge=0)
    jump_sigma_trans_m: float = Field(100.0, gt=0)
    jump_sigma_rot_rad: float = Field(1.0, gt=0)
    loop_closure: LoopClosureConfig = LoopClosureConfig()


@dataclass(frozen=True, slots=True)
class Anchor:
    """A frame pose relative to its pose-graph node."""

    node_id: int
    T_node_base: np.ndarray  # (4, 4) float64


class PoseGraph:
    """Verbs: `add` a registered sweep, `close_loops` with whatever the detector has verified."""

    def __init__(self, cfg: PoseGraphConfig, closer: LoopCloser | None) -> None:
        self._cfg = cfg
        self._closer = closer
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(0.01)
        p.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(p)
        self._T_odom_node: list[np.ndarray] = []  # (4, 4) per node, odometry frame
        self._node_odometer_m: list[float] = []
        self._T_world_node = np.zeros((0, 4, 4))  # (K, 4, 4) current estimate
        self._odometer_m = 0.0
        self._last_T: np.ndarray | None = None
        self.stamps_ns: list[int] = []
        self.anchors: list[Anchor] = []
        self.T_odom_base: list[np.ndarray] = []
        self.accepted: list[LoopResult] = []
        self.rejected = 0
        self.rejected_across_jumps = 0  # closures between two segments of the run (agent/slam/continuity.py)
        self._node_segment: list[int] = []
        self._segment = 0
        self._split = False  # the next `add` starts a new segment

    @property
    def num_nodes(self) -> int:
        """Nodes so far."""
        return len(self._T_odom_node)

    @property
    def odometer_m(self) -> float:
        """Distance driven so far, m."""
        return self._odometer_m

    def split(self) -> None:
        """The pose jumped before the next sweep: it starts a new node in a new segment, tied to the last one
        only loosely, and no closure joins the two segments."""
        self._split = True
        self._segment += 1

    def add(self, step: OdometryStep) -> Anchor:
        """Anchor one registered sweep, starting a new node every node_spacing_m of travel (and after a split)."""
        if self._last_T is not None and not self._split:  # a jump is no distance driven
            self._odometer_m += float(np.linalg.norm(step.T_odom_base[:3, 3] - self._last_T[:3, 3]))
        self._last_T = step.T_odom_base
        if (not self._T_odom_node or self._split
                or self._odometer_m - self._node_odometer_m[-1] >= self._cfg.node_spacing_m):
            self._start_node(step.T_odom_base)
            self._split = False
        k = self.num_nodes - 1
        anchor = Anchor(k, np.linalg.inv(self._T_odom_node[k]) @ step.T_odom_base)
        if self._closer is not None:
            self._closer.add_frame(k, step.points_base, anchor.T_node_base)
        self.stamps_ns.append(step.stamp_ns)
        self.anchors.append(anchor)
        self.T_odom_base.append(step.T_odom_base)
        return anchor

    def close_loops(self, results: list[LoopResult] | None = None) -> dict[int, np.ndarray]:
        """Add verified closures (polled from the detector unless given); return {node: old T_world_node}
        for every node the optimisation moved."""
        if results is None:
            results = self._closer.poll() if self._closer else []
        added = 0
        for r in results:
            if r.accepted and self._node_segment[r.ref_id] != self._node_segment[r.query_id]:
                log.info("loop %d->%d refused: it spans a pose jump", r.ref_id, r.query_id)
                self.rejected_across_jumps += 1
                self.rejected += 1
            elif r.accepted and self._gate(r):
                log.info("loop %d->%d accepted (%s, overlap %.2f)", r.ref_id, r.query_id, r.proposed_by, r.overlap)
                self._isam.update(self._loop_factor(r), gtsam.Values())
                self.accepted.append(r)
                added += 1
            else:
                self.rejected += 1
        if not added:
            return {}
        for _ in range(self._cfg.extra_iterations):  # a large closure needs a few more passes
            self._isam.update()
        return self._refresh()

    def finish(self, timeout_s: float) -> dict[int, np.ndarray]:
        """Submit the open local map, wait for the detector, apply what it found."""
        if self._closer is None or not self.num_nodes:
            return {}
        self._closer.submit(self.num_nodes - 1, None, self._nearby(self.num_nodes - 1))
        return self.close_loops(self._closer.drain(timeout_s))

    def T_world_node(self, node_id: int) -> np.ndarray:
        """Current estimate of one node, (4, 4)."""
        return self._T_world_node[node_id]

    def world_pose(self, anchor: Anchor) -> np.ndarray:
        """Optimised T_world_base of an anchored frame."""
        return self._T_world_node[anchor.node_id] @ anchor.T_node_base

    def world_poses(self) -> np.ndarray:
        """(F, 4, 4) optimised T_world_base of every frame so far."""
        if not self.anchors:
            return np.zeros((0, 4, 4))
        nodes = np.array([a.node_id for a in self.anchors])
        rel = np.stack([a.T_node_base for a in self.anchors])
        return self._T_world_node[nodes] @ rel

    def _start_node(self, T_odom_node: np.ndarray) -> None:
        k = self.num_nodes
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            prior = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-4))
            graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T_odom_node), prior))
            values.insert(X(0), gtsam.Pose3(T_odom_node))
        else:
            if self._closer is not None:
                self._closer.submit(k - 1, None, self._nearby(k - 1))  # the map its frames built
            T_prev_cur = np.linalg.inv(self._T_odom_node[-1]) @ T_odom_node
            noise = (self._odom_noise(self._odometer_m - self._node_odometer_m[-1]) if not self._split else
                     gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, self._cfg.jump_sigma_rot_rad),
                                                           np.full(3, self._cfg.jump_sigma_trans_m)]))
            graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(T_prev_cur), noise))
            T_guess = self._T_world_node[k - 1] @ T_prev_cur
            values.insert(X(k), gtsam.Pose3(T_guess))
            if self._cfg.level_sigma_rad > 0:
                graph.add(self._level_prior(k, T_guess))
        self._isam.update(graph, values)
        self._T_odom_node.append(T_odom_node)
        self._node_odometer_m.append(self._odometer_m)
        self._node_segment.append(self._segment)
        self._refresh()

    def _level_prior(self, k: int, T_world_node: np.ndarray) -> gtsam.PriorFactorPose3:
        """Roll and pitch of node k near zero; yaw and position free (sigma 1e3)."""
        sigmas = np.r_[self._cfg.level_sigma_rad, self._cfg.level_sigma_rad, 1e3, 1e3, 1e3, 1e3]  # [rot, trans]
        level = planar_pose(T_world_node[0, 3], T_world_node[1, 3], yaw_of(T_world_node), T_world_node[2, 3])
        return gtsam.PriorFactorPose3(X(k), gtsam.Pose3(level), gtsam.noiseModel.Diagonal.Sigmas(sigmas))

    def _nearby(self, k: int) -> dict[int, np.ndarray]:
        """Older nodes whose estimate lies near node k, at least min_loop_path_m of travel back,
        with their planar T_ref_query guess: local maps are level in their node frames."""
        c = self._cfg.loop_closure
        older = np.nonzero((np.asarray(self._node_odometer_m[:k]) <= self._node_odometer_m[k] - c.min_loop_path_m)
                           & (np.asarray(self._node_segment[:k]) == self._node_segment[k]))[0]
        if not c.nearby_candidates or not len(older):
            return {}
        dist = np.linalg.norm(self._T_world_node[older, :2, 3] - self._T_world_node[k, :2, 3], axis=1)
        out = {}
        for i in np.argsort(dist)[: c.nearby_candidates]:
            if dist[i] <= c.nearby_radius_m:
                T = np.linalg.inv(self._T_world_node[older[i]]) @ self._T_world_node[k]
                out[int(older[i])] = planar_pose(T[0, 3], T[1, 3], yaw_of(T))
        return out

    def _odom_noise(self, dist_m: float) -> gtsam.noiseModel.Base:
        c = self._cfg
        rot = max(c.odom_sigma_rot_rad_per_m * dist_m, c.odom_sigma_min_rot_rad)
        trans = max(c.odom_sigma_trans_per_m * dist_m, c.odom_sigma_min_trans_m)
        return gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, rot), np.full(3, trans)])  # [rot, trans]

    def _loop_factor(self, r: LoopResult) -> gtsam.NonlinearFactorGraph:
        c = self._cfg
        sigmas = np.r_[np.full(3, c.loop_sigma_rot_rad), np.full(3, c.loop_sigma_trans_m)]
        base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
        est = (gtsam.noiseModel.mEstimator.Cauchy.Create(c.loop_kernel_scale) if c.loop_kernel == "cauchy"
               else gtsam.noiseModel.mEstimator.Huber.Create(c.loop_kernel_scale))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.BetweenFactorPose3(X(r.ref_id), X(r.query_id), gtsam.Pose3(r.T_ref_query),
                                           gtsam.noiseModel.Robust.Create(est, base)))
        return graph

    def _gate(self, r: LoopResult) -> bool:
        """A closure may not imply more drift than odometry can have built up between the two maps."""
        T_est = np.linalg.inv(self._T_world_node[r.ref_id]) @ self._T_world_node[r.query_id]
        err_m, _ = pose_distance(T_est, r.T_ref_query)
        path_m = self._node_odometer_m[r.query_id] - self._node_odometer_m[r.ref_id]
        limit = self._cfg.gate_min_m + self._cfg.gate_drift_per_m * path_m
        if err_m > limit:
            log.info("loop %d->%d rejected: implies %.1f m of drift, gate %.1f m",
                     r.ref_id, r.query_id, err_m, limit)
            return False
        return True

    def _refresh(self) -> dict[int, np.ndarray]:
        est = self._isam.calculateEstimate()
        old = self._T_world_node
        new = np.stack([est.atPose3(X(k)).matrix() for k in range(self.num_nodes)])
        self._T_world_node = new
        moved = np.linalg.norm(new[: len(old), :3, 3] - old[:, :3, 3], axis=1) > self._cfg.moved_threshold_m
        return {int(k): old[k] for k in np.nonzero(moved)[0]}
