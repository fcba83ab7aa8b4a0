"""Running one step of an experiment as a subprocess: its exact command, wall-clock and CPU time, its log."""

from __future__ import annotations

import logging
import os
import resource
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from tools.evaluate import clean

log = logging.getLogger(__name__)

PYTHON = "python"  # as the command is recorded; it runs under this interpreter
ENV = {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}  # one torch thread everywhere (2-core budget)


@dataclass(frozen=True, slots=True)
class Step:
    """One finished subprocess."""

    command: str  # as a person reruns it from the repository root
    wall_s: float
    cpu_s: float  # user + system of the child and its children
    log: str  # path of its stdout + stderr


def run_step(args: list[str], log_path: Path) -> Step:
    """Run `python ARGS...` from the repository root; raise with the log's tail if it fails."""
    command = shlex.join([PYTHON, *args])
    log.info("$ %s", command)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with log_path.open("w") as out:
        rc = subprocess.run([sys.executable, *args], stdout=out, stderr=subprocess.STDOUT,
                            env=os.environ | ENV, check=False).returncode
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if rc != 0:
        tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-15:])
        raise RuntimeError(f"exit {rc}: {command}\n(log {log_path})\n{tail}")
    return Step(command, round(wall, 2), round(cpu, 2), str(log_path))


def as_json(steps: list[Step]) -> list[dict]:
    """The steps as JSON-ready dicts."""
    return [clean(asdict(s)) for s in steps]
