"""Loop closure off the frame loop: candidates from map-closures and from the pose graph's own
estimate (nearby older nodes), each verified by ICP and an overlap test.

kiss-icp's and map-closures' Python bindings hold the GIL for the whole call (a thread stalled the
frame loop), so detection runs in a child process, not a thread: the frame
loop only puts sweeps and finished-map notices on a queue and polls for verified closures (docs/architecture.md,
stage 3); the local maps are built in the child too.
On the simulated towns map-closures alone proposes too little: their density images (walls as thin
lines, tree rings, a grid of look-alike blocks) give few ORB inliers on true revisits, as many as on
false ones, so the nearby-node proposals carry most closures there. Memory stays bounded: only the
newest `max_maps` local maps are kept, and the map-closures database, which never forgets a map
(docs/libraries.md §5), is rebuilt from them when it holds twice as many.
A detection process that dies is started again (core/worker.py `restart`): its local maps and the
candidates it had not answered are lost, so no closure reaches back before the restart; the maps
built after it close loops among themselves as before (docs/reliability.md).

A street walled by one continuous facade on each side (central Helsinki's perimeter blocks) lets two
local maps overlap well at any shift along it, so overlap alone accepted a closure metres off there.
Verification therefore also asks whether the aligned maps constrain every horizontal
direction: the surface normals at the matched reference points must not all be perpendicular to one
direction (the degeneracy measure of Zhang, Kaess and Singh, ICRA 2016, on the translation block).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from core.config import Section
from core.errors import WorkerError
from core.worker import Child, Worker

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
    max_icp_shift_m: float = Field(5.0, gt=0)
    inlier_distance_m: float = Field(0.5, gt=0)
    min_overlap: float = Field(0.5, gt=0, le=1)
    min_height_m: float = 0.3
    min_constraint_ratio: float = Field(0.05, ge=0, le=1)
    normal_neighbours: int = Field(10, ge=3)
    nearby_candidates: int = Field(2, ge=0)
    nearby_radius_m: float = Field(25.0, gt=0)
    min_loop_path_m: float = Field(100.0, ge=0)
    max_maps: int = Field(200, ge=8)


@dataclass(frozen=True, slots=True)
class LoopResult:
    """One checked candidate: `T_ref_query` maps query-map points into the reference map frame."""

    ref_id: int  # older local map
    query_id: int  # newer local map
    T_ref_query: np.ndarray  # (4, 4) float64, after ICP
    candidate_inliers: int  # map-closures ORB inliers; 0 for a nearby-node proposal
    overlap: float  # share of query points within inlier_distance_m of the reference after ICP
    accepted: bool
    reason: str  # why it was rejected; "" when accepted
    proposed_by: str = "map-closures"  # or "nearby": the pose graph's estimate put the maps together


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
    tree = cKDTree(ref)
    dist, match = tree.query(query @ T[:3, :3].T + T[:3, 3], distance_upper_bound=cfg.inlier_distance_m)
    inlier = np.isfinite(dist)
    overlap = float(np.mean(inlier))
    if shift > cfg.max_icp_shift_m:
        return T, overlap, f"ICP moved {shift:.1f} m from the candidate"
    if overlap < cfg.min_overlap:
        return T, overlap, f"overlap {overlap:.2f} < {cfg.min_overlap}"
    ratio = constraint_ratio(ref, tree, match[inlier], cfg.normal_neighbours)
    if ratio < cfg.min_constraint_ratio:
        return T, overlap, f"degenerate: constraint ratio {ratio:.3f} < {cfg.min_constraint_ratio} (a corridor)"
    return T, overlap, ""


def constraint_ratio(ref: np.ndarray, tree: cKDTree, matched: np.ndarray, neighbours: int) -> float:
    """Weakest over strongest eigenvalue of the horizontal point-to-plane information at the matched
    reference points (0: one horizontal direction unconstrained, 1: all alike).

    Args:
        ref: (M, 3) reference points, indexed by `matched` (K,) and searched by `tree`.
    """
    if len(matched) < neighbours:
        return 0.0
    _, nb = tree.query(ref[matched], k=neighbours)
    local = ref[nb] - ref[nb].mean(axis=1, keepdims=True)  # (K, n, 3)
    _, vecs = np.linalg.eigh(np.einsum("kni,knj->kij", local, local))
    n_xy = vecs[:, :2, 0]  # horizontal part of each normal (the smallest eigenvector), (K, 2)
    ev = np.linalg.eigvalsh(n_xy.T @ n_xy)
    return float(ev[0] / ev[1]) if ev[1] > 0 else 0.0


class LoopCloser:
    """The frame loop's handle on the detection process: `submit` local maps, `poll` results."""

    def __init__(self, cfg: LoopClosureConfig, local_map_range_m: float = 60.0) -> None:
        """`local_map_range_m`: points kept in a local map built from frames (`add_frame`), around its node."""
        self._worker = Worker("dslp-loops", _serve, cfg.model_dump(), local_map_range_m)
        self._newest_fed = -1  # the newest map id a sweep was sent for
        self._lost_through = -1  # maps up to this id were being built by a process that died: never submitted
        self.pending = 0

    @property
    def restarts(self) -> int:
        """Detection processes started in place of one that died."""
        return self._worker.restarts

    def add_frame(self, map_id: int, points_base: np.ndarray, T_node_base: np.ndarray) -> None:
        """Integrate one sweep (N, 3) into local map `map_id`, built in the detection process: map-closures'
        voxel map holds the GIL at every sweep, time the frame loop cannot spare on 2 cores."""
        if not self._worker.is_alive():  # its queue would grow by a sweep a frame with nobody reading it
            self._restart(f"the dslp-loops process exited (code {self._worker.exitcode})")
        if map_id <= self._lost_through:  # the new process would build it from its last sweeps alone
            return
        self._newest_fed = max(self._newest_fed, map_id)
        self._send(("frame", map_id, np.asarray(points_base, np.float32), np.asarray(T_node_base, np.float64)))

    def submit(self, map_id: int, points: np.ndarray | None = None,
               guesses: dict[int, np.ndarray] | None = None) -> None:
        """Queue a finished local map: (M, 3) points in its own node frame, or None for the map its frames
        built (`add_frame`); ids are consecutive from 0.

        Args:
            guesses: older map id -> (4, 4) T_ref_query from the pose graph, to verify as well.
        """
        if points is None and map_id <= self._lost_through:
            return  # its sweeps died with the process that built it
        pts = None if points is None else np.asarray(points, np.float32)
        if self._send(("map", map_id, pts, dict(guesses or {}))):
            self.pending += 1

    def poll(self, timeout_s: float = 0.0) -> list[LoopResult]:
        """Results ready now; with timeout_s > 0, wait that long for the next message first."""
        out: list[LoopResult] = []
        wait = timeout_s
        while True:
            try:
                item = self._worker.recv(wait)
            except TimeoutError:
                return out
            except WorkerError as e:  # it died: a new one takes the next maps
                self._restart(str(e).splitlines()[0])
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
        while self.pending > 0 and self._worker.is_alive() and time.monotonic() < deadline:
            results += self.poll(timeout_s=min(0.5, max(deadline - time.monotonic(), 0.01)))
        if self.pending > 0:
            log.warning("loop closure: %d local maps left unprocessed", self.pending)
        return results

    def close(self) -> None:
        """Stop the detection process; results not polled by now are dropped."""
        self._worker.stop(timeout_s=5.0)

    def _send(self, msg: tuple) -> bool:
        """Hand the process a message; False when it had died (it is restarted, the message is dropped)."""
        try:
            self._worker.send(msg)
            return True
        except WorkerError as e:
            self._restart(str(e).splitlines()[0])
            return False

    def _restart(self, why: str) -> None:
        """A new detection process in place of the dead one (WorkerError once too many died); what it lost."""
        self._worker.restart(why)
        log.warning("loop closure: the new process starts with no local maps; %d submitted maps are lost, and the "
                    "maps up to %d are never submitted", self.pending, self._newest_fed)
        self.pending, self._lost_through = 0, self._newest_fed


