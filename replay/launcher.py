"""A replay daemon child when none answers, so `dslp-agent run` alone works (docs/architecture.md, "Processes")."""

from __future__ import annotations

import logging
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from core.bus import open_session
from core.config import BusConfig, dump_toml
from core.errors import ReplayError
from core.lifeline import parent_env
from replay.config import ReplayConfig, ReplaySettings
from replay.schema import REPLAY_ALIVE

log = logging.getLogger(__name__)


def daemon_alive(session: zenoh.Session, timeout_s: float) -> bool:
    """Whether a replay daemon's liveliness token shows up within `timeout_s`."""
    with session.liveliness().declare_subscriber(REPLAY_ALIVE, history=True) as sub:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:  # history=True reports a token that already exists
            smp = sub.try_recv()
            if smp is not None and smp.kind == zenoh.SampleKind.PUT:
                return True
            time.sleep(0.01)
    return False


def ensure_daemon(bus_cfg: BusConfig, replay_path: Path, replay_cfg: ReplayConfig | None = None, *,
                  start_timeout_s: float = 30.0) -> subprocess.Popen | None:
    """Start `dslp-replay serve --replay replay_path` as a child unless a daemon answers on the bus.

    Returns the child (stop it with `stop_daemon`), or None when another daemon serves already.
    The child reads `replay_path/config.toml`, written here from `bus_cfg` and `replay_cfg`.
    """
    replay_cfg = replay_cfg or ReplayConfig()
    with open_session(bus_cfg) as session:
        if daemon_alive(session, replay_cfg.daemon_probe_s):
            log.info("a replay daemon answers on the bus: using it")
            return None
        replay_path = Path(replay_path)
        replay_path.mkdir(parents=True, exist_ok=True)
        conf = replay_path / "config.toml"
        conf.write_text(dump_toml(ReplaySettings(replay=replay_cfg, bus=bus_cfg)))
        cmd = [sys.executable, "-m", "replay.cli", "serve", "--replay", str(replay_path), "--config", str(conf)]
        child = subprocess.Popen(cmd, env=parent_env())  # it ends with us, even if we are killed (lifeline.py)
        log.info("no replay daemon answered: started one (pid %d) on %s", child.pid, replay_path)
        deadline = time.monotonic() + start_timeout_s
        while not daemon_alive(session, 0.2):
            if child.poll() is not None or time.monotonic() > deadline:
                stop_daemon(child)
                raise ReplayError(f"the replay daemon child for {replay_path} did not come up (exit code "
                                  f"{child.returncode}): run `dslp-replay serve --replay {replay_path}`")
    return child


def stop_daemon(child: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """SIGTERM the child, kill it if it has not exited after `timeout_s`; returns its exit code."""
    if child.poll() is None:
        child.terminate()
        try:
            child.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("replay daemon child %d ignored SIGTERM for %.0f s: killing it", child.pid, timeout_s)
            child.kill()
            child.wait()
    return child.returncode
