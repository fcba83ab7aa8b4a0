"""The priority order of docs/architecture.md, Priorities: the learner lowers itself, never raises itself."""

import subprocess
import sys

import pytest

from learner.config import LearnerConfig

PROBE = ("import os; from learner.runner import lower_priority; lower_priority({nice}); "
         "print(os.getpriority(os.PRIO_PROCESS, 0))")


@pytest.mark.parametrize(("started_at", "asked", "runs_at"), [(0, 19, 19), (15, 10, 15)])
def test_the_learner_runs_at_its_nice_or_lower(started_at: int, asked: int, runs_at: int) -> None:
    done = subprocess.run(["nice", "-n", str(started_at), sys.executable, "-c", PROBE.format(nice=asked)],
                          capture_output=True, text=True, timeout=120, check=True)
    assert int(done.stdout.split()[-1]) == runs_at  # a learner started under `nice` stays there


def test_training_is_the_lowest_priority_by_default() -> None:
    from agent.live.config import InferenceConfig

    cfg = InferenceConfig()
    assert LearnerConfig().nice == 19 > max(cfg.thread_nice, cfg.lanes_nice)