class _Database:
    """map-closures over the newest max_maps local maps; the detection process's state."""

    def __init__(self, cfg: LoopClosureConfig) -> None:
        self._cfg = cfg
        self.maps: dict[int, np.ndarray] = {}  # node id -> (M, 3) float32, voxel-downsampled, insertion order
        self._start()

    def add(self, map_id: int, points: np.ndarray) -> list[tuple[int, np.ndarray, int]]:
        """Store a map and query map-closures; returns (ref id, T_ref_query guess, inliers) candidates."""
        from kiss_icp.voxelization import voxel_down_sample

        self.maps[map_id] = voxel_down_sample(points, self._cfg.icp_voxel_size_m * 0.5).astype(np.float32)
        while len(self.maps) > self._cfg.max_maps:
            del self.maps[next(iter(self.maps))]  # the oldest; a place seen again has a newer map
        if len(self._db_ids) >= 2 * self._cfg.max_maps:
            # rebuilt from the kept, thinned maps: their density images are fainter than the full
            # maps' (fewer points per voxel), so old places are found less often, but memory stays flat
            self._start()
            for k in list(self.maps)[:-1]:
                self._query(k, self.maps[k].astype(np.float64))
        out = []
        for c in self._query(map_id, points):
            ref = self._db_ids[c.source_id]
            # the C++ side ignores the inlier threshold (docs/libraries.md §5)
            if c.number_of_inliers > self._cfg.min_candidate_inliers and ref in self.maps:
                out.append((ref, np.linalg.inv(np.asarray(c.pose)), int(c.number_of_inliers)))
        return out

    def _start(self) -> None:
        from map_closures.config import MapClosuresConfig
        from map_closures.map_closures import MapClosures

        c = self._cfg
        self._closer = MapClosures(MapClosuresConfig(
            density_map_resolution=c.density_map_resolution_m, density_threshold=c.density_threshold,
            hamming_distance_threshold=c.hamming_distance_threshold, inliers_threshold=c.min_candidate_inliers,
        ))
        self._db_ids: list[int] = []  # database index (consecutive from 0) -> node id

    def _query(self, map_id: int, points: np.ndarray) -> list:
        self._db_ids.append(map_id)
        return self._closer.get_closures(len(self._db_ids) - 1, points)


