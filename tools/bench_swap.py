"""Benchmark the hot-swap alone (budget: announcement -> live <= 1 s): a real agent drives, this script is its learner.

`dslp-agent run --no-learner --weights DIR` drives on a private loopback bus (realtime by default,
so its frame loop, inference thread and replay daemon load the machine as in the main job); this
script writes the next DSLP version (the default learner's net) into DIR every `--every` seconds and
announces it with a real `WeightsPublisher`, so the agent reads the file directly, as it does
its own learner's. The report is each swap's steps from summary.json (transit, queued, fetch,
check, load, probe, swap; see tools/bench_loop.py) and their medians. Unlike bench_loop no
learner trains meanwhile, so the numbers show the swap path itself on a machine this busy.

    OMP_WAIT_POLICY=PASSIVE python tools/bench_swap.py --duration 60s --every 5 --json swap.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import torch
import zenoh
from bench_loop import ROOT, bench_config, swap_report

sys.path.insert(0, str(ROOT))
from agent.weights.manifest import Manifest  # noqa: E402
from core.bus import zenoh_config  # noqa: E402
from core.config import BusConfig  # noqa: E402
from learner.config import LearnerConfig  # noqa: E402
from learner.publisher import WeightsPublisher  # noqa: E402
from learner.train import fresh_model  # noqa: E402
from learner.weights import WeightsDir  # noqa: E402
from replay.schema import STATUS, key  # noqa: E402


def save_version(weights: WeightsDir, seed: int) -> Manifest:
    """The next version: the default learner's net, seeded (the agent cannot tell it from a trained one)."""
    parent = weights.latest()
    net = fresh_model(LearnerConfig(seed=seed)).eval()
    return weights.save(net, parent=parent.version if parent else None, step=seed)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", default="60s", help="simulated time to drive")
    parser.add_argument("--every", type=float, default=5.0, help="wall seconds between announcements")
    parser.add_argument("--world", default="grid")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--pace", default="realtime", choices=["realtime", "lockstep"])
    parser.add_argument("--out", type=Path, help="run directory (default: runs/bench-swap-<time>)")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = args.out or ROOT / "runs" / f"bench-swap-{datetime.now():%Y%m%d-%H%M%S}"
    out.parent.mkdir(parents=True, exist_ok=True)
    config = bench_config(out.parent / f"{out.name}.toml", None, False)
    endpoint = config.read_text().split('"')[1]
    weights = WeightsDir(out.parent / f"{out.name}-weights")
    if weights.versions():
        raise SystemExit(f"{weights.path} holds versions already: choose another --out")
    save_version(weights, 1)  # the start weights
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--world", args.world, "--seed",
           str(args.seed), "--duration", args.duration, "--pace", args.pace, "--out", str(out), "--no-learner",
           "--weights", str(weights.path)]
    env = dict(os.environ, OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"))
    load_start = os.getloadavg()
    log_path = out.parent / f"{out.name}.log"
    announced = []
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session, \
            log_path.open("wb") as log:
        status = session.declare_subscriber(key(STATUS, robot="r1"))
        publisher = WeightsPublisher(session, weights)
        agent = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            while agent.poll() is None and status.try_recv() is None:
                time.sleep(0.1)  # the agent is up and driving
            last_status_s = time.monotonic()
            next_s = last_status_s + args.every
            while agent.poll() is None:
                if status.try_recv() is not None:
                    last_status_s = time.monotonic()
                # the 1 Hz status stops with the drive: a version announced while the agent shuts down
                # would never go live and is no swap to measure
                if time.monotonic() >= next_s and time.monotonic() - last_status_s < 2.5:
                    manifest = save_version(weights, len(announced) + 2)
                    publisher.announce(manifest)
                    announced.append(manifest.version)
                    next_s = time.monotonic() + args.every
                time.sleep(0.05)
        finally:
            agent.wait()
            publisher.close()
    if agent.returncode != 0:
        print(f"the agent exited with {agent.returncode}; see {log_path}", file=sys.stderr)
        return 1
    summary = json.loads((out / "summary.json").read_text())
    report = {"command": " ".join(cmd), "pace": args.pace, "every_s": args.every, "loadavg_start": load_start,
              "loadavg_end": os.getloadavg(), "cpus": os.cpu_count(), "announced": announced,
              "frames_processed": summary["frames"], "frames_dropped": summary["dropped_frames"],
              "inference_lag_s": summary["inference_lag_s"],
              "versions_live": [e["version"] for e in summary["versions_live"]],
              "hot_swap": swap_report(summary["versions_live"])}
    (out / "bench_swap.json").write_text(json.dumps(report, indent=2) + "\n")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
