"""Benchmark the CPU the agent's process tree spends per simulated second, per process and per thread.

Runs `dslp-agent run` (default: grid world, `--pace capped`, no learner) on a private loopback port,
samples the CPU times (user + system) of the agent, each of its threads and every descendant once a
second, and reports CPU-seconds per simulated second over the steady part of the drive (after
`--warmup` of simulated time, up to the last sample with every process alive), grouped as
"simulator" (the simulator and the ground-truth scorer: a robot pays neither) and "robot stages"
(everything else), plus the total.
CPU times, not wall time: a shared machine slows the run down but changes these numbers much less.

Processes and threads are named by a `sitecustomize` hook put on the run's PYTHONPATH (the bench's
own instrument, not the agent's code): it gives each Python thread its name in the kernel
(/proc/PID/task/TID/comm) and each multiprocessing child its process name (dslp-sim, dslp-odometry,
dslp-loops, dslp-lanes, dslp-scorer), so the inference thread is told from the frame loop.

    OMP_WAIT_POLICY=PASSIVE python tools/bench_cpu.py --duration 2m
    OMP_WAIT_POLICY=PASSIVE python tools/bench_cpu.py --duration 2m --pace lockstep --json cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import psutil  # noqa: E402

from tools.bench_loop import bench_config, role, tree  # noqa: E402

SAMPLE_EVERY_S = 1.0
# the simulator worker (SUMO runs inside it, libsumo) and the scorer of the live map against the simulator's ground
# truth (started only where the run has GT lanes, agent/eval/version_maps.py): a robot runs neither
SIMULATOR = ("dslp-sim", "dslp-scorer")
# the hook every Python process of the run imports at start-up (PYTHONPATH): kernel names for threads and children
SITECUSTOMIZE = '''
import ctypes, multiprocessing.process, threading
_libc = ctypes.CDLL(None, use_errno=True)
def _name(text):
    _libc.prctl(15, text.encode()[:15], 0, 0, 0)  # PR_SET_NAME: this thread's comm
_inner = threading.Thread._bootstrap_inner
def _bootstrap_inner(self):
    _name(self.name)
    _inner(self)
threading.Thread._bootstrap_inner = _bootstrap_inner
_boot = multiprocessing.process.BaseProcess._bootstrap
def _bootstrap(self, *args, **kwargs):
    _name(self.name)
    return _boot(self, *args, **kwargs)
multiprocessing.process.BaseProcess._bootstrap = _bootstrap
'''


def snapshot(root: psutil.Process) -> dict[str, float]:
    """CPU seconds so far of each process ("name pid") and each of the agent's threads ("agent/thread tid")."""
    out: dict[str, float] = {}
    for p in tree(root):
        try:
            with p.oneshot():
                t = p.cpu_times()
                name = role(p)
                out[f"{name} {p.pid}"] = t.user + t.system
                if p.pid == root.pid:
                    for th in p.threads():
                        comm = Path(f"/proc/{p.pid}/task/{th.id}/comm").read_text().strip()
                        out[f"agent/{comm} {th.id}"] = th.user_time + th.system_time
        except (psutil.NoSuchProcess, FileNotFoundError, ProcessLookupError):
            continue
    return out


def latest_sim_s(metrics: Path) -> float | None:
    """The sensor time of metrics.jsonl's newest line; None before the first."""
    try:
        lines = metrics.read_bytes().splitlines()
    except FileNotFoundError:
        return None
    for line in reversed(lines):
        try:
            return float(json.loads(line)["sim_s"])
        except (ValueError, KeyError):
            continue  # a line being written
    return None


def per_sim_s(first: tuple[float, dict], last: tuple[float, dict]) -> tuple[float, dict[str, float]]:
    """Simulated seconds between two samples and CPU-s per simulated second of what both hold, by name."""
    (s0, c0), (s1, c1) = first, last
    sim = s1 - s0
    rates: dict[str, float] = {}
    for key, cpu in c1.items():
        if key in c0:
            name = key.rsplit(" ", 1)[0]
            rates[name] = rates.get(name, 0.0) + (cpu - c0[key]) / sim
    return sim, rates


