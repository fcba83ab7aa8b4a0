"""Every docs/architecture.md performance budget measured on this machine, in one command, into docs/benchmarks.md.

    python tools/bench.py [--quick] [--loop 10m] [--only sim,slam,...] [--baseline REV] [--out docs/benchmarks.md]

Runs the per-stage benchmarks of tools/ one after another (never two at once), each in its own
process with `--json`, and tabulates median and p95 against the budget, beside the reference-style
implementation choices (eager float32 NCHW forward; per-pair Python loop graph search) as ratios.
The load average before each step is recorded: on a shared machine every number is pessimistic.
The hot-swap step drives a real agent and announces a new version every 5 s (tools/bench_swap.py);
the sustained loop (agent at 10 Hz with inference, replay daemon and learner training at once)
gives frames skipped, inference lag, its own learner's swaps and memory.
With `--baseline REV` every step also runs on that commit, checked out in a temporary git worktree
(its own tool where it has one, else this one), right after the step on this tree: the table then shows
each figure beside the baseline's, measured in the same run under the same load.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Row:
    """One line of the table: a measured value against its budget."""

    what: str
    budget: str
    median: float
    p95: float | None
    unit: str
    met: bool | None  # None: no budget, reported for context
    note: str = ""


@dataclass(frozen=True)
class Step:
    """A benchmark tool, its arguments (full and --quick), and how its JSON becomes rows."""

    name: str
    script: str
    args: list[str]
    quick_args: list[str]
    rows: Callable[[dict], list[Row]]


def _ms(d: dict) -> tuple[float, float | None]:
    return d["median_ms"], d.get("p95_ms")


def sim_rows(j: dict) -> list[Row]:
    med, p95 = _ms(j["stages"]["frame"])
    return [Row("simulator, one frame (traffic + lidar + camera + detections), one core", "≤ 50 ms median",
                med, p95, "ms", med <= 50, f"{j['world']} {j['area_km2']} km², {j['vehicles']} vehicles, "
                f"{j['points_per_sweep_median']} points/sweep")]


def slam_rows(j: dict) -> list[Row]:
    med, p95 = _ms(j["budget"])
    rows = [Row("odometry + pose graph + tracker + BEV update, per sweep (wall)", "≤ 50 ms median", med, p95, "ms",
                med <= 50, f"CPU time of the whole step: {j['step_cpu']['median_ms']:.0f} ms median; "
                f"{j['points_per_sweep']} points/sweep; ATE {j['runs'][0]['ate_rmse_m']} m")]
    rows += [Row(f"  {k}", "", *_ms(j[k]), "ms", None) for k in ("odometry", "pose_graph", "tracker", "bev", "samples")
             if k in j]
    return rows


def model_rows(j: dict) -> list[Row]:
    ours, ref = j["variants"][j["agent_variant"]], j["variants"][j["reference_variant"]]
    med, p95 = _ms(ours)
    budget, ok = ("≤ 40 ms median", med <= 40) if j["side"] == 256 else ("(agent's fast profile)", None)
    return [Row(f"DSLP forward 1×5×{j['side']}², {j['agent_variant']}, {j['threads']} threads", budget, med, p95,
                "ms", ok, f"reference-style {j['reference_variant']}: {ref['median_ms']:.1f} ms "
                f"= {ref['median_ms'] / med:.1f}× slower")]


def lanes_rows(j: dict) -> list[Row]:
    med, p95 = _ms(j["four_way"])
    ref = j["reference_style_four_way_ms"]
    rows = [Row("lane graph fit, one 256² field (four-way intersection)", "≤ 50 ms median", med, p95, "ms",
                med <= 50, f"reference-style per-pair loop: {ref:.0f} ms = {ref / med:.0f}× slower")]
    if "live_untrained" in j:
        now, was = j["live_untrained"]["configured"], j["live_untrained"]["border_points_24"]
        rows.append(Row(f"lane graph fit, an untrained net's 128² field (live grid, {now['border_points']} border "
                        "points), CPU", "", now["cpu_median_ms"], None, "ms", None,
                        f"{now['paths']} paths; at 24 border points: {was['cpu_median_ms']:.0f} ms, "
                        f"{was['paths']} paths"))
    return rows


def replay_rows(j: dict) -> list[Row]:
    lz4 = j["lz4"]  # what the daemon stores: the agents send LZ4 arrays
    paced, flat = lz4["paced"], lz4["flat_out"]
    rows = [
        Row(f"replay inserts, 1 writer + {j['readers']} readers paced to {paced['read_rate_per_reader']:.0f}/s each",
            "≥ 300 /s", paced["inserts_per_s"], None, "/s", paced["inserts_per_s"] >= 300,
            f"{lz4['sample_bytes'] / 2**20:.2f} MiB LZ4 samples ({j['sample_bytes'] / 2**20:.2f} MiB raw); "
            f"{paced['inserts_per_s_growing']:.0f}/s while the file grows"),
        Row("replay random reads (decode included), same run", "≥ 2,000 /s", paced["reads_per_s"], None, "/s",
            paced["reads_per_s"] >= 2000),
        Row("replay inserts / reads, readers flat out", "", flat["inserts_per_s"], None, "/s", None,
            f"reads {flat['reads_per_s']:.0f}/s; three busy processes on two cores"),
    ]
    if "raw" in j:
        raw = j["raw"]["paced"]
        rows.append(Row("replay inserts, paced readers, raw arrays (for comparison)", "", raw["inserts_per_s"], None,
                        "/s", None, f"reads {raw['reads_per_s']:.0f}/s; {raw['inserts_per_s_growing']:.0f}/s while "
                        "the file grows"))
    if "end_to_end" in j:
        rows.append(Row("replay end to end (client → zenoh → daemon → ack)", "", j["end_to_end"]["acked_per_s"], None,
                        "/s", None))
    return rows


def world_model_rows(j: dict) -> list[Row]:
    best = min(j["threads"].values(), key=lambda v: v["median_ms"])
    med, p95 = _ms(best)
    return [Row("world model, one 256² try", "≤ 100 ms median", med, p95, "ms", med <= 100)]


def train_rows(j: dict) -> list[Row]:
    return [Row(f"learner training, {name} profile {p['side']}² (batch {j['batch']}, loader in-process, 1 thread)",
                "", p["channels_last"], None, "samples/CPU-s", None, f"NCHW: {p['nchw']:.2f}")
            for name, p in j["profiles"].items()]


def loop_rows(j: dict) -> list[Row]:
    frames, dropped = j["frames_delivered"], j["frames_dropped"]
    swaps, lag = j["announce_to_live_s"], j["inference_lag_s"] or {"median": float("nan"), "p95": float("nan")}
    agent_rss = sum(v for k, v in j["rss_mib_end"].items())
    rows = [
        Row(f"sustained loop, {j['sim_time_s'] / 60:.0f} min {j['pace']}{' + learner' if j['learner'] else ''}: "
            "frames dropped", "0 (10 Hz sensor)", dropped, None, "frames", dropped == 0,
            f"of {frames} ({100 * j['frames_dropped_share']:.1f} %); {j['samples']} samples"),
        Row("inference lag (frame → lane graph published)", "", lag["median"], lag["p95"], "s", None,
            f"{j['frames_skipped_by_inference']} of {j['inference_offered']} offers skipped (2 Hz target)"),
        Row("RSS of the agent and its children at the end", "≤ 2 GiB after 1 h (agent)", agent_rss, None, "MiB",
            None, ", ".join(f"{k.split()[0]} {v:.0f}" for k, v in j["rss_mib_end"].items())),
    ]
    if swaps:
        steps = j.get("hot_swap", {}).get("phase_s_median", {})
        rows.append(Row(f"weights announcement → live ({len(swaps)} swaps)", "≤ 1 s",
                        sorted(swaps)[len(swaps) // 2], max(swaps), "s", max(swaps) <= 1.0,
                        f"versions live: {j['versions_live']}; median s per step: "
                        + ", ".join(f"{k} {v:.3f}" for k, v in steps.items())))
    return rows


def swap_rows(j: dict) -> list[Row]:
    each = [e["announce_to_live_s"] for e in j["hot_swap"]["each"]]
    if not each:
        raise SystemExit(f"bench: no version went live in bench_swap's drive ({len(j['announced'])} announced)")
    steps = j["hot_swap"]["phase_s_median"]
    return [Row(f"weights announcement → live, a version every {j['every_s']:.0f} s into a {j['pace']} drive",
                "≤ 1 s", statistics.median(each), sorted(each)[int(0.95 * (len(each) - 1))], "s", max(each) <= 1.0,
                f"{len(each)} of {len(j['announced'])} announced went live, slowest {max(each):.2f} s; median s per "
                "step: " + ", ".join(f"{k} {v:.3f}" for k, v in steps.items()))]


def cpu_rows(j: dict) -> list[Row]:
    c = j["cpu_s_per_sim_s"]
    top = ", ".join(f"{k} {v:.2f}" for k, v in list(j["processes"].items())[:6])
    threads = ", ".join(f"{k} {v:.2f}" for k, v in list(j["agent_threads"].items())[:4])
    return [
        Row(f"agent tree without the simulator, {j['pace']} at 10 Hz", "≤ 0.7 core", c["robot_stages"], None,
            "CPU-s/sim-s", c["robot_stages"] <= 0.7, f"{top}; over {j['window_sim_s']:.0f} s of simulated time"),
        Row("agent tree with the simulator", "≤ 1.0 core", c["total"], None, "CPU-s/sim-s", c["total"] <= 1.0,
            f"simulator {c['simulator']:.2f}; the agent's threads: {threads}"),
    ]


STEPS = [
    Step("sim", "bench_sim.py", ["--frames", "300"], ["--frames", "60"], sim_rows),
    Step("slam", "bench_slam.py", ["--frames", "200", "--repeats", "3"], ["--frames", "60", "--repeats", "1"],
         slam_rows),
    Step("model", "bench_model.py", ["--threads", "2", "--runs", "30"], ["--threads", "2", "--runs", "8"], model_rows),
    Step("model_fast", "bench_model.py", ["--side", "128", "--threads", "1", "--runs", "30"],
         ["--side", "128", "--threads", "1", "--runs", "8"], model_rows),
    Step("lanes", "bench_lanes.py", ["--runs", "30"], ["--runs", "5"], lanes_rows),
    Step("replay", "bench_replay.py", ["--runs", "3"],
         ["--runs", "1", "--inserts", "160", "--e2e", "0", "--codec", "lz4", "--settle-s", "0"], replay_rows),
    Step("world_model", "bench_world_model.py", ["--threads", "1", "2", "--runs", "20"],
         ["--threads", "2", "--runs", "5"], world_model_rows),
    Step("train", "bench_train.py", ["--steps", "3"], ["--steps", "1", "--loader-samples", "5"], train_rows),
    Step("swap", "bench_swap.py", ["--duration", "40s", "--every", "5"], ["--duration", "20s", "--every", "5"],
         swap_rows),
    Step("cpu", "bench_cpu.py", ["--duration", "3m"], ["--duration", "50s", "--warmup", "15"], cpu_rows),
    Step("loop", "bench_loop.py", ["--duration", "10m"], ["--duration", "2m"], loop_rows),
]


def speed_probe_ms() -> float:
    """Median ms of a fixed one-core workload (sorting 2,000 rows of 2,000 floats): how fast the machine is now.

    This machine's speed changes markedly within minutes whatever its own load (a shared host),
    so each step's numbers are printed beside the probe taken just before it.
    """
    a = np.random.default_rng(0).random((2000, 2000))
    times = []
    for _ in range(5):
        t = time.perf_counter()
        np.sort(a, axis=1)
        times.append(1e3 * (time.perf_counter() - t))
    return statistics.median(times)


def run_step(step: Step, step_args: list[str], tree: Path = ROOT) -> tuple[list[Row], str, float, float, float]:
    """Run one tool in its own process on the code of `tree`; its rows, the command, the load average and the
    speed probe before it, and its wall time."""
    script = tree / "tools" / step.script
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        cmd = [sys.executable, str(script if script.is_file() else ROOT / "tools" / step.script), *step_args,
               "--json", str(out)]
        env = os.environ | {"OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": str(tree)}  # `tree`'s packages first
        load, probe = os.getloadavg()[0], speed_probe_ms()
        t = time.monotonic()
        done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
        wall = time.monotonic() - t
        if done.returncode != 0 or not out.is_file():
            tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
            raise SystemExit(f"bench: {' '.join(cmd[1:])} in {tree} failed (exit {done.returncode}):\n{tail}")
        rows = step.rows(json.loads(out.read_text()))
    return rows, "python " + " ".join(Path(c).relative_to(tree).as_posix() if c.startswith(str(tree)) else c
                                      for c in cmd[1:-2]), load, probe, wall


@contextlib.contextmanager
def baseline_tree(rev: str | None):
    """A temporary detached git worktree of `rev` (None: no baseline), removed afterwards."""
    if rev is None:
        yield None
        return
    with tempfile.TemporaryDirectory(prefix="dslp-baseline-") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), rev], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            yield tree
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)


def beside(rows: list[Row], base: list[Row] | None) -> list[tuple[Row, Row | None]]:
    """Each row with the baseline's row of the same name (or at the same place), if any."""
    if base is None:
        return [(r, None) for r in rows]
    named = {b.what: b for b in base}
    return [(r, named.get(r.what, base[i] if i < len(base) and base[i].unit == r.unit else None))
            for i, r in enumerate(rows)]


