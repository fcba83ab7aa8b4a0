"""A fleet on a real distributed engine: two agents feed one replay daemon, `torchrun` trains on two ranks.

Real processes on loopback, the test is the zenoh hub. Agents r1 and r2 drive different seeds of
the grid world into one `dslp-replay serve`; `torchrun --nproc-per-node 2` (gloo, one thread per
rank) trains from the store, each rank on its own shard; rank 0 validates and publishes, both ranks
end the round on the published weights, and the version goes live on both agents.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import zenoh

from core.bus import zenoh_config
from core.config import BusConfig
from learner.weights import WeightsDir
from replay.schema import MODEL_ANNOUNCE, STATUS, key
from replay.store import ReplayReader
from tests.replay_support import ROOT, start_daemon, wait_for
from tests.support import free_port

ROBOTS = {"r1": 1, "r2": 2}  # robot -> simulation seed
# a learner that trains 2 steps on batches of 2 per rank; a small crop and no geometric augmentation keep the
# split's guard band (learner/split.py) narrow, so a short drive has training samples beside its held-out place
TINY = """
[agent.inference]
rate_hz = 0.5            # few inferences: the 2 cores also train
resolution_m = 0.2       # the learner's grid below

[agent.lanes.map]
tile_m = 12.8            # at most half that 26 m field

[learner]
min_train_samples = 8
retrain_every_samples = 1000  # one round in this test: the first, as soon as 8 training samples are in
first_round_steps = 2
val_region_m = 10.0      # a held-out place within a short drive
val_max_samples = 4
publish = "always"       # 2 steps on a handful of samples need not beat the untrained net: validate, then publish
gate_graph_samples = 0   # the loss is enough here; lane-graph fits would cost the 2 cores a while
loader_workers = 0
poll_s = 0.5

[learner.labels]
resolution_m = 0.2       # a 26 m crop

[learner.augment]
geometric = false        # no zoom or shift to widen the guard band

[learner.optim]
batch_size = 2
"""


def live_version(status: dict) -> int:
    return 0 if status["model_version"] == "untrained" else int(status["model_version"][1:])


def start(cmd: list[str], env: dict, log: Path) -> subprocess.Popen:
    with log.open("ab") as out:
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen, timeout_s: float = 60.0) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout_s)
    finally:
        proc.kill()


def stop_all(procs: dict[str, subprocess.Popen]) -> dict[str, int]:
    """SIGTERM to the agents and to each rank at once (torchrun itself exits 0 once its ranks did); exit codes."""
    for name, proc in procs.items():
        for target in psutil.Process(proc.pid).children() if name == "learner" else [proc]:
            target.send_signal(signal.SIGTERM)  # ranks stop together after the round: rank 0 decides
    return {name: proc.wait(timeout=120) for name, proc in procs.items()}


@pytest.mark.timeout(480)
def test_two_agents_feed_one_store_and_two_ranks_train_what_both_run(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = f'[bus]\nhub_endpoint = "{endpoint}"\n'
    store, out = tmp_path / "replay", tmp_path / "learner"
    env = dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    learner_conf = tmp_path / "learner.toml"
    learner_conf.write_text(bus + TINY)
    procs: dict[str, subprocess.Popen] = {}
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session:
        statuses = {robot: session.declare_subscriber(key(STATUS, robot=robot)) for robot in ROBOTS}
        announced: list[dict] = []
        session.declare_subscriber(MODEL_ANNOUNCE, lambda smp: announced.append(json.loads(smp.payload.to_string())))
        try:
            procs["replay"] = start_daemon(store, BusConfig(hub_endpoint=endpoint))
            wait_for(lambda: (store / "data.mdb").exists(), what="the replay store")
            for robot, seed in ROBOTS.items():
                conf = tmp_path / f"{robot}.toml"
                conf.write_text(f'{bus}\n[agent]\nrobot_id = "{robot}"\n\n[replay]\npath = "{store}"\n' + TINY)
                cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(conf), "--world", "grid", "--seed",
                       str(seed), "--duration", "600s", "--pace", "lockstep", "--out", str(tmp_path / robot),
                       "--no-learner", "--weights", "untrained"]
                procs[robot] = start(cmd, env, tmp_path / f"{robot}.log")
            cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                   str(free_port()), "-m", "learner.cli", "--replay", str(store), "--config", str(learner_conf),
                   "--out", str(out)]
            procs["learner"] = start(cmd, env, tmp_path / "learner.log")
            # both agents run the version the ranks trained
            live = dict.fromkeys(ROBOTS, 0)
            deadline = time.monotonic() + 240
            while min(live.values()) < 1:
                assert time.monotonic() < deadline, f"versions live {live}: {(tmp_path / 'learner.log').read_text()}"
                assert all(p.poll() is None for p in procs.values()), {n: p.poll() for n, p in procs.items()}
                for robot, sub in statuses.items():
                    while (smp := sub.try_recv()) is not None:
                        live[robot] = live_version(json.loads(smp.payload.to_string()))
                time.sleep(0.1)
            # all at once: each agent scores its lane maps against ground truth as it closes
            codes = stop_all({name: procs[name] for name in ("learner", *ROBOTS)})
        finally:
            for proc in procs.values():
                if proc.poll() is None:
                    stop(proc)
    log = (tmp_path / "learner.log").read_text()
    assert codes == {"learner": 0, **dict.fromkeys(ROBOTS, 0)}, (codes, log[-3000:])
    # one store holds both robots' samples
    reader = ReplayReader(store)
    assert set(reader.state().robots) == set(ROBOTS)
    reader.close()
    # each rank trained on its own part of the training keys
    shards = re.findall(r"rank (\d) of 2: (\d+) of (\d+) training samples", log)
    first = {rank: (int(n), int(total)) for rank, n, total in reversed(shards)}  # the first round's line per rank
    assert set(first) == {"0", "1"} and all(0 < n < total for n, total in first.values()), shards
    # one rank published v1, once; both ranks ended the round on exactly its weights
    weights = WeightsDir(out / "weights")
    v1 = weights.manifest(1)
    assert [a["version"] for a in announced].count(1) == 1 and v1.metrics["val_samples"] > 0
    digests = re.findall(r"rank (\d) of 2: weights sha256 (\w+)", log)
    assert dict(reversed(digests)) == {"0": v1.sha256, "1": v1.sha256}, digests
    # and it went live on both agents
    for robot in ROBOTS:
        summary = json.loads((tmp_path / robot / "summary.json").read_text())
        assert "v1" in [e["version"] for e in summary["versions_live"]], summary["versions_live"]
