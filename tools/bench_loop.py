"""Benchmark the sustained main job: `dslp-agent run` with its replay daemon and learner children.

Runs the README's main command on a private loopback port for `--duration` (the agent at the
lidar's 10 Hz with `--pace realtime`, inference at 2 Hz, the replay daemon storing, the learner
training), samples the resident memory of the agent and every child process every few seconds,
and reports frames dropped by the source and skipped by inference, the inference lag median/p95,
the stage timings and the RSS of each process at the end and at its peak. `--no-learner` gives
the baseline that shows what the learner costs the agent.

Each hot-swap is broken down by step (budget: announcement -> live <= 1 s): transit (the learner's
put to the agent's callback), queued, fetch (file or bus), check (size, sha256, signature), load
(build the net, strict load), probe, swap (probe done -> the reference swapped), and
`first_inference_s` (put -> the first inference on the version starts). The default learner
publishes rarely; `--frequent-versions` makes it publish after every 16 new samples (5 steps a
round, no gate), so a short run gives a median over several swaps.

    OMP_WAIT_POLICY=PASSIVE python tools/bench_loop.py --duration 10m
    OMP_WAIT_POLICY=PASSIVE python tools/bench_loop.py --duration 10m --no-learner
    OMP_WAIT_POLICY=PASSIVE python tools/bench_loop.py --duration 2m --frequent-versions --json swap.json
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_EVERY_S = 5.0
FREQUENT_VERSIONS = """
[learner]
min_train_samples = 16
retrain_every_samples = 16
steps_per_round = 5
publish = "always"  # every validated round publishes: the bench measures swaps, not learning
"""


def free_port() -> int:
    """A loopback TCP port nobody listens on now (the bench must not meet a running dslp system)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_config(path: Path, extra: Path | None, frequent_versions: bool) -> Path:
    """The config of the run: the given file, plus a private [bus] hub unless it has a [bus] table."""
    text = extra.read_text() if extra is not None else ""
    if "[bus]" not in text:
        text = f'[bus]\nhub_endpoint = "tcp/127.0.0.1:{free_port()}"\n\n' + text
    if frequent_versions:
        if "[learner]" in text:
            raise SystemExit("--frequent-versions sets [learner]; leave that table out of --config")
        text += FREQUENT_VERSIONS
    path.write_text(text)
    return path


def swap_report(versions_live: list[dict]) -> dict:
    """Every swap after the start weights, and the median of each step over them (seconds)."""
    swaps = versions_live[1:]  # [0]: the start weights
    phases = sorted({k for e in swaps for k in e.get("phases_s", {})})

    def median(values: list[float]) -> float | None:
        return round(statistics.median(values), 4) if values else None

    return {
        "swaps": len(swaps),
        "announce_to_live_s_median": median([e["announce_to_live_s"] for e in swaps]),
        "first_inference_s_median": median([e["first_inference_s"] for e in swaps
                                            if e.get("first_inference_s") is not None]),
        "phase_s_median": {k: median([e["phases_s"][k] for e in swaps if k in e.get("phases_s", {})])
                           for k in phases},
        "sources": [e.get("source") for e in swaps],
        "each": [{k: e.get(k) for k in ("version", "announce_to_live_s", "first_inference_s", "source", "phases_s")}
                 for e in swaps],
    }


def role(proc: psutil.Process) -> str:
    """A process's role in the run's tree: its kernel name where it has a dslp- one (tools/bench_cpu.py names
    them), else agent, replay or learner from its command line."""
    if (name := proc.name()).startswith("dslp-"):
        return name
    cmd = " ".join(proc.cmdline())
    for name, module in (("replay", "replay.cli"), ("learner", "learner.cli"), ("agent", "agent.cli"),
                         ("multiprocessing child", "multiprocessing")):  # the agent's spawned children
        if module in cmd:
            return name
    return proc.name()