def report(sim_s: float, rates: dict[str, float]) -> dict:
    """Processes grouped as simulator / robot stages, with the agent's threads listed under it."""
    procs = {k: round(v, 3) for k, v in sorted(rates.items(), key=lambda kv: -kv[1]) if "/" not in k}
    threads = {k.split("/", 1)[1]: round(v, 3) for k, v in sorted(rates.items(), key=lambda kv: -kv[1]) if "/" in k}
    simulator = sum(v for k, v in procs.items() if k.startswith(SIMULATOR))
    total = sum(procs.values())
    return {"window_sim_s": round(sim_s, 1), "cpu_s_per_sim_s": {
        "simulator": round(simulator, 3), "robot_stages": round(total - simulator, 3), "total": round(total, 3)},
        "processes": procs, "agent_threads": threads}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", default="2m", help="simulated time to drive")
    parser.add_argument("--warmup", type=float, default=20.0, help="simulated seconds left out at the start")
    parser.add_argument("--world", default="grid")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--pace", default="capped", choices=["capped", "lockstep", "realtime"])
    parser.add_argument("--config", type=Path, help="config.toml to start from (default: the code's defaults)")
    parser.add_argument("--learner", action="store_true", help="also start the learner child (default: none)")
    parser.add_argument("--out", type=Path, help="run directory (default: runs/bench-cpu-<time>)")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    out = args.out or ROOT / "runs" / f"bench-cpu-{datetime.now():%Y%m%d-%H%M%S}"
    out.parent.mkdir(parents=True, exist_ok=True)
    config = bench_config(out.parent / f"{out.name}.toml", args.config, frequent_versions=False)
    hook = out.parent / f"{out.name}.hook"
    hook.mkdir(exist_ok=True)
    (hook / "sitecustomize.py").write_text(SITECUSTOMIZE)
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--world", args.world, "--seed",
           str(args.seed), "--duration", args.duration, "--pace", args.pace, "--out", str(out)]
    cmd += [] if args.learner else ["--no-learner"]
    pythonpath = os.pathsep.join(p for p in (str(hook), str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    env = dict(os.environ, OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"), PYTHONPATH=pythonpath)
    load_start = os.getloadavg()
    t0 = time.monotonic()
    log_path = out.parent / f"{out.name}.log"
    samples: list[tuple[float, dict[str, float]]] = []
    with log_path.open("wb") as log:
        agent = psutil.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log)
        while agent.poll() is None:
            sim_s, cpu = latest_sim_s(out / "metrics.jsonl"), snapshot(agent)
            if sim_s is not None and (not samples or len(cpu) >= len(samples[-1][1])):
                samples.append((sim_s, cpu))  # children stop at the end: keep the last full picture
            time.sleep(SAMPLE_EVERY_S)
    wall_s = time.monotonic() - t0
    if agent.returncode != 0:
        print(f"the agent exited with {agent.returncode}; see {log_path}", file=sys.stderr)
        return 1
    steady = [s for s in samples if s[0] >= args.warmup]
    if len(steady) < 2 or steady[-1][0] - steady[0][0] < 5.0:
        print(f"too short a steady window after {args.warmup} s of warm-up; drive longer", file=sys.stderr)
        return 1
    result = {"command": " ".join(cmd), "pace": args.pace, "wall_s": round(wall_s, 1), "cpus": os.cpu_count(),
              "loadavg_start": load_start, "loadavg_end": os.getloadavg(),
              **report(*per_sim_s(steady[0], steady[-1]))}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    c = result["cpu_s_per_sim_s"]
    print(f"CPU-s per simulated s over {result['window_sim_s']} s: simulator {c['simulator']:.3f}, "
          f"robot stages {c['robot_stages']:.3f}, total {c['total']:.3f}")
    for k, v in result["processes"].items():
        print(f"  {k:<24}{v:8.3f}")
    print("  agent threads:")
    for k, v in result["agent_threads"].items():
        print(f"    {k:<22}{v:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
