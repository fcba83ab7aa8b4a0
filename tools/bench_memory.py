"""Benchmark the agent's memory on a long drive: RSS of the agent and all its children against time.

The docs/architecture.md budget: agent memory after 1 h of driving <= 2 GiB RSS (also wanted: the RSS at
30 minutes and a flat slope after warm-up). The agent runs for real (`dslp-agent run` of this checkout),
lockstep by default; every `--every` seconds the RSS of its process tree (loop-closure detector,
replay daemon and source process included) is sampled. Prints JSON: the samples, the slope after
`--warmup` seconds of driving (least squares, MiB per simulated minute) and the final RSS.
Usage: python tools/bench_memory.py [--world grid] [--seed N] [--duration 600s] [--pace lockstep] [--no-learner]
       [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]


def tree_rss_mib(proc: psutil.Process) -> dict[str, float]:
    """RSS (MiB) of a process and of each descendant, keyed by role (summed per role); `<role>_anon` is the
    anonymous part (heap), without mapped files such as the LMDB store, which the kernel can reclaim."""
    out: dict[str, float] = {}
    for p in [proc, *proc.children(recursive=True)]:
        try:
            name = _name(p)
            out[name] = out.get(name, 0.0) + p.memory_info().rss / 2**20
            out[f"{name}_anon"] = out.get(f"{name}_anon", 0.0) + _anon_mib(p.pid)
        except (psutil.NoSuchProcess, FileNotFoundError):
            continue
    return out


def _anon_mib(pid: int) -> float:
    """RssAnon of a Linux process, MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _name(p: psutil.Process) -> str:
    cmd = p.cmdline()
    if any("agent.cli" in c for c in cmd):
        return "agent"
    if any("multiprocessing" in c or "spawn_main" in c for c in cmd):
        return "agent-child"
    if "replay.cli" in cmd or any("dslp-replay" in c for c in cmd):
        return "replay"
    return p.name()


def private_bus_config(directory: Path) -> Path:
    """A config.toml whose [bus] is a free loopback port, so the run starts its own replay daemon."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = directory / "bench_memory.toml"
    path.write_text(f'[bus]\nhub_endpoint = "tcp/127.0.0.1:{port}"\n')
    return path


def _sim_s(run_dir: Path) -> float | None:
    """Sensor time the run has reached (last line of metrics.jsonl)."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return None
    lines = path.read_text().splitlines()
    return json.loads(lines[-1]).get("sim_s") if lines else None


def slope_mib_per_min(t_s: np.ndarray, rss: np.ndarray, warmup_s: float) -> float | None:
    """Least-squares slope of RSS after the warm-up, MiB per minute of `t_s`."""
    keep = t_s >= warmup_s
    if keep.sum() < 3:
        return None
    return round(float(np.polyfit(t_s[keep] / 60.0, rss[keep], 1)[0]), 2)


def main() -> None:
    """Run the agent, sample its process tree's RSS, print the samples and the slope as JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="grid")
    ap.add_argument("--duration", default="600s")
    ap.add_argument("--pace", default="lockstep")
    ap.add_argument("--seed", type=int, default=None, help="the world's seed (default: the agent's)")
    ap.add_argument("--no-learner", action="store_true", help="the agent alone (its own processes only)")
    ap.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    ap.add_argument("--warmup", type=float, default=120.0, help="seconds of driving left out of the slope")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a temporary one)")
    args = ap.parse_args()
    scratch = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    out = args.out or scratch / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    # the agent's own entry point, imported from this checkout (cwd), not an installed copy
    cmd = [sys.executable, "-c", "from agent.cli import main; main()", "run",
           "--config", str(private_bus_config(scratch)), "--world", args.world, "--duration", args.duration,
           "--pace", args.pace, "--out", str(out)]
    cmd += ["--seed", str(args.seed)] if args.seed is not None else []
    cmd += ["--no-learner"] if args.no_learner else []
    # the agent's log goes to a file: a pipe read only at the end fills (64 KiB) and blocks the agent's
    # logging, which stalls a long drive
    log_path = scratch / "agent.log"
    with log_path.open("w") as log_file:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log_file)
    ps = psutil.Process(proc.pid)
    t0 = time.monotonic()
    samples = []
    try:
        while proc.poll() is None:
            rss = tree_rss_mib(ps)
            total = sum(v for k, v in rss.items() if not k.endswith("_anon"))
            anon = sum(v for k, v in rss.items() if k.endswith("_anon"))
            samples.append({"wall_s": round(time.monotonic() - t0, 1), "total_mib": round(total, 1),
                            "total_anon_mib": round(anon, 1), "sim_s": _sim_s(out),
                            **{k: round(v, 1) for k, v in rss.items()}})
            print(json.dumps(samples[-1]), file=sys.stderr, flush=True)
            deadline = time.monotonic() + args.every
            while proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.terminate()
        proc.wait(timeout=120)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    samples = [s for s in samples if s["sim_s"] is not None]  # before the first frame: start-up only
    t = np.array([s["sim_s"] for s in samples])  # driving time: lockstep wall time depends on the machine's load
    report = {
        "world": args.world, "duration": args.duration, "pace": args.pace, "run_dir": str(out), "rc": proc.returncode,
        "sim_time_s": summary.get("sim_time_s"), "frames": summary.get("frames"),
        "dropped_frames": summary.get("dropped_frames"), "load_avg_1m": round(os.getloadavg()[0], 2),
        "slope_total_mib_per_min": slope_mib_per_min(t, np.array([s["total_mib"] for s in samples]), args.warmup),
        "slope_total_anon_mib_per_min": slope_mib_per_min(t, np.array([s["total_anon_mib"] for s in samples]),
                                                          args.warmup),
        "slope_agent_mib_per_min": slope_mib_per_min(t, np.array([s.get("agent", 0.0) for s in samples]),
                                                     args.warmup),
        "final": samples[-1] if samples else None, "peak_total_mib": max((s["total_mib"] for s in samples), default=0),
        "samples": samples,
    }
    if proc.returncode:
        report["stderr_tail"] = log_path.read_text(errors="replace")[-2000:]
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
