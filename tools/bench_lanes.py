"""Benchmark: lane graph fit time per 256^2 field on every synthetic scene (median, p95), and the lane map.

Wall and CPU time (one thread) per fit; the last line is the acceptance number, the four-way
intersection against docs/architecture.md's budget (<= 50 ms median on 2 cores), with the load average it was
taken under. Also times a reference-style fit on the same field (a Python loop over pairs and
control points, one curve at a time, as the reference code does) and prints the ratio. Run on an
idle machine for numbers to quote: `PYTHONPATH=. python tools/bench_lanes.py --runs 50` from the
repository root; `--only four_way` for the acceptance number alone.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from agent.eval import synthetic  # noqa: E402
from agent.eval.baselines import LaneField, gt_field  # noqa: E402
from agent.lanes.config import (  # noqa: E402
    LaneGraphConfig,
    LaneMapConfig,  # noqa: E402
    PixelParams,
)
from agent.lanes.entries import find_border_points  # noqa: E402
from agent.lanes.fit import LaneGraphFitter  # noqa: E402
from agent.lanes.graph import Lanes  # noqa: E402
from agent.lanes.lane_map import LaneMap  # noqa: E402
from agent.lanes.paths import EPS, PathSearch  # noqa: E402
from agent.lanes.raster import Grid, T_world_grid, heading_to_bin  # noqa: E402
from agent.slam.poses import planar_pose  # noqa: E402


def fields(grid: Grid) -> dict[str, LaneField]:
    """The benchmark fields: GT fields of every synthetic scene, plus a four-way with F = the whole frame."""
    out = {name: gt_field(make(), grid) for name, make in synthetic.SCENES.items()}
    open_f = out["four_way"]
    out["four_way, F = frame"] = LaneField(open_f.slp, open_f.dp, np.ones_like(open_f.feasible))
    return out


def time_fit(fitter: LaneGraphFitter, f: LaneField, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """(wall ms, CPU ms) of `runs` fits after one warm-up."""
    fitter.fit(f.slp, f.dp, f.feasible)
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        fitter.fit(f.slp, f.dp, f.feasible)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.array(wall) * 1e3, np.array(cpu) * 1e3


def reference_style_fit(f: LaneField, cfg: LaneGraphConfig, grid: Grid) -> tuple[float, int]:
    """Seconds and pairs of the reference's loop: per pair, per control point, one curve at a time."""
    px = PixelParams.of(cfg, grid)
    slp = np.where(f.feasible, f.slp, 0)
    border = find_border_points(slp, f.dp, cfg, px)
    control = PathSearch(cfg, grid).control_rc
    t = np.linspace(0, 1, cfg.bezier_steps)[:, None]
    n = grid.size_px
    t0 = time.perf_counter()
    pairs = 0
    for p0 in border.entries_rc:
        for p2 in border.exits_rc:
            if np.linalg.norm(p0 - p2) < px.pair_distance_px:
                continue
            pairs += 1
            best = np.inf
            for c in control:
                pts = (1 - t) ** 2 * p0 + 2 * t * (1 - t) * c + t**2 * p2
                seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
                cum = np.concatenate([[0], np.cumsum(seg)])
                k = max(2, int(cum[-1] * grid.resolution_m / cfg.resample_step_m))
                s = np.linspace(0, cum[-1], k)
                q = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)
                cells = np.clip(np.rint(q).astype(int), 0, n - 1)
                if not f.feasible[cells[:, 0], cells[:, 1]].all():
                    continue
                uniq = np.unique(cells, axis=0)
                score = -np.log(slp[uniq[:, 0], uniq[:, 1]] + EPS).sum()
                d = np.diff(q, axis=0)
                b = heading_to_bin(np.arctan2(-d[:, 0], d[:, 1]))
                score += -np.log(f.dp[b, cells[:-1, 0], cells[:-1, 1]] + EPS).sum()
                best = min(best, score)
    return time.perf_counter() - t0, pairs


