"""The three CLIs as a user types them: --version, help that renders, --world checked at start, --set, --replay."""

import importlib.metadata
import os
import subprocess
import sys

import pytest

from replay.config import ReplayConfig
from replay.store import Encoded, ReplayWriter
from tests.replay_support import make_sample

CLIS = {"dslp-agent": "agent", "dslp-learner": "learner", "dslp-replay": "replay"}


def cli(prog: str, *args: str, tmp_path=None) -> subprocess.CompletedProcess:
    """`prog args...` as a subprocess, on a wide terminal so that help lines do not wrap."""
    env = dict(os.environ, COLUMNS="250", OMP_NUM_THREADS="1")
    if tmp_path is not None:
        env["HOME"] = str(tmp_path / "home")
    return subprocess.run([sys.executable, "-c", f"from {CLIS[prog]}.cli import main; main()", *args],
                          capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)


@pytest.mark.parametrize("prog", CLIS)
def test_version(prog) -> None:
    proc = cli(prog, "--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"{prog} {importlib.metadata.version('dslp')}"


def test_help_keeps_bracketed_words() -> None:
    agent = cli("dslp-agent", "run", "--help").stdout
    assert "[agent.sim] seed" in agent and "PATH.net.xml[.gz]" in agent and "[viz] rerun" in agent
    learner = cli("dslp-learner", "--help").stdout
    assert "[learner] first_round_steps" in learner and "--set" in learner
    assert "[replay], [bus]" in cli("dslp-replay", "serve", "--help").stdout


def test_unknown_world_fails_before_anything_starts(tmp_path) -> None:
    out = tmp_path / "run"
    proc = cli("dslp-agent", "run", "--world", "nowhere", "--out", str(out), tmp_path=tmp_path)
    assert proc.returncode == 2, proc.stderr
    for choice in ("grid", "spider", "random", "helsinki", "adlershof", ".net.xml", ".osm.pbf"):
        assert choice in proc.stderr
    assert not out.exists()  # no run directory, so no child was started either


def test_set_overrides_any_key_and_is_checked_like_the_file(tmp_path) -> None:
    proc = cli("dslp-agent", "check-config", "--set", "agent.sim.seed=7", "--set", "agent.sim.world=spider",
               "--set", "viz.port=9999", tmp_path=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "seed = 7" in proc.stdout and 'world = "spider"' in proc.stdout and "port = 9999" in proc.stdout
    for bad, needle in [("agent.sim.seed=abc", "agent.sim.seed"), ("agent.sim.sede=1", "unknown key"),
                        ("nope.x=1", "unknown table [nope]"), ("agent.sim.seed", "TABLE.KEY=VALUE")]:
        proc = cli("dslp-agent", "check-config", "--set", bad, tmp_path=tmp_path)
        assert proc.returncode == 2 and needle in proc.stderr, (bad, proc.stderr)


def test_learner_set_is_checked_at_start(tmp_path) -> None:
    proc = cli("dslp-learner", "--replay", str(tmp_path / "store"), "--set", "learner.steps_per_rond=3",
               tmp_path=tmp_path)
    assert proc.returncode == 2 and "learner.steps_per_rond" in proc.stderr, proc.stderr


def test_replay_store_is_spelt_replay_and_the_old_spelling_warns(tmp_path) -> None:
    store = tmp_path / "store"
    writer = ReplayWriter(store, ReplayConfig())
    writer.append([Encoded.of(make_sample("r1", 0))])
    writer.close()
    new = cli("dslp-replay", "verify", "--replay", str(store))
    assert new.returncode == 0 and "deprecated" not in new.stderr, new.stderr
    old = cli("dslp-replay", "verify", str(store))
    assert old.returncode == 0 and "deprecated" in old.stderr and "--replay PATH" in old.stderr
    assert cli("dslp-replay", "verify").returncode == 2
