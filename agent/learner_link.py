"""The agent's view of the learners on the bus and, when none answers at start, a learner child of its own.

`dslp-agent run` alone runs the whole loop, learner included, the way it starts a replay
daemon (docs/architecture.md, Processes). A learner holds a liveliness token per session,
`dslp/alive/learner/<zid>`; when none shows up within `probe_s`, the agent starts
`dslp-learner --replay <store> --out <run>/learner`, its output in `<run>/learner/learner.log`.
The child is never restarted: a learner that dies leaves the agent on its current weights and the
status says "gone"; one started again on the same `--out` resumes from its newest version.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from agent.records import LearnerOutcome, LearnerState
from agent.status_view import LearnerProgress, read_learner_progress
from core.lifeline import parent_env
from replay.schema import LEARNER_ALIVE, key

log = logging.getLogger(__name__)

# training is background work: the learner lowers itself to its `[learner] nice` (19) at start, so it gets
# the CPU that the 10 Hz frame loop, inference and the lane fit leave (docs/architecture.md, Priorities), and
# one torch thread with passive OpenMP waits keeps two processes from spin-waiting on 2 cores (docs/libraries.md §7)
CHILD_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}


@dataclass(frozen=True, slots=True)
class LearnerPlan:
    """`--learner` (the default): start a learner child when none answers on the bus."""

    config: Path | None  # the config.toml the agent read; the child reads its [learner] and [bus] there
    sets: tuple[str, ...] = ()  # the agent's --set items; the child takes those for its own tables
    init: Path | None = None  # the weights the agent started from: the child's first version (None: untrained)


def learner_command(store: Path, out_dir: Path, config: Path | None, sets: tuple[str, ...] = (),
                    init: Path | None = None) -> list[str]:
    """The `dslp-learner` command line of the child (also how to restart it by hand)."""
    cmd = [sys.executable, "-m", "learner.cli", "--replay", str(store), "--out", str(out_dir)]
    cmd += [arg for item in sets if item.split(".")[0] in ("learner", "bus") for arg in ("--set", item)]
    cmd += ["--init", str(init)] if init is not None else []
    return cmd + (["--config", str(config)] if config is not None else [])


def stop_child(child: subprocess.Popen, grace_s: float = 10.0) -> int:
    """SIGTERM; again after `grace_s` (a learner finishing its round exits at the second); then SIGKILL.

    The child leads its own process group, and whatever is left of the group goes too (the
    learner's data-loader workers also end with the learner on their own: core/lifeline.py).
    """
    for signal_child in (child.terminate, child.terminate, child.kill):
        if child.poll() is not None:
            break
        signal_child()
        try:
            child.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            log.info("learner child %d still running %.0f s after a signal", child.pid, grace_s)
    with contextlib.suppress(ProcessLookupError):  # nobody left in the group
        os.killpg(child.pid, signal.SIGKILL)
    return child.wait()


class LearnerLink:
    """Verbs: `state` (for the status), `close` (stops our child). Watches the learner tokens."""

    def __init__(self, session: zenoh.Session, plan: LearnerPlan | None, store: Path | None, run_dir: Path,
                 probe_s: float = 1.0) -> None:
        self._alive = session.liveliness().declare_subscriber(key(LEARNER_ALIVE, zid="*"), history=True)
        self._tokens: set[str] = set()
        self._seen = False  # a learner was up at some point
        self.child: subprocess.Popen | None = None
        self.log_path = run_dir / "learner" / "learner.log"
        if plan is None:
            log.info("--no-learner: weights come only from a learner started separately")
        elif self._wait(probe_s):
            log.info("a learner answers on the bus: using it")
        elif store is None:
            log.warning("no learner started: the replay daemon is not this agent's and [replay] path is empty, "
                        "so the store's location is unknown; run `dslp-learner --replay PATH` where it is")
        else:
            self.child = self._start(learner_command(store, run_dir / "learner", plan.config, plan.sets, plan.init))

    @property
    def weights_dir(self) -> Path | None:
        """Where our learner child writes its weights versions (None without a child)."""
        return self.log_path.parent / "weights" if self.child is not None else None

    def progress(self) -> LearnerProgress | None:
        """Our child's newest round, step and loss from its log; None without a child or before its first line."""
        return read_learner_progress(self.log_path) if self.child is not None else None

    def state(self) -> LearnerState:
        """Learners up on the bus, and our child: "up", "starting", "gone" (was up, left) or "none"."""
        self._drain()
        child_running = self.child is not None and self.child.poll() is None
        if self._tokens:
            state = "up"
        elif self._seen:
            state = "gone"
        else:
            state = "starting" if child_running else "none"
        return LearnerState(state, len(self._tokens), self.child.pid if self.child is not None else None,
                            None if self.child is None else self.child.poll())

    def close(self) -> LearnerOutcome:
        """Stop our child if it still runs; the summary's part."""
        state = self.state()
        if self.child is not None:
            verb = "stopped" if self.child.poll() is None else "had exited"
            code = stop_child(self.child)
            log.info("learner child %d %s (exit code %d); its log: %s", self.child.pid, verb, code, self.log_path)
        self._alive.undeclare()
        return LearnerOutcome(state, str(self.log_path) if self.child is not None else None)

    def _wait(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:  # history=True reports tokens that already exist
            if self._drain():
                return True
            time.sleep(0.01)
        return False

    def _drain(self) -> bool:
        while (smp := self._alive.try_recv()) is not None:
            if smp.kind == zenoh.SampleKind.PUT:
                self._tokens.add(str(smp.key_expr))
                self._seen = True
            else:
                self._tokens.discard(str(smp.key_expr))
                log.warning("a learner left the bus (%s); the agent keeps its current weights", smp.key_expr)
        return bool(self._tokens)

    def _start(self, cmd: list[str]) -> subprocess.Popen:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        env = parent_env(os.environ | {k: os.environ.get(k, v) for k, v in CHILD_ENV.items()})  # ends with us
        with self.log_path.open("ab") as out:
            child = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                     process_group=0)  # its own group: `stop_child` ends all of it
        # a process group, not a new session: with the kernel's autogroup scheduling every session is
        # a scheduling group of its own, which would get half the cores whatever its nice
        log.info("no learner answered: started one (pid %d), log %s", child.pid, self.log_path)
        return child