def time_lane_map(fitter: LaneGraphFitter, steps: int, update_every: int) -> tuple[np.ndarray, np.ndarray]:
    """ms per accumulate of one new field and per update, driving east along a two-way road 2 m a step."""
    road = synthetic.straight()
    lane_map = LaneMap(LaneMapConfig(), fitter)
    acc, upd = [], []
    for k in range(steps):
        T = planar_pose(2.0 * k, 0.0, 0.0)  # the ego pose heading east, as samples carry it
        inv = np.linalg.inv(T_world_grid(T))  # into the heading-up sample frame
        f = gt_field(
            Lanes(tuple(p @ inv[:2, :2].T + inv[:2, 3] for p in road.xy_m), road.successors), fitter.grid
        )
        t0 = time.perf_counter()
        lane_map.accumulate(f.slp, f.dp, f.feasible, T)
        acc.append(time.perf_counter() - t0)
        if k % update_every == update_every - 1:
            t0 = time.perf_counter()
            lane_map.update()
            upd.append(time.perf_counter() - t0)
    return np.array(acc[1:]) * 1e3, np.array(upd[1:]) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="timed fits per field")
    parser.add_argument("--only", choices=["four_way"], help="time only the acceptance field")
    parser.add_argument("--json", type=Path, help="also write the four-way numbers and the reference ratio here")
    args = parser.parse_args()
    grid, cfg = Grid(), LaneGraphConfig()
    fitter = LaneGraphFitter(cfg, grid)
    print(f"lane graph fit, {grid.size_px}^2 at {grid.resolution_m} m/px, {args.runs} runs, 1 thread")
    all_fields = fields(grid)
    if args.only:
        print(acceptance_line(fitter, all_fields["four_way"], args.runs))
        return
    for name, f in all_fields.items():
        wall, cpu = time_fit(fitter, f, args.runs)
        graph = fitter.fit(f.slp, f.dp, f.feasible)
        print(
            f"  {name:32s} wall median {np.median(wall):6.1f} ms  p95 {np.percentile(wall, 95):6.1f} ms"
            f"  CPU median {np.median(cpu):6.1f} ms  ({len(graph.paths)} paths, {len(graph.edges)} edges)"
        )
    live = Grid(128, 0.4)
    wall, cpu = time_fit(LaneGraphFitter(cfg, live), untrained_field(live), max(3, args.runs // 4))
    print(
        f"  {'untrained net, 128^2 at 0.4 m/px':32s} wall median {np.median(wall):6.1f} ms"
        f"  p95 {np.percentile(wall, 95):6.1f} ms  CPU median {np.median(cpu):6.1f} ms  (the live grid's worst case)"
    )
    for every in (1, 5):
        acc, upd = time_lane_map(fitter, max(6, args.runs // 2) * every, every)
        print(
            f"lane map, driving 2 m per field, update every {every} field(s): accumulate median"
            f" {np.median(acc):.0f} ms (p95 {np.percentile(acc, 95):.0f}), update median {np.median(upd):.0f} ms"
            f" (p95 {np.percentile(upd, 95):.0f})"
        )
    f = all_fields["four_way"]
    ref_s, pairs = reference_style_fit(f, cfg, grid)
    ours = np.median(time_fit(fitter, f, max(3, args.runs // 4))[0])
    print(
        f"reference-style loop on four_way: {ref_s * 1e3:.0f} ms for {pairs} pairs"
        f" ({ref_s * 1e3 / max(pairs, 1):.0f} ms per pair); ours {ours:.1f} ms,"
        f" {ref_s * 1e3 / ours:.0f}x faster"
    )
    print(acceptance_line(fitter, f, args.runs))
    if args.json:
        wall, cpu = time_fit(fitter, f, args.runs)
        args.json.write_text(json.dumps({
            "four_way": {"median_ms": round(float(np.median(wall)), 2),
                         "p95_ms": round(float(np.percentile(wall, 95)), 2),
                         "cpu_median_ms": round(float(np.median(cpu)), 2)},
            "reference_style_four_way_ms": round(ref_s * 1e3, 1), "reference_pairs": pairs,
            "live_untrained": time_live_untrained(max(3, args.runs // 6)),
            "load_avg_1m": round(os.getloadavg()[0], 2)}, indent=2) + "\n")


def untrained_field(grid: Grid) -> LaneField:
    """The field an untrained DSLP net (seed 0) gives on a fixed random BEV crop: the live loop's first fields,
    noisy everywhere, the fit's worst case (its cost grows with the square of the border points)."""
    import torch

    from agent.live.inference import predict
    from agent.models.dslp import DslpNet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = DslpNet().eval()
    bev = np.random.default_rng(0).uniform(0, 1, (net.args.in_channels, grid.size_px, grid.size_px))
    slp, dp = predict(net, bev.astype(np.float32))
    return LaneField(slp, dp, np.ones_like(slp, dtype=bool))


def time_live_untrained(runs: int) -> dict:
    """CPU ms of a fit on the live grid's untrained field, at the configured border points and at the former 24."""
    grid = Grid(128, 0.4)
    f = untrained_field(grid)
    out = {}
    for name, cfg in (("configured", LaneGraphConfig()), ("border_points_24", LaneGraphConfig(max_border_points=24))):
        fitter = LaneGraphFitter(cfg, grid)
        cpu = time_fit(fitter, f, runs)[1]
        out[name] = {"cpu_median_ms": round(float(np.median(cpu)), 1), "border_points": cfg.max_border_points,
                     "paths": len(fitter.fit(f.slp, f.dp, f.feasible).paths)}
    return out


def acceptance_line(fitter: LaneGraphFitter, f: LaneField, runs: int) -> str:
    """The acceptance benchmark: four-way fit time, median and p95, against the docs/architecture.md budget."""
    wall, cpu = time_fit(fitter, f, runs)
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    return (
        f"ACCEPTANCE four_way 256^2 fit: wall median {np.median(wall):.1f} ms, p95 {np.percentile(wall, 95):.1f} ms;"
        f" CPU median {np.median(cpu):.1f} ms, p95 {np.percentile(cpu, 95):.1f} ms; budget <= 50 ms median"
        f" (docs/architecture.md); {runs} runs; load average {load}"
    )


if __name__ == "__main__":
    main()