def markdown(results: list[tuple[Step, list[tuple[Row, Row | None]], str, float, float, float]], argv: list[str],
             baseline: str | None) -> str:
    """docs/benchmarks.md: the machine, the table, and the command of every row."""
    mark = {True: "met", False: "**missed**", None: ""}
    lines = [
        "# Performance against the docs/architecture.md budgets",
        "",
        f"Generated by `python tools/bench.py {' '.join(argv)}` on {time.strftime('%Y-%m-%d %H:%M %Z')}: "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, Python "
        f"{platform.python_version()}. Regenerate with the same command; each row's own command is listed below.",
        "",
        f"| what | budget | median | p95 |{f' baseline {baseline} |' if baseline else ''} unit | | notes |",
        f"| --- | --- | ---: | ---: |{' ---: |' if baseline else ''} --- | --- | --- |",
    ]
    for _, pairs, *_ in results:
        for r, b in pairs:
            p95 = "" if r.p95 is None else f"{r.p95:.3g}"
            base = "" if not baseline else f" {'' if b is None else f'{b.median:.3g}'} |"
            lines.append(f"| {r.what} | {r.budget} | {r.median:.3g} | {p95} |{base} {r.unit} | {mark[r.met]} | "
                         f"{r.note} |")
    probes = [probe for *_, probe, _ in results]
    lines += ["", "## Commands, load and wall time", "",
              f"The speed probe is a fixed one-core workload timed just before each step (`speed_probe_ms` in "
              f"tools/bench.py; lower is faster): it ranged {min(probes):.0f}–{max(probes):.0f} ms in this run. "
              "This machine's speed changes by 2x and more within minutes whatever its own load, so read each "
              "step beside its probe.", "",
              "| step | command | load average before | speed probe ms | wall s |",
              "| --- | --- | ---: | ---: | ---: |"]
    lines += [f"| {s.name} | `{cmd}` | {load:.1f} | {probe:.0f} | {wall:.0f} |"
              for s, _, cmd, load, probe, wall in results]
    return "\n".join(lines) + "\n"


