"""One PNG of a run: its lane map over ground truth, lane-map F1 per model version, the learner's losses, the rates.

Reads what `dslp-agent run` writes (docs/architecture.md, "Run directory"): `lane_map.geojson` and
`gt/lanes.geojson` with the ego path `poses.tum`, `summary.json` (the lane map of each version scored
against ground truth), `metrics.jsonl` (the agent, once a second) and `learner/metrics.jsonl` (the
learner child, once a round). A panel whose file is missing says so.

    python tools/plot_run.py RUN_DIR [--out RUN_DIR/run.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from agent.run_dir import read_run_geojson  # noqa: E402


def read_jsonl(path: Path) -> list[dict]:
    """The JSON objects of a .jsonl file, [] when it is missing; a half-written last line is skipped."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def read_lines(path: Path) -> list[np.ndarray]:
    """The LineStrings of a GeoJSON file as (N, 2) arrays, [] when it is missing."""
    if not path.is_file():
        return []
    features = json.loads(read_run_geojson(path)).get("features", [])  # metres, WGS84 files converted back
    return [np.asarray(f["geometry"]["coordinates"], float)[:, :2] for f in features
            if f.get("geometry", {}).get("type") == "LineString"]


def plot_lane_map(ax, run_dir: Path) -> None:
    """The run's final lane map (orange) over the ground-truth lanes (grey) near the ego path (red)."""
    ax.set_title("lane map (orange) over ground-truth lanes (grey), ego path (red)")
    learned = read_lines(run_dir / "lane_map.geojson")
    poses = run_dir / "poses.tum"
    path = np.loadtxt(poses, ndmin=2)[:, 1:3] if poses.is_file() and poses.stat().st_size else np.zeros((0, 2))
    if not learned and not len(path):
        _empty(ax, "no lane map or poses yet")
        return
    shown = np.vstack([*learned, path])
    lo, hi = shown.min(0) - 20.0, shown.max(0) + 20.0
    for xy in read_lines(run_dir / "gt" / "lanes.geojson"):
        if ((xy >= lo) & (xy <= hi)).all(axis=1).any():
            ax.plot(xy[:, 0], xy[:, 1], color="0.75", lw=3, solid_capstyle="round", zorder=1)
    for xy in learned:
        ax.plot(xy[:, 0], xy[:, 1], color="tab:orange", lw=1.2, zorder=2)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], color="tab:red", lw=0.6, zorder=3)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, world frame)")
    ax.set_ylabel("y (m)")


def plot_lane_f1(ax, summary: dict | None) -> None:
    """GEO and TOPO F1 of each version's own lane map against ground truth."""
    entries = (summary or {}).get("lane_map_by_version") or []
    ax.set_title("lane map vs ground truth, per model version")
    if not entries:
        _empty(ax, "no scored lane maps (no summary.json yet, or no ground truth)")
        return
    x = np.arange(len(entries))
    for offset, kind in ((-0.2, "geo"), (0.2, "topo")):
        ax.bar(x + offset, [e.get(f"{kind}_f1") or 0.0 for e in entries], width=0.4, label=f"{kind.upper()} F1")
    ax.set_xticks(x, [str(e["version"]) for e in entries])
    ax.set_ylim(0, 1)
    ax.set_xlabel("model version")
    ax.legend()


def plot_losses(ax, rounds: list[dict]) -> None:
    """The learner's training loss, the candidate's and live weights' validation loss, and its rate, per round."""
    ax.set_title("learner: loss and training rate per round")
    if not rounds:
        _empty(ax, "no learner rounds (learner/metrics.jsonl)")
        return
    step = [r["step"] for r in rounds]
    ax.plot(step, [r.get("loss") for r in rounds], "o-", label="train")
    ax.plot(step, [(r.get("val") or {}).get("loss") for r in rounds], "s-", label="validation (candidate)")
    ax.plot(step, [(r.get("live_val") or {}).get("loss") for r in rounds], "x--", label="validation (live)")
    for r in rounds:
        if r.get("published") is not None:
            ax.annotate(f"v{r['published']}", (r["step"], r.get("loss") or 0.0), textcoords="offset points",
                        xytext=(0, 6), ha="center", fontsize=8)
    ax.set_xlabel("optimiser step")
    ax.legend(loc="upper left")
    rate = ax.twinx()
    rate.plot(step, [r.get("samples_per_s") for r in rounds], "k.:", label="samples / s")
    rate.set_ylabel("training samples / s")


def plot_rates(ax, lines: list[dict]) -> None:
    """The agent's frame rate and real-time factor over wall time."""
    ax.set_title("rates")
    if len(lines) < 2:
        _empty(ax, "no agent metrics (metrics.jsonl)")
        return
    wall = np.array([m["wall_s"] for m in lines])
    dt = np.maximum(np.diff(wall), 1e-9)
    ax.plot(wall[1:], np.diff([m["frames"] for m in lines]) / dt, label="frames / s")
    ax.plot(wall[1:], 10 * np.diff([m["sim_s"] for m in lines]) / dt, label="10 x real-time factor")
    ax.set_xlabel("wall time (s)")
    ax.legend(loc="upper left")


def plot_stage_times(ax, lines: list[dict]) -> None:
    """Median frame-loop and stage times per second, and memory."""
    ax.set_title("frame loop (median ms per second) and memory")
    if not lines:
        _empty(ax, "no agent metrics (metrics.jsonl)")
        return
    wall = [m["wall_s"] for m in lines]
    for key in ("loop_ms", "odometry_ms", "bev_ms"):
        if any(key in m for m in lines):
            ax.plot(wall, [m.get(key, np.nan) for m in lines], label=key.removesuffix("_ms"))
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("ms")
    ax.legend(loc="upper left")
    mem = ax.twinx()
    mem.plot(wall, [m.get("rss_mib", np.nan) for m in lines], "k:", label="RSS (MiB)")
    mem.set_ylabel("RSS (MiB)")


def plot_run(run_dir: Path, out: Path) -> Path:
    """Write the five panels of `run_dir` to `out` (PNG); returns `out`."""
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    lines = read_jsonl(run_dir / "metrics.jsonl")
    rounds = read_jsonl(run_dir / "learner" / "metrics.jsonl")
    fig = plt.figure(figsize=(20, 8.5))
    grid = fig.add_gridspec(2, 3, width_ratios=[1.3, 1, 1])
    plot_lane_map(fig.add_subplot(grid[:, 0]), run_dir)
    plot_lane_f1(fig.add_subplot(grid[0, 1]), summary)
    plot_losses(fig.add_subplot(grid[0, 2]), rounds)
    plot_rates(fig.add_subplot(grid[1, 1]), lines)
    plot_stage_times(fig.add_subplot(grid[1, 2]), lines)
    fig.suptitle(f"dslp run {run_dir}")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="grey")
    ax.set_xticks([])
    ax.set_yticks([])


def main() -> None:
    """Command line: RUN_DIR [--out PNG]."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a dslp-agent run directory")
    parser.add_argument("--out", type=Path, help="the PNG to write (default: RUN_DIR/run.png)")
    args = parser.parse_args()
    if not args.run_dir.is_dir():
        parser.error(f"{args.run_dir} is not a directory: give a run directory written by dslp-agent run")
    print(plot_run(args.run_dir, args.out or args.run_dir / "run.png"))


if __name__ == "__main__":
    main()
