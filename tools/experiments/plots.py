"""The PNGs of docs/RESULTS.md (matplotlib, Agg): learning curves, the tables as bars, a gallery of fields and graphs.

The gallery reuses tools/evaluate.py's panels (input | SLP | DP wheel | graph over GT lanes, one line per
sample) of seed 0 of a few rows, one per evaluation town.
"""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.experiments.plan import ORDER, ROW_BY_NAME, TABLES, Profile  # noqa: E402

log = logging.getLogger(__name__)

BARS = {"field": ("nll_slp", "nll_dp", "dir_acc"), "graph": ("iou", "f1", "f1_paper"),
        "ablation": ("dir_acc", "iou", "f1"), "data": ("dir_acc", "iou", "f1")}
CURVES = (("loss", "training loss (300 L_SLP + L_DP)"), ("nll_slp", "val NLL_SLP"), ("nll_dp", "val NLL_DP"),
          ("dir_acc", "val dir. acc."))
GALLERY_ROWS = ("alpha_ib", "supervised", "full_obs")


def write_plots(records: dict[str, list[dict]], root: Path, out: Path, profile: Profile) -> dict[str, Path]:
    """Plot name (a table kind, "curves", "gallery") -> the PNG written; plots without data are left out."""
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for kind, metrics in BARS.items():
        rows = [r for r in TABLES[kind][1] if r in records]
        if rows:
            written[kind] = bars(records, rows, metrics, out / f"{kind}.png")
    if any(r.get("curve") for recs in records.values() for r in recs):
        written["curves"] = curves(records, out / "learning_curves.png")
    gallery_png = gallery(root, [r for r in GALLERY_ROWS if r in records], profile, out / "gallery.png")
    if gallery_png is not None:
        written["gallery"] = gallery_png
    return written


def _town_mean(record: dict, metric: str) -> float:
    v = [e["model"].get(metric) for e in record["eval"].values()]
    v = [x for x in v if x is not None]
    return float(np.mean(v)) if v else np.nan


def bars(records: dict[str, list[dict]], rows: list[str], metrics: tuple[str, ...], path: Path) -> Path:
    """One group of bars per metric, one bar per row: mean over seeds, error bar = std over seeds."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 3.2), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        values = [[_town_mean(r, metric) for r in records[name]] for name in rows]
        ax.bar(range(len(rows)), [np.nanmean(v) for v in values], yerr=[np.nanstd(v) for v in values],
               color=plt.cm.tab10(np.arange(len(rows)) % 10), capsize=3)
        ax.set_xticks(range(len(rows)), rows, rotation=40, ha="right", fontsize=8)
        ax.set_title(metric, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def curves(records: dict[str, list[dict]], path: Path) -> Path:
    """Per-round training loss and validation metrics (training towns' held-out regions) against step."""
    fig, axes = plt.subplots(1, len(CURVES), figsize=(3.6 * len(CURVES), 3.2), squeeze=False)
    for ax, (key, title) in zip(axes[0], CURVES, strict=True):
        for i, name in enumerate(n for n in ORDER if n in records):
            for j, r in enumerate(records[name]):
                pts = [(c["step"], c["loss"] if key == "loss" else c["val"].get(key)) for c in r.get("curve", [])]
                pts = [(s, v) for s, v in pts if v is not None]
                if pts:
                    ax.plot(*zip(*pts, strict=True), color=plt.cm.tab20(i % 20), alpha=0.9 if j == 0 else 0.5,
                            label=name if j == 0 else None, marker=".")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
    axes[0][-1].legend(fontsize=6, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def gallery(root: Path, rows: list[str], profile: Profile, path: Path) -> Path | None:
    """The evaluation panels of seed 0 of `rows` (columns) on every evaluation town (lines)."""
    towns = [t.name for t in profile.evaluate]
    panels = {(t, r): root / "rows" / r / f"seed{profile.seeds[0]}" / "eval" / "final" / t / "evaluation.png"
              for t in towns for r in rows}
    panels = {k: v for k, v in panels.items() if v.exists()}
    if not panels:
        return None
    fig, axes = plt.subplots(len(towns), len(rows), figsize=(5.5 * len(rows), 3.2 * len(towns)), squeeze=False)
    for i, t in enumerate(towns):
        for j, r in enumerate(rows):
            ax = axes[i][j]
            ax.axis("off")
            if (t, r) in panels:
                ax.imshow(plt.imread(panels[(t, r)]))
                ax.set_title(f"{ROW_BY_NAME[r].label} on {t}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
