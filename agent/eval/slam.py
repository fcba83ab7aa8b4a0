"""Front-end quality against simulation ground truth: ATE, false closures, tracker coverage.

ATE is the RMSE of positions after a rigid SE(3) alignment (Umeyama, no scale) of the estimate to the
ground truth; both are already in the run's world frame, so the alignment only removes what the
first-pose convention cannot (it is reported as such in summary.json).
"""

from __future__ import annotations

import logging

import numpy as np

from agent.perception.trajectories import WorldPath
from agent.slam.loop_closure import LoopResult
from agent.slam.poses import pose_distance

log = logging.getLogger(__name__)

FALSE_CLOSURE_M = 2.0  # a closure whose relative pose is off by more than this is false


def ate_rmse(est: np.ndarray, gt: np.ndarray) -> float:
    """RMSE (m) of (K, 4, 4) estimated positions against ground truth after SE(3) alignment."""
    p, q = est[:, :3, 3], gt[:, :3, 3]
    mp, mq = p.mean(0), q.mean(0)
    U, _, Vt = np.linalg.svd((q - mq).T @ (p - mp))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    aligned = (p - mp) @ R.T + mq
    return float(np.sqrt(np.mean(np.sum((aligned - q) ** 2, axis=1))))


def ate_rmse_segments(est: np.ndarray, gt: np.ndarray, segment: np.ndarray) -> tuple[float, tuple[float, ...]]:
    """ATE with each segment of the run aligned on its own: (pooled RMSE m, RMSE m per segment).

    A pose jump splits a run (agent/slam/continuity.py): one alignment across it would charge the jump to
    every frame. Segments of fewer than three frames cannot be aligned and count with an error of 0.
    segment: (K,) int segment index of each frame, non-decreasing.
    """
    per, sq = [], 0.0
    for k in np.unique(segment):
        at = segment == k
        rmse = ate_rmse(est[at], gt[at]) if at.sum() >= 3 else 0.0
        per.append(round(rmse, 3))
        sq += rmse**2 * at.sum()
    return float(np.sqrt(sq / max(len(segment), 1))), tuple(per)


def false_closures(accepted: list[LoopResult], T_gt_node: dict[int, np.ndarray]) -> int:
    """Accepted closures whose relative pose disagrees with ground truth by more than FALSE_CLOSURE_M."""
    bad = 0
    for r in accepted:
        T_true = np.linalg.inv(T_gt_node[r.ref_id]) @ T_gt_node[r.query_id]
        err_m, _ = pose_distance(T_true, r.T_ref_query)
        if err_m > FALSE_CLOSURE_M:
            log.warning("false closure %d->%d: off by %.1f m", r.ref_id, r.query_id, err_m)
            bad += 1
    return bad


def tracker_metrics(tracks: list[WorldPath], gt_stamps_ns: np.ndarray, ego_xy: np.ndarray,
                    gt_ids: list[tuple[str, ...]], gt_xy: list[np.ndarray], range_m: float = 40.0,
                    radius_m: float = 1.0, moved_m: float = 1.0) -> dict[str, float]:
    """Identity switches and the share of GT vehicle-path positions within range_m of the ego that a track covers.

    Only GT vehicles that move (their positions span more than moved_m over the run) have paths; parked
    cars are left out. A GT position at frame k is covered when a track has a vertex at the same stamp
    within radius_m; an identity switch is a change of the covering track along one GT vehicle's frames.
    """
    at: dict[int, list[tuple[int, np.ndarray]]] = {}
    for tr in tracks:
        for s, xy in zip(tr.stamps_ns.tolist(), tr.xy_m, strict=True):
            at.setdefault(s, []).append((tr.track_id, xy))
    moving = _moving_ids(gt_ids, gt_xy, moved_m)
    covered = total = switches = 0
    last_track: dict[str, int] = {}
    for stamp, ego, ids, xy in zip(gt_stamps_ns.tolist(), ego_xy, gt_ids, gt_xy, strict=True):
        cands = at.get(stamp, [])
        for vid, p in zip(ids, xy, strict=True):
            if vid not in moving or np.hypot(*(p[:2] - ego[:2])) > range_m:
                continue
            total += 1
            best = min(((np.hypot(*(c - p[:2])), tid) for tid, c in cands), default=(np.inf, -1))
            if best[0] <= radius_m:
                covered += 1
                if vid in last_track and last_track[vid] != best[1]:
                    switches += 1
                last_track[vid] = best[1]
    return {"tracked_path_coverage": covered / total if total else 0.0, "identity_switches": float(switches),
            "gt_path_positions": float(total)}


def _moving_ids(gt_ids: list[tuple[str, ...]], gt_xy: list[np.ndarray], moved_m: float) -> set[str]:
    """GT vehicles whose positions span more than moved_m (bounding-box diagonal) over the run."""
    lo: dict[str, np.ndarray] = {}
    hi: dict[str, np.ndarray] = {}
    for ids, xy in zip(gt_ids, gt_xy, strict=True):
        for vid, p in zip(ids, xy, strict=True):
            lo[vid] = np.minimum(lo.get(vid, p[:2]), p[:2])
            hi[vid] = np.maximum(hi.get(vid, p[:2]), p[:2])
    return {v for v in lo if np.linalg.norm(hi[v] - lo[v]) > moved_m}
