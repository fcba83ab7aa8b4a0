"""Loop closure off the frame loop: map-closures candidates, verified by ICP and an overlap test.

kiss-icp's and map-closures' Python bindings hold the GIL for the whole call (a thread stalled the
frame loop by ~1 s in a measurement), so detection runs in a child process, not a thread: the frame
loop only puts finished local maps on a queue and polls for verified closures (DESIGN.md stage 3).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue
import time
from dataclasses import dataclass

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from replay.config import Section

log = logging.getLogger(__name__)


class LoopClosureConfig(Section):
    """`[agent.pose_graph.loop_closure]`: candidate search (map-closures 2.2) and verification."""

    enabled: bool = True
    density_map_resolution_m: float = Field(0.5, gt=0)
    density_threshold: float = Field(0.05, gt=0)
    hamming_distance_threshold: int = Field(50, ge=1)
    min_candidate_inliers: int = Field(5, ge=1)
    icp_voxel_size_m: float = Field(1.0, gt=0)
    icp_max_correspondence_m: float = Field(1.5, gt=0)
    max_icp_shift_m: float = Field(2.0, gt=0)
    inlier_distance_m: float = Field(0.5, gt=0)
    min_overlap: float = Field(0.5, gt=0, le=1)
    min_height_m: float = 0.3


@dataclass(frozen=True, slots=True)
class LoopResult:
    """One checked candidate: `T_ref_query` maps query-map points into the reference map frame."""

    ref_id: int  # older local map
    query_id: int  # newer local map
    T_ref_query: np.ndarray  # (4, 4) float64, after ICP
    candidate_inliers: int
    overlap: float  # share of query points within inlier_distance_m of the reference after ICP
    accepted: bool
    reason: str  # why it was rejected; "" when accepted


def verify(cfg: LoopClosureConfig, ref_points: np.ndarray, query_points: np.ndarray,
           T_guess: np.ndarray) -> tuple[np.ndarray, float, str]:
    """Refine T_ref_query by ICP of the two local maps; return (T, overlap, rejection reason or "")."""
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration
    from kiss_icp.voxelization import voxel_down_sample

    # ground points are left out: their scan rings, not the geometry, would lock the alignment
    ref_points, query_points = (np.asarray(p, np.float64) for p in (ref_points, query_points))
    ref = voxel_down_sample(ref_points[ref_points[:, 2] > cfg.min_height_m], cfg.icp_voxel_size_m * 0.5)
    query = voxel_down_sample(query_points[query_points[:, 2] > cfg.min_height_m], cfg.icp_voxel_size_m)
    vmap = VoxelHashMap(voxel_size=cfg.icp_voxel_size_m, max_distance=1e6, max_points_per_voxel=20)
    vmap.add_points(ref)
    icp = Registration(max_num_iterations=100, convergence_criterion=1e-4, max_num_threads=1)
    T = icp.align_points_to_map(query, vmap, T_guess, cfg.icp_max_correspondence_m,
                                cfg.icp_max_correspondence_m / 3.0)
    shift = float(np.linalg.norm(T[:3, 3] - T_guess[:3, 3]))
    dist, _ = cKDTree(ref).query(query @ T[:3, :3].T + T[:3, 3], distance_upper_bound=cfg.inlier_distance_m)
    overlap = float(np.mean(np.isfinite(dist)))
    if shift > cfg.max_icp_shift_m:
        return T, overlap, f"ICP moved {shift:.1f} m from the candidate"
    if overlap < cfg.min_overlap:
        return T, overlap, f"overlap {overlap:.2f} < {cfg.min_overlap}"
    return T, overlap, ""


class LoopCloser:
    """The frame loop's handle on the detection process: `submit` local maps, `poll` results."""

    def __init__(self, cfg: LoopClosureConfig) -> None:
        ctx = mp.get_context("spawn")
        self._in: mp.Queue = ctx.Queue()
        self._out: mp.Queue = ctx.Queue()
        self._proc = ctx.Process(target=_serve, args=(cfg.model_dump(), self._in, self._out),
                                 name="dslp-loops", daemon=True)
        self._proc.start()
        self.pending = 0

    def submit(self, map_id: int, points: np.ndarray) -> None:
        """Queue a finished local map (M, 3) in its own node frame; ids are consecutive from 0."""
        self._in.put((map_id, np.asarray(points, np.float32)))
        self.pending += 1

    def poll(self, timeout_s: float = 0.0) -> list[LoopResult]:
        """Results ready now; with timeout_s > 0, wait that long for the next message first."""
        out: list[LoopResult] = []
        wait = timeout_s
        while True:
            try:
                item = self._out.get(timeout=wait) if wait > 0 else self._out.get_nowait()
            except queue.Empty:
                return out
            wait = 0.0
            if item is None:  # the process finished one map
                self.pending -= 1
            else:
                out.append(item)

    def drain(self, timeout_s: float) -> list[LoopResult]:
        """Wait until every submitted map is processed (at most timeout_s); return the results."""
        deadline = time.monotonic() + timeout_s
        results: list[LoopResult] = []
        while self.pending > 0 and self._proc.is_alive() and time.monotonic() < deadline:
            results += self.poll(timeout_s=min(0.5, max(deadline - time.monotonic(), 0.01)))
        if self.pending > 0:
            log.warning("loop closure: %d local maps left unprocessed", self.pending)
        return results

    def close(self) -> None:
        """Stop the detection process."""
        if self._proc.is_alive():
            self._in.put(None)
            self._proc.join(timeout=5.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join()


def _serve(cfg_dict: dict, inbox: mp.Queue, outbox: mp.Queue) -> None:
    """Detection process: add each map to map-closures, verify its candidates against stored maps."""
    from kiss_icp.voxelization import voxel_down_sample
    from map_closures.config import MapClosuresConfig
    from map_closures.map_closures import MapClosures

    cfg = LoopClosureConfig(**cfg_dict)
    closer = MapClosures(MapClosuresConfig(
        density_map_resolution=cfg.density_map_resolution_m, density_threshold=cfg.density_threshold,
        hamming_distance_threshold=cfg.hamming_distance_threshold,
        inliers_threshold=cfg.min_candidate_inliers,
    ))
    stored: dict[int, np.ndarray] = {}
    while (item := inbox.get()) is not None:
        map_id, points = item
        points = np.asarray(points, np.float64)
        stored[map_id] = voxel_down_sample(points, cfg.icp_voxel_size_m * 0.5).astype(np.float32)
        for c in closer.get_closures(map_id, points):
            # the C++ side ignores the inlier threshold (LIBRARIES.md section 5)
            if c.number_of_inliers <= cfg.min_candidate_inliers or c.source_id not in stored:
                continue
            T_guess = np.linalg.inv(np.asarray(c.pose))  # c.pose maps ref points into the query frame
            T, overlap, reason = verify(cfg, stored[c.source_id], points, T_guess)
            outbox.put(LoopResult(c.source_id, c.target_id, T, int(c.number_of_inliers), overlap,
                                  reason == "", reason))
        outbox.put(None)
