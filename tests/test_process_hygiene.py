"""Process hygiene: an agent killed with `kill -9` leaves no child behind.

A real `dslp-agent run` on a private bus starts its replay daemon, its learner (training, so its
data-loader workers are up), the simulator process and the loop-closure process. The test waits
until the learner has its workers, notes every descendant of the agent, kills the agent with
SIGKILL, and every one of them must be gone within a few seconds (core/lifeline.py).
"""

import json
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest
import zenoh

from core.bus import zenoh_config
from core.config import BusConfig
from replay.schema import STATUS, key
from tests.support import private_bus_toml

# the learner trains as soon as 8 samples are in, in long rounds: its loader workers are up when the agent dies
LEARNER = """
[agent.samples]
region_size_m = 20.0

[learner]
min_train_samples = 8
retrain_every_samples = 8
steps_per_round = 1000
first_round_steps = 1000
nice = 10  # a lockstep drive takes every core it may: at its default 19 the learner would wait for it

[learner.optim]
batch_size = 2
"""
# the learner's forkserver and resource tracker, started just before the kill, most likely notice their parent's end
# only once their own start-up (importing torch) is done: on 2 cores beside another end-to-end test, over 10 s
GONE_WITHIN_S = 30.0


def loader_workers(learner_pid: int) -> list[psutil.Process]:
    """The learner's grandchildren: data-loader workers, forked by its forkserver."""
    try:
        return [p for c in psutil.Process(learner_pid).children() for p in c.children()]
    except psutil.NoSuchProcess:
        return []


def _running(p: psutil.Process) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def status_until(sub, agent: subprocess.Popen, pred, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert agent.poll() is None, "the agent exited before the test killed it"
        smp = sub.try_recv()
        if smp is not None and pred(status := json.loads(smp.payload.to_string())):
            return status
        time.sleep(0.1)
    raise AssertionError(f"no such status within {timeout_s} s")


@pytest.mark.timeout(600)
def test_the_children_of_an_agent_killed_outright_end_with_it(tmp_path) -> None:
    bus_toml = private_bus_toml()
    endpoint = bus_toml.split('"')[1]
    config = tmp_path / "config.toml"
    config.write_text(bus_toml + LEARNER)
    env = dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--world", "grid", "--seed", "1",
           "--duration", "600s", "--pace", "lockstep", "--out", str(tmp_path / "run")]
    descendants: list[psutil.Process] = []
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session, \
            (tmp_path / "agent.log").open("wb") as log:
        sub = session.declare_subscriber(key(STATUS, robot="r1"))
        agent = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            s = status_until(sub, agent, lambda s: s["learner"]["state"] == "up", 300)
            learner_pid = s["learner"]["child_pid"]
            deadline = time.monotonic() + 300
            while not loader_workers(learner_pid):
                assert time.monotonic() < deadline, "the learner never started its data-loader workers"
                time.sleep(0.5)
            descendants = psutil.Process(agent.pid).children(recursive=True)
            roles = {p.pid: " ".join(p.cmdline()[1:4]) for p in descendants}
            os.kill(agent.pid, signal.SIGKILL)
            agent.wait()
            _, alive = psutil.wait_procs(descendants, timeout=GONE_WITHIN_S)
            alive = [p for p in alive if _running(p)]  # a zombie has ended; only its reaping is pending
        finally:
            agent.kill()
            for p in descendants:
                if p.is_running():
                    p.kill()
    assert {s["replay"]["child_pid"], learner_pid} <= set(roles)
    assert len(descendants) >= 6  # replay daemon, learner, its forkserver and worker, simulator, loop closure
    assert alive == [], f"still running {GONE_WITHIN_S} s after the agent: {[roles[p.pid] for p in alive]}"


@pytest.mark.timeout(300)
def test_an_agent_whose_whole_group_gets_sigterm_exits_and_leaves_nothing(tmp_path) -> None:
    """systemd's default stop (and `kill -TERM -PGID`) signals every process of the group at once."""
    bus_toml = private_bus_toml()
    endpoint = bus_toml.split('"')[1]
    config = tmp_path / "config.toml"
    config.write_text(bus_toml)
    env = dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--world", "grid", "--seed", "1",
           "--duration", "600s", "--pace", "lockstep", "--no-learner", "--out", str(tmp_path / "run")]
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session, \
            (tmp_path / "agent.log").open("wb") as log:
        sub = session.declare_subscriber(key(STATUS, robot="r1"))
        agent = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, process_group=0)
        try:
            status_until(sub, agent, lambda s: s["frames"] >= 30, 240)
            descendants = psutil.Process(agent.pid).children(recursive=True)
            os.killpg(agent.pid, signal.SIGTERM)
            agent.wait(timeout=60)
            _, alive = psutil.wait_procs(descendants, timeout=GONE_WITHIN_S)
        finally:
            agent.kill()
    assert [p for p in alive if _running(p)] == []
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] >= 30 and summary["stopped_by"] == "signal" and summary["error"] is None
    assert agent.returncode == 0