def tree(root: psutil.Process) -> list[psutil.Process]:
    """`root` and all its descendants; none once it is gone."""
    try:
        return [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def rss_by_process(root: psutil.Process) -> dict[str, float]:
    """Resident memory (MiB) of the agent and each descendant, keyed "role pid" (forked ones share pages)."""
    out: dict[str, float] = {}
    for p in tree(root):
        try:
            out[f"{role(p)} {p.pid}"] = round(p.memory_info().rss / 2**20, 1)
        except psutil.NoSuchProcess:
            continue
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", default="10m", help="simulated time to drive (realtime: wall time too)")
    parser.add_argument("--world", default="grid")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--pace", default="realtime", choices=["realtime", "lockstep"])
    parser.add_argument("--config", type=Path, help="config.toml to start from (default: the code's defaults)")
    parser.add_argument("--no-learner", action="store_true", help="baseline: agent and replay daemon only")
    parser.add_argument("--frequent-versions", action="store_true",
                        help="the learner publishes every 16 samples, for a median over several hot-swaps")
    parser.add_argument("--out", type=Path, help="run directory (default: runs/bench-loop-<time>)")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    out = args.out or ROOT / "runs" / f"bench-loop-{datetime.now():%Y%m%d-%H%M%S}"
    out.parent.mkdir(parents=True, exist_ok=True)
    config = bench_config(out.parent / f"{out.name}.toml", args.config, args.frequent_versions)
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--world", args.world, "--seed",
           str(args.seed), "--duration", args.duration, "--pace", args.pace, "--out", str(out)]
    cmd += ["--no-learner"] if args.no_learner else []
    env = dict(os.environ, OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"))
    load_start = os.getloadavg()
    t0 = time.monotonic()
    log_path = out.parent / f"{out.name}.log"
    with log_path.open("wb") as log:
        agent = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        root = psutil.Process(agent.pid)
        last: dict[str, float] = {}
        peak: dict[str, float] = {}
        while agent.poll() is None:
            now = rss_by_process(root)
            if len(now) >= len(last):  # children are stopped at the end: keep the last full picture
                last = now
            peak = {k: max(v, peak.get(k, 0.0)) for k, v in {**peak, **now}.items()}
            time.sleep(SAMPLE_EVERY_S)
    wall_s = time.monotonic() - t0
    if agent.returncode != 0:
        print(f"the agent exited with {agent.returncode}; see {log_path}", file=sys.stderr)
        return 1
    summary = json.loads((out / "summary.json").read_text())
    frames = summary["frames"] + summary["dropped_frames"]
    report = {
        "command": " ".join(cmd), "pace": args.pace, "learner": not args.no_learner, "wall_s": round(wall_s, 1),
        "loadavg_start": load_start, "loadavg_end": os.getloadavg(), "cpus": os.cpu_count(),
        "sim_time_s": summary["sim_time_s"], "frames_delivered": frames, "frames_processed": summary["frames"],
        "frames_dropped": summary["dropped_frames"],
        "frames_dropped_share": round(summary["dropped_frames"] / max(frames, 1), 3),
        "inferences": summary["inferences"], "inference_offered": summary["inference_offered"],
        "frames_skipped_by_inference": summary["frames_skipped_by_inference"],
        "inference_lag_s": summary["inference_lag_s"], "samples": summary["samples"],
        "versions_live": [e["version"] for e in summary["versions_live"]],
        "announce_to_live_s": [e["announce_to_live_s"] for e in summary["versions_live"][1:]],  # [0]: the start weights
        "hot_swap": swap_report(summary["versions_live"]),
        "world_model_hot_swap": swap_report(summary.get("world_model_versions_live") or [{}]),
        "wall_per_sim_s": round(wall_s / max(summary["sim_time_s"], 1e-9), 2),
        "stage_ms": {k: v for k, v in summary["timings"].items() if k in ("frame", "odometry", "bev", "lidar")},
        "rss_mib_end": last, "rss_mib_peak": peak, "lane_map_by_version": summary.get("lane_map_by_version"),
    }
    (out / "bench_loop.json").write_text(json.dumps(report, indent=2) + "\n")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
