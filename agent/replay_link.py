"""The agent's link to the replay buffer: a daemon (its own child when none answers) and the client.

docs/architecture.md, Processes: the agent starts a replay daemon child process when none answers on zenoh, so
`dslp-agent run` alone works, and a fleet points many agents at one daemon.
"""

from __future__ import annotations

import logging
import subprocess
import time
from pathlib import Path

import zenoh

from agent.records import ReplayOutcome, ReplayState
from core.config import BusConfig
from replay.client import ReplayClient
from replay.config import ReplayConfig
from replay.launcher import ensure_daemon, stop_daemon

log = logging.getLogger(__name__)


class ReplayLink:
    """Owns the bus session, the replay client and, when it started one, the daemon child."""

    def __init__(self, session: zenoh.Session, bus: BusConfig, replay: ReplayConfig, robot_id: str,
                 run_dir: Path) -> None:
        store = Path(replay.path) if replay.path else run_dir / "replay"
        self.child: subprocess.Popen | None = ensure_daemon(bus, store, replay)
        spool = Path(replay.spool_path) if replay.spool_path else run_dir / "replay_spool.lmdb"
        self.client = ReplayClient(session, robot_id, spool, replay)
        self.first_seq = self.client.resume_seq()
        # where the store lies, when this process can know: its own daemon's, or the configured path
        self.store_path = store if self.child is not None or replay.path else None

    def put(self, sample) -> None:
        """The sample builder's sink: publish, spool until acked (returns at once)."""
        self.client.send(sample)

    def state(self) -> ReplayState:
        """The daemon as the client sees it, and the samples waiting for an ack (for the status)."""
        return ReplayState(self.client.daemon_up, self.client.pending, self.client.acked, self.client.resent,
                           self.child.pid if self.child is not None else None)

    def close(self, drain_s: float = 10.0) -> ReplayOutcome:
        """Wait up to `drain_s` for pending acks, close the client, stop our daemon; returns counters."""
        deadline = time.monotonic() + drain_s
        while self.client.pending and time.monotonic() < deadline:
            time.sleep(0.05)
        stats = ReplayOutcome(self.client.pending, self.client.dropped, self.client.errors)
        self.client.close()
        if self.child is not None:
            stop_daemon(self.child)
        return stats
