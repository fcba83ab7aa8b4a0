"""Benchmark of the simulator: one frame (traffic + lidar + camera + detections), on one core.

    OMP_NUM_THREADS=1 python tools/bench_sim.py [--world grid] [--frames 300] [--vehicles 100]

The docs/architecture.md budget is ≤ 50 ms median per frame for a 2 km² town with 100 vehicles. Prints the
town's size, median and p95 per stage, and lidar points per sweep; `--json` also writes them.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.sources.sim.config import SimConfig, TrafficConfig, default_cache_dir
from agent.sources.sim.source import SimSource


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="grid")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as the budget says
    cfg = SimConfig(world=args.world, seed=args.seed, pace="lockstep", traffic=TrafficConfig(vehicles=args.vehicles))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        src = SimSource(cfg, default_cache_dir(cfg.cache_dir), gt_dir=Path(tmp) / "gt")
        start_s = time.perf_counter() - t0
        timings: dict[str, list[float]] = {}
        points = []
        for k, frame in zip(range(args.warmup + args.frames), src, strict=False):
            if k >= args.warmup:
                for name, ms in src.stats.timing_ms.items():
                    timings.setdefault(name, []).append(ms)
                points.append(len(frame.sweep.ring))
        vehicles = len(frame.truth.vehicle_ids) - len(src.scene.parked.owner)
        x0, y0, x1, y1 = src.net.bounds
        src.close()
    area_km2 = (x1 - x0) * (y1 - y0) / 1e6
    result = {
        "world": args.world, "area_km2": round(area_km2, 2), "vehicles": vehicles,
        "parked_cars": len(src.scene.parked.owner), "buildings": src.scene.building_count,
        "walls": len(src.scene.walls), "startup_s": round(start_s, 2), "frames": len(points),
        "points_per_sweep_median": int(np.median(points)),
        "stages": {k: {"median_ms": round(float(np.median(v)), 2), "p95_ms": round(float(np.percentile(v, 95)), 2)}
                   for k, v in timings.items()},
    }
    print(f"{args.world}: {area_km2:.2f} km², {vehicles} moving vehicles, {result['parked_cars']} parked, "
          f"{result['buildings']} buildings, {result['walls']} walls; start-up {start_s:.1f} s")
    print(f"{'stage':<12}{'median ms':>10}{'p95 ms':>10}")
    for k, v in result["stages"].items():
        print(f"{k:<12}{v['median_ms']:>10.2f}{v['p95_ms']:>10.2f}")
    print(f"points per sweep (median): {result['points_per_sweep_median']}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
