"""Scoring a row's weights: tools/evaluate.py per town as a subprocess, its evaluation.json boiled down.

Evaluation towns are never trained on (held-out generated towns, the real OSM cities); the continual rows
score their own training towns on the regions the learner held out (`--held-out`). Evaluation data is
never augmented and samples are >= 10 m apart (docs/method.md §13).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from tools.experiments.shell import Step, run_step

if TYPE_CHECKING:
    from tools.experiments.rows import RowRun

log = logging.getLogger(__name__)

METRICS = ("nll_slp", "nll_slp_all", "nll_dp", "dir_acc", "iou", "f1", "f1_paper")
MAP_METRICS = ("geo_f1", "topo_f1", "apls")


def newest_world_model(weights: Path) -> Path | None:
    """The newest wm-vNNNNNN.json a world-model row's learner wrote, if any."""
    found = sorted(weights.glob("wm-v*.json"))
    return found[-1] if found else None


def evaluate_weights(run: RowRun, towns: list[Path], *, held_out: float | None = None,
                     tag: str = "final") -> tuple[dict, list[Step]]:
    """Per town: the boiled-down evaluation of run.dir/learner/weights; and the evaluate steps."""
    weights = run.dir / "learner" / "weights"
    world_model = newest_world_model(weights) if run.row.overrides.get("world_model.enabled") else None
    out, steps = {}, []
    for town in towns:
        dest = run.dir / "eval" / tag / town.name
        args = ["tools/evaluate.py", str(town), "--weights", str(weights), "--out", str(dest),
                "--limit", str(run.profile.eval_samples), "--panels", "3", "--input", run.row.input_crop]
        if held_out is not None:
            args += ["--held-out", str(held_out)]
        if world_model is not None:
            args += ["--world-model", str(world_model)]
        steps.append(run_step(args, run.dir / "logs" / f"eval_{tag}_{town.name}.log"))
        source = "model_wm" if world_model else "model"
        out[town.name] = boil(json.loads((dest / "evaluation.json").read_text()), source)
    return out, steps


def boil(report: dict, source: str) -> dict:
    """The numbers the tables need from one evaluation.json: per-sample means of `source` and the baselines."""
    fields = report["fields"]
    pick = {s: {m: fields[s][m]["mean"] for m in METRICS} for s in (source, "gt_field", "uninformed") if s in fields}
    offline = report["map"].get(f"offline_{source}", {})
    return {"samples": report["samples"]["evaluated"], "model": pick[source],
            "baselines": {s: v for s, v in pick.items() if s != source},
            "map": {m: offline.get(m) for m in MAP_METRICS}}
