"""Does the loop visibly learn? Train rounds on a run's replay, then score every version against ground truth.

The learning check, offline, as a run would see it: the learner daemon's own rounds
(`LearnerDaemon.round`, `[learner]` settings from --config) on the run's replay store, in one
process with one torch thread, timed in wall and CPU seconds; then every published version, and
the untrained net as version 0, through tools/evaluate.py's scoring on the held-out regions:
NLL_DP, directional accuracy, per-sample graph IoU/F1 (docs/method.md §6, 10) and the GEO/TOPO F1 of
the lane map fused from the evaluated fields (agent/eval/map_metrics.py).

    OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1 python -m tools.learning_curve RUN_DIR --out DIR \\
        --rounds 8 --steps 40

writes DIR/weights/, DIR/metrics.jsonl (the daemon's), DIR/rounds.jsonl (timings) and DIR/learning_curve.json,
and prints the table; `--rounds 0` only scores the versions already in DIR.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import shapely  # noqa: E402
import torch  # noqa: E402

from core.cli_support import setup_logging  # noqa: E402
from core.config import default_config  # noqa: E402
from learner.config import load_learner_settings  # noqa: E402
from learner.daemon import LearnerDaemon  # noqa: E402
from learner.train import fresh_model  # noqa: E402
from learner.weights import WeightsDir  # noqa: E402
from replay.store import ReplayReader  # noqa: E402
from tools.evaluate import RunEvaluation, clean, frame_polygon, map_section, spaced_samples  # noqa: E402

log = logging.getLogger("learning_curve")


def train(replay: Path, out: Path, config: Path | None, rounds: int, steps: int) -> None:
    """Run `rounds` daemon rounds of `steps` steps; each appends a line with cumulative wall and CPU seconds
    to OUT/rounds.jsonl, so a stopped run can still be scored (--rounds 0)."""
    settings = load_learner_settings(default_config(config))
    out.mkdir(parents=True, exist_ok=True)
    daemon = LearnerDaemon(settings, replay, out, announce=False)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        with (out / "rounds.jsonl").open("a") as f:
            for _ in range(rounds):
                result = daemon.round(steps)
                row = {"round": result.round, "step": daemon.learner.global_step,
                       "version": result.published.version if result.published else None,
                       "wall_s": round(time.perf_counter() - wall0, 1), "cpu_s": round(time.process_time() - cpu0, 1),
                       "samples_per_s": round(result.samples_per_s, 3), "train_loss": result.loss,
                       "val_loss": result.metrics.get("loss")}
                f.write(json.dumps(row) + "\n")
                f.flush()
                log.info("round %s", row)
    finally:
        daemon.close()


def score(run_dir: Path, replay: Path, model: torch.nn.Module, held_out: float, spacing_m: float, limit: int) -> dict:
    """Field, graph and lane-map scores of one model on the held-out samples (tools/evaluate.py)."""
    reader = ReplayReader(replay)
    try:
        samples = spaced_samples(reader, spacing_m, limit, held_out)
    finally:
        reader.close()
    evaluation = RunEvaluation(model.eval(), panels=0, baselines=False)
    for sample in samples:
        evaluation.add(sample)
    area = shapely.union_all([frame_polygon(s.T_world_sample, evaluation.grid.extent_m) for s in samples])
    scores = evaluation.scores["model"]
    mean = {k: float(np.nanmean([getattr(s, k) for s in scores])) for k in
            ("nll_slp", "nll_dp", "dir_acc", "iou", "f1", "paths")}
    lane_map = map_section(run_dir, evaluation, area)["offline_model"]
    return mean | {"samples": len(scores), "map_geo_f1": lane_map["geo_f1"], "map_topo_f1": lane_map["topo_f1"],
                   "map_lanes": lane_map["lanes"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a simulated run (replay/, gt/lanes.geojson)")
    parser.add_argument("--out", type=Path, required=True, help="where the weights and learning_curve.json go")
    parser.add_argument("--config", type=Path, help="config.toml for [learner] (default: ./config.toml)")
    parser.add_argument("--replay", type=Path, help="replay store (default: RUN_DIR/replay)")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=40, help="optimiser steps per round")
    parser.add_argument("--spacing-m", type=float, default=10.0, help="min distance between evaluated samples")
    parser.add_argument("--limit", type=int, default=40, help="evaluate at most this many held-out samples")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    torch.set_num_threads(1)  # one core for the learner, as beside the agent (docs/libraries.md §7)
    replay = args.replay or args.run_dir / "replay"
    if args.rounds:
        train(replay, args.out, args.config, args.rounds, args.steps)
    log_path = args.out / "rounds.jsonl"
    rounds = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
    settings = load_learner_settings(default_config(args.config))
    held_out = settings.learner.val_region_share
    weights = WeightsDir(args.out / "weights")
    curve = [{"version": 0, "step": 0, "wall_s": 0.0, "cpu_s": 0.0}
             | score(args.run_dir, replay, fresh_model(settings.learner), held_out, args.spacing_m, args.limit)]
    by_version = {r["version"]: r for r in rounds if r["version"] is not None}
    for version in weights.versions():
        row = by_version.get(version, {"version": version, "step": weights.manifest(version).step})
        model = weights.load(version)[0]
        curve.append({k: row.get(k) for k in ("version", "step", "wall_s", "cpu_s")}
                     | score(args.run_dir, replay, model, held_out, args.spacing_m, args.limit))
    (args.out / "learning_curve.json").write_text(json.dumps(clean({"rounds": rounds, "curve": curve}), indent=1))
    print(f"{'version':>7} {'step':>5} {'wall_s':>7} {'cpu_s':>7} {'nll_dp':>6} {'dir_acc':>7} {'iou':>5} {'f1':>5} "
          f"{'paths':>5} {'map_geo_f1':>10} {'map_topo_f1':>11}")
    for c in curve:
        print(f"{c['version']:>7} {c['step']:>5} {c['wall_s'] or 0:>7.0f} {c['cpu_s'] or 0:>7.0f} {c['nll_dp']:>6.3f} "
              f"{c['dir_acc']:>7.3f} {c['iou']:>5.3f} {c['f1']:>5.3f} {c['paths']:>5.1f} "
              f"{c['map_geo_f1'] or 0:>10.3f} {c['map_topo_f1'] or 0:>11.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