def main() -> None:
    """Run the steps, print the table, write the markdown."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and a 2-minute loop (a smoke run)")
    ap.add_argument("--only", default="", help=f"comma-separated subset of {','.join(s.name for s in STEPS)}")
    ap.add_argument("--loop", default=None, help="duration of the sustained loop, e.g. 10m (default 10m, quick 2m)")
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also run every step on this git commit (e.g. main), in the same run, and show it beside")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks.md")
    args = ap.parse_args()
    wanted = {s for s in args.only.split(",") if s} or {s.name for s in STEPS}
    unknown = wanted - {s.name for s in STEPS}
    if unknown:
        raise SystemExit(f"bench: unknown step(s) {', '.join(sorted(unknown))}; known: "
                         f"{', '.join(s.name for s in STEPS)}")
    results = []
    with baseline_tree(args.baseline) as base_tree:
        for step in (s for s in STEPS if s.name in wanted):
            step_args = step.quick_args if args.quick else step.args
            if step.name == "loop" and args.loop:
                step_args = ["--duration", args.loop]
            print(f"bench: {step.name} ...", flush=True)
            rows, cmd, load, probe, wall = run_step(step, step_args)
            base = run_step(step, step_args, base_tree)[0] if base_tree is not None else None
            pairs = beside(rows, base)
            results.append((step, pairs, cmd, load, probe, wall))
            for r, b in pairs:
                p95 = "" if r.p95 is None else f" (p95 {r.p95:.3g})"
                verdict = {True: "met", False: "MISSED", None: ""}[r.met]
                was = "" if b is None else f" [baseline {b.median:.3g}]"
                print(f"  {r.what}: {r.median:.3g}{p95}{was} {r.unit}  {r.budget} {verdict}  {r.note}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(markdown(results, sys.argv[1:], args.baseline))
    print(f"bench: wrote {args.out}")


if __name__ == "__main__":
    main()
