"""The evaluate stage: tools/evaluate.py on every evaluation world for the best checkpoint, and the report.

The held-out score is one number: the mean over the evaluation worlds of the model's graph IoU (per sample,
docs/method.md §10) and the GEO F1 of the lane map fused from its fields (agent/eval/map_metrics.py). The
report goes to the cache (report.json, report.md) and to docs/results/pretrain.md, with the lineage's
data-amount curve: the held-out scores of the first evaluation at or past each milestone (lineage.py).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from tools.experiments.score import boil
from tools.experiments.shell import run_step
from tools.pretrain.clock import estimate, fits, timed
from tools.pretrain.job import Job
from tools.pretrain.lineage import MILESTONES, lineage, passed_milestones
from tools.pretrain.plan import EVALUATION
from tools.pretrain.state import NoTimeLeft, State
from tools.pretrain.training import best_version, curve

log = logging.getLogger(__name__)


def held_out_score(per_world: dict[str, dict]) -> float:
    """Mean over worlds of (graph IoU + lane-map GEO F1) / 2; a missing number counts as 0."""
    def num(v: float | None) -> float:
        return v if v is not None and math.isfinite(v) else 0.0

    return sum((num(w["model"]["iou"]) + num(w["map"]["geo_f1"])) / 2 for w in per_world.values()) / len(per_world)


def evaluated(job: Job, state: State) -> bool:
    """Whether the best checkpoint on the current store has been evaluated (nothing to do without one)."""
    version = best_version(job, state.curve_from)
    return version is None or state.evaluation.get("version") == version


def evaluate(job: Job, state: State, deadline: float) -> Iterator[State]:
    """Score the best checkpoint on the current store on every evaluation world when that (as estimated)
    ends before `deadline`, record the milestones it passes, write the reports; one state when done."""
    if not fits(state, "evaluate", deadline):
        raise NoTimeLeft(f"the evaluation (~{estimate(state, 'evaluate'):.0f} s) would not finish in time")
    version, t0 = best_version(job, state.curve_from), time.monotonic()
    weights = job.learner / "weights" / f"v{version:06d}.json"
    per_world = {}
    for town in EVALUATION:
        dest = job.cache / "eval" / f"v{version:06d}" / town.name
        if not (dest / "evaluation.json").exists():  # a world scored before a kill stays scored
            run_step(["tools/evaluate.py", str(job.drives / town.name), "--weights", str(weights), "--out",
                      str(dest), "--limit", str(job.recipe.eval_samples), "--panels", "3"],
                     job.cache / "eval" / "logs" / f"v{version:06d}_{town.name}.log")
        per_world[town.name] = boil(json.loads((dest / "evaluation.json").read_text()), "model")
    evaluation = {"version": version, "score": round(held_out_score(per_world), 4), "worlds": per_world,
                  "iou": _mean(per_world, "model", "iou"), "geo_f1": _mean(per_world, "map", "geo_f1"),
                  "samples": lineage(state).samples, "steps": state.steps}
    state = timed(replace(state, evaluation=evaluation), "evaluate", time.monotonic() - t0)
    state = replace(state, milestones=passed_milestones(state, evaluation))
    write_reports(job, state)
    yield state


def _mean(per_world: dict[str, dict], part: str, metric: str) -> float | None:
    values = [w[part][metric] for w in per_world.values() if w[part][metric] is not None]
    return round(sum(values) / len(values), 4) if values else None


def write_reports(job: Job, state: State) -> Path:
    """report.json and report.md in the cache, the markdown also as docs/results/pretrain.md; the latter's path."""
    report = {"recipe": recipe_record(job, state), "evaluation": state.evaluation, "curve": curve(job)}
    (job.cache / "report.json").write_text(json.dumps(report, indent=1))
    md = report_markdown(report)
    (job.cache / "report.md").write_text(md)
    job.docs.mkdir(parents=True, exist_ok=True)
    (job.docs / "pretrain.md").write_text(md)
    return job.docs / "pretrain.md"


def recipe_record(job: Job, state: State) -> dict:
    """What made the weights: the recipe and the lineage's data, training and cost over all its chunks (also
    the prior's recipe.json, from which a fresh machine continues)."""
    r = job.recipe
    return {"command": "python -m tools.pretrain run", "drive_s": r.drive_s, "spacing_m": r.spacing_m,
            "learner_overrides": r.learner, "round_steps": r.round_steps, "plan_seed": r.plan_seed,
            "collect_share": r.collect_share, "target_samples": r.target_samples, **lineage(state).record(),
            "rounds_here": state.rounds, "evaluation_worlds": [t.name for t in EVALUATION]}


def report_markdown(report: dict) -> str:
    """The report as the markdown of docs/results/pretrain.md."""
    rec, ev = report["recipe"], report["evaluation"]
    lines = ["# The pretrained prior", "",
             f"`{rec['command']}`, in {rec['chunks']} chunks: {len(rec['towns'])} generated training towns "
             f"({rec['samples']} samples, {rec['drive_s']} s drives, a sample every {rec['spacing_m']} m), "
             f"{rec['steps']} optimiser steps in rounds of {rec['round_steps']}, {rec['cpu_hours']} CPU-hours so "
             f"far. Learner overrides: {', '.join(f'`{k} = {v}`' for k, v in rec['learner_overrides'].items())}.",
             "",
             f"Held-out score of v{ev['version']} (mean over the evaluation worlds of graph IoU and lane-map "
             f"GEO F1, averaged): **{ev['score']:.3f}**.", "",
             "| world | samples | graph IoU | F1 | lane map GEO F1 | uninformed IoU |", "|---|---|---|---|---|---|"]
    for name, w in ev["worlds"].items():
        base = w["baselines"].get("uninformed", {}).get("iou")
        lines.append(f"| {name} | {w['samples']} | {_cell(w['model']['iou'])} | {_cell(w['model']['f1'])} | "
                     f"{_cell(w['map']['geo_f1'])} | {_cell(base)} |")
    lines += ["", "Data amount: the first evaluation at or past each milestone of the lineage's samples:", "",
              "| milestone | samples | steps | held-out score | graph IoU | lane map GEO F1 |",
              "|---|---|---|---|---|---|"]
    for m in MILESTONES:
        p = rec["milestones"].get(str(m))
        lines.append(f"| {m} | {p['samples']} | {p['steps']} | {_cell(p['score'])} | {_cell(p['iou'])} | "
                     f"{_cell(p['geo_f1'])} |" if p else f"| {m} | not reached yet | | | | |")
    lines += ["", "Validation curve of this cache's rounds (held-out places of its training towns; each merge of "
              "new drives changes them):", "", "| step | loss | graph GEO F1 |",
              "|---|---|---|"]
    lines += [f"| {p['step']} | {_cell(p['val_loss'])} | {_cell(p['graph_geo_f1'])} |" for p in report["curve"]]
    return "\n".join(lines) + "\n"


def _cell(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"
