"""core/lifeline.py: a child started with `parent_env` ends when its parent is killed outright, cleanly by
SIGTERM when it can, else by a hard exit after the grace period; without the variable nothing is watched."""

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from core.lifeline import PARENT_ENV, exit_with_parent

# the parent starts the child and prints its pid; the child reports how it ended in a file
PARENT = """
import subprocess, sys, time
from core.lifeline import parent_env
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]], env=parent_env())
print(child.pid, flush=True)
time.sleep(600)
"""
CHILD = """
import os, signal, sys, time
from core.lifeline import exit_with_parent
out = open(sys.argv[1], "w")
ignore = {ignore}
signal.signal(signal.SIGTERM, (lambda *_: None) if ignore else (lambda *_: (out.write("; sigterm"), sys.exit(0))))
exit_with_parent(grace_s=0.5)
out.write("ready, variable consumed" if "DSLP_PARENT_PID" not in os.environ else "ready, variable left")
out.flush()
time.sleep(600)
"""


def run_family(tmp_path, ignore_sigterm: bool) -> str:
    """Start parent and child, kill -9 the parent, wait for the child to end; return what it wrote."""
    report = tmp_path / "child.txt"
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    parent = subprocess.Popen([sys.executable, "-c", PARENT, CHILD.format(ignore=ignore_sigterm), str(report)],
                              env=env, stdout=subprocess.PIPE, text=True)
    child = psutil.Process(int(parent.stdout.readline()))
    deadline = time.monotonic() + 30
    while "ready" not in (report.read_text() if report.exists() else ""):
        assert time.monotonic() < deadline, "the child never started watching"
        time.sleep(0.05)
    parent.kill()
    parent.wait()
    try:
        child.wait(timeout=10)  # psutil.TimeoutExpired: it outlived its parent
    finally:
        if child.is_running():
            child.kill()
    return report.read_text()


@pytest.mark.timeout(60)
def test_a_child_is_stopped_by_sigterm_when_its_parent_is_killed(tmp_path) -> None:
    assert run_family(tmp_path, ignore_sigterm=False) == "ready, variable consumed; sigterm"


@pytest.mark.timeout(60)
def test_a_child_that_ignores_sigterm_exits_hard_after_the_grace(tmp_path) -> None:
    assert run_family(tmp_path, ignore_sigterm=True) == "ready, variable consumed"  # and gone all the same


def test_without_a_parent_variable_nothing_is_watched(monkeypatch) -> None:
    monkeypatch.delenv(PARENT_ENV, raising=False)
    assert exit_with_parent() is None


def test_a_parent_gone_already_stops_the_child_at_once(tmp_path) -> None:
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    code = subprocess.run([sys.executable, "-c", "import time; from core.lifeline import exit_with_parent; "
                           f"exit_with_parent({gone.pid}, grace_s=0.5); time.sleep(30)"],
                          env=dict(os.environ, PYTHONPATH=os.getcwd()), timeout=20).returncode
    assert code == -signal.SIGTERM
