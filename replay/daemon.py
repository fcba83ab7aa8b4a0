"""`dslp-replay serve`: the store's single writer, fed over zenoh (DESIGN.md, Processes and Contracts).

It subscribes to `dslp/replay/samples/**`, stores what decodes in transactions of up to
`batch_samples`, acks each robot on `dslp/replay/ack/<robot>` with the seqs now in the store,
answers `dslp/replay/stats` and holds the liveliness token `dslp/alive/replay`. A bad message is
counted, logged with its sender and dropped. When the disk is (nearly) full nothing is stored and
nothing acked, so the agents keep their samples spooled until it frees up.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import threading
import time
from collections import Counter, defaultdict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import zenoh

from core.errors import CodecError, ReplayError
from replay import codec
from replay.config import ReplayConfig
from replay.schema import REPLAY_ACK, REPLAY_ALIVE, REPLAY_SAMPLES, REPLAY_STATS, Ack, key
from replay.store import Encoded, ReplayWriter

log = logging.getLogger(__name__)

_QUEUE = 64  # FIFO slots of the sample subscriber; a full FIFO pushes back on the publishers (LIBRARIES.md 1)
_IDLE_S = 0.005  # sleep when nothing arrived (try_recv polling keeps SIGTERM responsive)
_ROBOT_ID = re.compile(r"^[A-Za-z0-9_\-]+$")
_PREFIX = key(REPLAY_SAMPLES, robot="")


class ReplayDaemon:
    """Stores the samples that arrive on the bus into the store at `path`."""

    def __init__(self, session: zenoh.Session, path: Path, cfg: ReplayConfig) -> None:
        self._session, self._path, self._cfg = session, Path(path), cfg
        self._max_bytes = int(cfg.max_message_mib * 2**20)
        self.bad: Counter[str] = Counter()  # dropped messages by reason
        self._bad_lock = threading.Lock()  # counted here, copied into the stats on the store thread
        self.acked = 0  # seqs acked since start
        self.disk_full = ""  # why nothing is stored now; "" while all is well
        self._stats_json = "{}"  # what the queryable answers, refreshed after every batch

    def serve(self, stop: threading.Event) -> None:
        """Run until `stop` is set."""
        writer = ReplayWriter(self._path, self._cfg)
        sub = self._session.declare_subscriber(key(REPLAY_SAMPLES, robot="**"),
                                               zenoh.handlers.FifoChannel(_QUEUE))
        qbl = self._session.declare_queryable(REPLAY_STATS, self._on_stats, complete=True)
        self._refresh_stats(writer)
        token = self._session.liveliness().declare_token(REPLAY_ALIVE)  # last: up means ready
        log.info("replay daemon serving %s (%d samples)", self._path, writer.stats()["count"])
        # One batch is stored on the store thread while the next is received and checked here: LMDB's commit
        # (the fsync) runs without the GIL, so decoding overlaps with it (issue 4's insert rate).
        pool = ThreadPoolExecutor(1, thread_name_prefix="replay-store")
        storing: Future | None = None
        try:
            while not stop.is_set():
                arrived = self._drain(sub)
                if not arrived:
                    time.sleep(_IDLE_S)
                    continue
                if storing is not None:
                    storing.result()  # at most one batch in flight; re-raises what failed there
                storing = pool.submit(self._store, writer, [item for item in arrived if item is not None])
            if storing is not None:
                storing.result()
        finally:
            pool.shutdown()
            token.undeclare()
            qbl.undeclare()
            sub.undeclare()
            writer.close()
            log.info("replay daemon stopped; %d acked, %d bad messages", self.acked, sum(self.bad.values()))

    def _drain(self, sub: zenoh.Subscriber) -> list[Encoded | None]:
        """What has arrived, up to one transaction's worth, checked (None for each dropped message)."""
        batch = []
        while len(batch) < self._cfg.batch_samples and (smp := sub.try_recv()) is not None:
            batch.append(self._check(smp))
        return batch

    def _check(self, smp: zenoh.Sample) -> Encoded | None:
        sender = str(smp.key_expr).removeprefix(_PREFIX)
        size = len(smp.payload)
        if size > self._max_bytes:
            return self._drop("oversize", sender, f"{size} bytes, over [replay] max_message_mib")
        try:
            item = Encoded.parse(smp.payload.to_bytes())
        except CodecError as e:
            return self._drop("undecodable", sender, str(e))
        if item.robot_id != sender or not _ROBOT_ID.match(item.robot_id) or not 0 <= item.seq < 2**63:
            return self._drop("bad_key", sender, f"sample ({item.robot_id!r}, {item.seq}) on the key of {sender!r}")
        return item

    def _drop(self, reason: str, sender: str, detail: str) -> None:
        with self._bad_lock:
            self.bad[reason] += 1
        log.warning("replay: dropped a message from %r (%s): %s; %d bad so far", sender, reason, detail,
                    sum(self.bad.values()))

    def _store(self, writer: ReplayWriter, batch: list[Encoded]) -> None:
        """Store and ack a batch (runs on the store thread), then refresh the stats."""
        if batch:
            self._store_and_ack(writer, batch)
        self._refresh_stats(writer)

    def _store_and_ack(self, writer: ReplayWriter, batch: list[Encoded]) -> None:
        free_mib = shutil.disk_usage(self._path).free >> 20
        try:
            if free_mib < self._cfg.min_free_disk_mib:
                raise ReplayError(f"{free_mib} MiB free on the disk of {self._path}, "
                                  "under [replay] min_free_disk_mib")
            writer.append(batch)
        except ReplayError as e:
            if not self.disk_full:
                log.error("replay: storing nothing and acking nothing: %s", e)
            self.disk_full = str(e)
            return
        if self.disk_full:
            log.info("replay: storing again")
            self.disk_full = ""
        seqs: dict[str, list[int]] = defaultdict(list)
        for item in batch:
            seqs[item.robot_id].append(item.seq)
        for robot, robot_seqs in seqs.items():
            ack = Ack(robot, np.array(robot_seqs, np.int64))
            self._session.put(key(REPLAY_ACK, robot=robot), codec.encode(ack))
            self.acked += len(robot_seqs)

    def _refresh_stats(self, writer: ReplayWriter) -> None:
        stats = writer.stats() | {
            "acked": self.acked, "bad_messages": self._bad_counts(), "disk_full": self.disk_full,
            "capacity_samples": self._cfg.capacity_samples, "capacity_gib": self._cfg.capacity_gib,
        }
        self._stats_json = json.dumps(stats)

    def _bad_counts(self) -> dict[str, int]:
        with self._bad_lock:
            return dict(self.bad)

    def _on_stats(self, query: zenoh.Query) -> None:
        query.reply(REPLAY_STATS, self._stats_json)  # runs on a zenoh thread: only hands over a string
