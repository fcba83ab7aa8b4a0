"""Benchmark the lidar-only vehicle detector against the simulator's ground truth: precision and recall by range.

The truth is the simulator's own detector made exact (no noise, no misses, no false alarms): the box of every
vehicle the sweep hit. Recall counts the vehicles with at least `--min-points` deskewed returns inside their
box; a box matched to any true vehicle (however few its returns) is no false alarm. Sweeps are deskewed by
the real odometry; the static map is built on the true poses so only detection is measured. A box matches a
true vehicle within `--match-m` of its centre (Hungarian assignment); recall is binned by the true vehicle's
range, precision by the box's.
Usage: python tools/bench_detection.py [--world grid] [--seed 2] [--frames 300] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

from agent.config import AgentSettings  # noqa: E402
from agent.perception.detection import LidarDetector  # noqa: E402
from agent.slam.odometry import Odometry  # noqa: E402
from agent.sources.sim.config import default_cache_dir  # noqa: E402
from agent.sources.sim.source import SimSource  # noqa: E402
from core.config import load  # noqa: E402
from replay.schema import Detection  # noqa: E402

BANDS_M = ((0.0, 20.0), (20.0, 40.0), (40.0, 80.0))
EXACT = {"miss_rate": 0.0, "false_alarms_per_frame": 0.0, "position_noise_m": 0.0, "position_noise_per_m": 0.0,
         "yaw_noise_deg": 0.0, "size_noise_m": 0.0, "range_m": 80.0}


def match(truth: tuple[Detection, ...], boxes: tuple[Detection, ...], match_m: float) -> list[tuple[int, int]]:
    """(truth index, box index) pairs within match_m of each other, one-to-one, nearest overall."""
    if not truth or not boxes:
        return []
    a = np.array([t.center_m[:2] for t in truth])
    b = np.array([d.center_m[:2] for d in boxes])
    cost = np.linalg.norm(a[:, None] - b[None], axis=2)
    rows, cols = linear_sum_assignment(np.where(cost <= match_m, cost, 1e6))
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if cost[r, c] <= match_m]


def returns_in(box: Detection, p_lidar: np.ndarray, margin_m: float = 0.2) -> int:
    """How many (N, 3) lidar-frame points lie in the box, grown by margin_m."""
    d = p_lidar - box.center_m
    c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    return int(np.all(np.abs(local) <= box.size_m / 2 + margin_m, axis=1).sum())


def band_of(d: Detection) -> int:
    """The index of the range band a box's centre lies in, or -1 beyond the last."""
    r = float(np.hypot(*d.center_m[:2]))
    return next((k for k, (lo, hi) in enumerate(BANDS_M) if lo <= r < hi), -1)


def run(settings: AgentSettings, frames: int, match_m: float, min_points: int) -> dict:
    """Drive `frames` lockstep frames; the per-band counts, precision, recall and box errors."""
    sim = settings.agent.sim
    source = SimSource(sim, default_cache_dir(sim.cache_dir))
    odometry, detector = Odometry(settings.agent.odometry), LidarDetector(settings.agent.detection)
    counts = np.zeros((len(BANDS_M), 3), np.int64)  # truth, boxes, matched (binned by truth for recall)
    boxes_by_band = np.zeros((len(BANDS_M), 2), np.int64)  # boxes, matched (binned by the box, for precision)
    centre_err, yaw_err, ms = [], [], []
    for _, frame in zip(range(frames), source, strict=False):
        points_base = odometry.register(frame).points_base
        t = time.perf_counter()
        boxes = detector.boxes(dataclasses.replace(frame, detections=()), points_base, frame.truth.T_world_base)
        ms.append(1e3 * (time.perf_counter() - t))
        pairs = match(frame.detections, boxes, match_m)
        T_lidar_base = np.linalg.inv(frame.T_base_lidar)
        p_lidar = points_base @ T_lidar_base[:3, :3].T + T_lidar_base[:3, 3]
        for t_i, d in enumerate(frame.detections):
            if (k := band_of(d)) >= 0 and returns_in(d, p_lidar) >= min_points:
                counts[k, 0] += 1
                counts[k, 2] += any(p[0] == t_i for p in pairs)
        for b_i, d in enumerate(boxes):
            if (k := band_of(d)) >= 0:
                boxes_by_band[k] += (1, any(p[1] == b_i for p in pairs))
        for t_i, b_i in pairs:
            centre_err.append(float(np.linalg.norm(frame.detections[t_i].center_m[:2] - boxes[b_i].center_m[:2])))
            dyaw = (frame.detections[t_i].yaw_rad - boxes[b_i].yaw_rad + np.pi / 2) % np.pi - np.pi / 2
            yaw_err.append(abs(float(np.degrees(dyaw))))
    source.close()
    bands = {}
    for k, (lo, hi) in enumerate(BANDS_M):
        n_truth, n_boxes, hits = int(counts[k, 0]), int(boxes_by_band[k, 0]), int(boxes_by_band[k, 1])
        bands[f"{lo:.0f}-{hi:.0f} m"] = {
            "truth": n_truth, "boxes": n_boxes,
            "recall": round(counts[k, 2] / n_truth, 3) if n_truth else None,
            "precision": round(hits / n_boxes, 3) if n_boxes else None}
    return {"bands": bands, "centre_error_median_m": round(float(np.median(centre_err)), 3) if centre_err else None,
            "yaw_error_median_deg": round(float(np.median(yaw_err)), 2) if yaw_err else None,
            "detect_median_ms": round(float(np.median(ms)), 2) if ms else None}


def main() -> None:
    """Parse the arguments, run the drive, print (and optionally write) the JSON report."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="grid")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--min-points", type=int, default=10, help="returns in a vehicle's box to count in the recall")
    ap.add_argument("--match-m", type=float, default=2.0, help="centre distance of a true positive")
    ap.add_argument("--json", type=Path, help="also write the report here")
    args = ap.parse_args()
    overrides = {"agent.sim.world": args.world, "agent.sim.seed": args.seed, "agent.sim.pace": "lockstep",
                 **{f"agent.sim.detections.{k}": v for k, v in EXACT.items()},
                 "agent.sim.detections.min_points": 1}  # every vehicle hit; recall then counts those with min_points
    settings = load(AgentSettings, None, overrides)
    report = {"load_avg_1m": round(os.getloadavg()[0], 2), "world": args.world, "seed": args.seed,
              "frames": args.frames, "min_points": args.min_points, "match_m": args.match_m,
              **run(settings, args.frames, args.match_m, args.min_points)}
    print(json.dumps(report, indent=2))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
