"""`dslp-agent run` as a process, as the end-to-end tests drive it: a tiny learner, the status watch, start/stop."""

import json
import signal
import subprocess
import time
from pathlib import Path

import zenoh

from replay.schema import LANE_GRAPH, STATUS, key


def tiny_learner(*extra: str) -> str:
    """A learner that trains 2 steps on batches of 2 whenever 8 new samples arrived and publishes every round (2 steps
    on a handful of samples need not beat the live weights), at nice 0: below a lockstep drive, which takes every
    core it may, the learner waited minutes for a version. `extra` lines go into its [learner] table."""
    return "\n".join(["", "[learner]", "min_train_samples = 8", "retrain_every_samples = 8", "steps_per_round = 2",
                      "first_round_steps = 2", "val_max_samples = 4", 'publish = "always"', "nice = 0", *extra, "",
                      "[learner.optim]", "batch_size = 2", ""])


class Watch:
    """The agent's status and lane graphs as the test sees them."""

    def __init__(self, session: zenoh.Session, proc: subprocess.Popen, log: Path) -> None:
        self._status = session.declare_subscriber(key(STATUS, robot="r1"))
        # lane graphs are copied out as they arrive, so none waits in a zenoh receive buffer until the end
        self.graphs: list[bytes] = []
        self._graph_sub = session.declare_subscriber(key(LANE_GRAPH, robot="r1"),
                                                     lambda smp: self.graphs.append(smp.payload.to_bytes()))
        self._proc, self._log = proc, log
        self.last: dict = {}

    def until(self, what: str, pred, timeout_s: float = 600.0) -> dict:
        """The first status that satisfies `pred` (the agent must stay up meanwhile)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self._proc.poll() is None, f"agent exited while waiting for {what}: {self._log.read_text()[-3000:]}"
            smp = self._status.try_recv()
            if smp is None:
                time.sleep(0.1)
                continue
            self.last = json.loads(smp.payload.to_string())
            if pred(self.last):
                return self.last
        raise AssertionError(f"no status with {what} within {timeout_s} s; last: {self.last}")


def version(status: dict) -> int:
    return 0 if status["model_version"] == "untrained" else int(status["model_version"][1:])


def start(cmd: list[str], env: dict, log: Path) -> subprocess.Popen:
    with log.open("ab") as out:
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=120)
    finally:
        proc.kill()
