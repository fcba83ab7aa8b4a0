"""Shared test set-up: one torch/BLAS thread per process (the libgomp trap, docs/libraries.md §7)."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402

from core.bus import open_session  # noqa: E402
from tests.replay_support import bus_config  # noqa: E402
from tests.support import private_bus_toml  # noqa: E402


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", help="also run tests marked slow")


# the files that run the agent and its daemons as processes for a minute or more go to the two workers first, longest
# first, so that no long one starts when the other worker has nothing left
LONG_FILES = ("test_main_job.py", "test_operator_view.py", "test_process_hygiene.py", "test_kitti_run.py",
              "test_zenoh_run.py", "test_fleet.py", "test_live_loop.py", "test_agent_run.py", "test_worker_restarts.py",
              "test_lidar_only_run.py", "test_georef.py", "test_learner_daemon.py", "test_rosbag.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the same order in every worker
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def sim_run(tmp_path_factory):
    """One real `dslp-agent run` (25 s of simulated driving, lockstep) shared by the tests that need a drive.

    Returns the run directory: gt/, summary.json, metrics.jsonl and the replay store its own daemon wrote.
    """
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("sim_run")
    config = root / "config.toml"
    # small regions, so that a 25 s drive spans several and the learner has held-out ones to validate on
    config.write_text(private_bus_toml() + "\n[agent.samples]\nregion_size_m = 20.0\n")
    out = root / "run"
    env = dict(os.environ, HOME=str(root / "home"))
    cmd = [sys.executable, "-c", "from agent.cli import main; main()", "run", "--config", str(config), "--world",
           "grid", "--seed", "1", "--duration", "25s", "--pace", "lockstep", "--out", str(out), "--no-learner"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def learner_store(sim_run, tmp_path_factory):
    """The sim drive's samples in two places 1 km apart (tests/learner_support.py): a training and a held-out one."""
    from tests.learner_support import two_place_store

    return two_place_store(sim_run / "replay", tmp_path_factory.mktemp("learner_store") / "replay")


@pytest.fixture
def bus():
    """A private loopback bus for one test."""
    return bus_config()


@pytest.fixture
def session(bus):
    """A zenoh session on that bus, closed after the test."""
    with open_session(bus) as s:
        yield s
