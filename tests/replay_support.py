"""What the replay tests share: small synthetic samples, a free loopback port, daemon processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from core.config import BusConfig, dump_toml
from replay.config import ReplayConfig, ReplaySettings
from replay.schema import Sample, Trajectory
from tests.support import free_port

ROOT = Path(__file__).resolve().parents[1]


def make_sample(robot_id: str = "r1", seq: int = 0, region: str = "0_0", n: int = 16) -> Sample:
    """A sample whose every array is a function of (robot_id, seq), so contents can be checked exactly."""
    rng = np.random.default_rng([seq, sum(robot_id.encode())])
    traj = Trajectory(7, "car", rng.random((3, 2), dtype=np.float32), np.arange(3, dtype=np.float32),
                      np.zeros(3, np.float32))
    return Sample(
        robot_id=robot_id, seq=seq, stamp_ns=1_000 * seq, region=region, resolution_m=0.2,
        T_world_sample=np.eye(4), present=rng.integers(0, 256, (9, n, n), dtype=np.uint8),
        full=rng.integers(0, 256, (9, n, n), dtype=np.uint8),
        present_count=rng.integers(0, 9, (n, n), dtype=np.uint8),
        full_count=rng.integers(0, 9, (n, n), dtype=np.uint8), static_vehicles=np.zeros((n, n), np.uint8),
        trajectories=(traj,),
    )


def bus_config() -> BusConfig:
    """A private loopback bus for one test, so it never meets a running system."""
    return BusConfig(hub_endpoint=f"tcp/127.0.0.1:{free_port()}")


def start_daemon(store: Path, bus: BusConfig, cfg: ReplayConfig | None = None) -> subprocess.Popen:
    """`dslp-replay serve --replay store` as a child process on the test's bus."""
    conf = store.parent / f"{store.name}.toml"
    conf.write_text(dump_toml(ReplaySettings(replay=cfg or ReplayConfig(), bus=bus)))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "replay.cli", "serve", "--replay", str(store), "--config", str(conf)]
    return subprocess.Popen(cmd, cwd=ROOT, env=env)


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> int:
    """Signal a child and wait for it; returns its exit code."""
    proc.send_signal(sig)
    return proc.wait(timeout=20)


def wait_for(predicate, timeout_s: float = 20.0, what: str = "condition") -> None:
    """Poll `predicate` every 20 ms until it holds; fail the test after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)