def _serve(child: Child, cfg_dict: dict, local_map_range_m: float) -> None:
    """Detection process: build local maps from frames, add each finished map to the database, verify
    its candidates against stored maps."""
    from map_closures.voxel_map import VoxelMap

    cfg = LoopClosureConfig(**cfg_dict)
    db = _Database(cfg)
    building: dict[int, VoxelMap] = {}  # map id -> the local map its frames are building
    while (item := child.recv()) is not None:
        if item[0] == "frame":
            _, map_id, points_base, T_node_base = item
            if map_id not in building:
                building[map_id] = VoxelMap(cfg.density_map_resolution_m, local_map_range_m)
            building[map_id].integrate_frame(np.asarray(points_base, np.float64), T_node_base)
            continue
        _, map_id, points, guesses = item
        built = building.pop(map_id, None)
        if points is None:
            points = built.point_cloud() if built is not None else np.zeros((0, 3))
        points = np.asarray(points, np.float64)
        # c.pose maps ref points into the query frame, so its inverse is T_ref_query
        candidates = {ref: (T, n, "map-closures") for ref, T, n in db.add(map_id, points)}
        for ref, T_guess in guesses.items():
            candidates.setdefault(ref, (T_guess, 0, "nearby"))
        for ref, (T_guess, inliers, by) in candidates.items():
            if ref not in db.maps:
                continue
            T, overlap, reason = verify(cfg, db.maps[ref], points, T_guess)
            child.send(LoopResult(ref, map_id, T, inliers, overlap, reason == "", reason, by))
        child.send(None)  # this map is done
