"""`dslp-replay serve`: the store's single writer, fed over zenoh (docs/architecture.md, Processes and Contracts).

It subscribes to `dslp/replay/samples/**`, stores what decodes in transactions of up to
`batch_samples`, acks each robot on `dslp/replay/ack/<robot>` with the seqs now in the store,
answers `dslp/replay/stats` and holds the liveliness token `dslp/alive/replay`. A bad message (one
that does not decode, or a sample that breaks a rule of replay/validate.py) is counted by reason,
logged with its sender and dropped; it never fails the batch it arrived in. A sample whose
(robot_id, seq) is stored with other bytes is a conflict: counted, not acked. When the disk is
(nearly) full nothing is stored and nothing acked, so the agents keep their samples spooled until it
frees up.
"""

from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from collections import Counter, defaultdict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import zenoh

from core.errors import CodecError, ReplayError, SampleError
from replay import codec
from replay.config import ReplayConfig
from replay.schema import REPLAY_ACK, REPLAY_ALIVE, REPLAY_SAMPLES, REPLAY_STATS, Ack, key
from replay.store import Encoded, ReplayWriter

log = logging.getLogger(__name__)

_QUEUE = 64  # FIFO slots of the sample subscriber; a full FIFO pushes back on the publishers (docs/libraries.md §1)
_IDLE_S = 0.02  # sleep when nothing arrived (try_recv polling keeps SIGTERM responsive; 5 ms cost 5 % of a core idle)
_PREFIX = key(REPLAY_SAMPLES, robot="")
# a seq this far above its robot's highest stored one is refused: one forged sample of seq 2^63-1 would
# otherwise pin the robot's highest seq there (the robot resumes from its own spool, replay/client.py)
MAX_SEQ_JUMP = 1 << 20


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
        self._max_seq: dict[str, int] = {}  # robot -> highest stored seq, refreshed with the stats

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
        # (the fsync) runs without the GIL, so decoding overlaps with it (the insert rate).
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
        except SampleError as e:  # decodes, makes no sense (replay/validate.py): counted by its reason
            return self._drop(e.reason, sender, str(e))
        except CodecError as e:
            return self._drop("undecodable", sender, str(e))
        if item.robot_id != sender:
            return self._drop("bad_key", sender, f"sample ({item.robot_id!r}, {item.seq}) on the key of {sender!r}")
        highest = self._max_seq.get(item.robot_id, -1)
        if item.seq > highest + MAX_SEQ_JUMP:
            return self._drop("seq_jump", sender, f"seq {item.seq} is over {MAX_SEQ_JUMP} above the robot's "
                                                  f"highest stored seq {highest}")
        return item

    def _drop(self, reason: str, sender: str, detail: str) -> None:
        with self._bad_lock:
            self.bad[reason] += 1
            n = self.bad[reason]
        if n & (n - 1) == 0:  # the 1st, 2nd, 4th, ... of each reason: a flood must not flood the log too
            log.warning("replay: dropped a message from %r (%s): %s; %d of this reason so far", sender, reason,
                        detail, n)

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
            try:
                done = writer.append(batch)
            except SampleError:  # one sample LMDB refuses must not cost the others their acks
                batch, done = self._one_by_one(writer, batch)
        except ReplayError as e:
            if not self.disk_full:
                log.error("replay: storing nothing and acking nothing: %s", e)
            self.disk_full = str(e)
            return
        if self.disk_full:
            log.info("replay: storing again")
            self.disk_full = ""
        seqs: dict[str, list[int]] = defaultdict(list)
        for item, stored in zip(batch, done, strict=True):
            if stored is None:  # another sample holds its key: not acked, so its sender keeps it spooled
                self._drop("conflict", item.robot_id, f"({item.robot_id}, {item.seq}) is stored with other bytes")
            else:  # newly stored, or already there with the same bytes (a re-send)
                seqs[item.robot_id].append(item.seq)
        for robot, robot_seqs in seqs.items():
            ack = Ack(robot, np.array(robot_seqs, np.int64))
            self._session.put(key(REPLAY_ACK, robot=robot), codec.encode(ack))
            self.acked += len(robot_seqs)

    def _one_by_one(self, writer: ReplayWriter, batch: list[Encoded]) -> tuple[list[Encoded], list[bool | None]]:
        """Store each sample in its own transaction; those LMDB refuses are counted and left out."""
        kept, done = [], []
        for item in batch:
            try:
                done.append(writer.append([item])[0])
                kept.append(item)
            except SampleError as e:
                self._drop(e.reason, item.robot_id, str(e))
        return kept, done

    def _refresh_stats(self, writer: ReplayWriter) -> None:
        stats = writer.stats() | {
            "acked": self.acked, "bad_messages": self._bad_counts(), "disk_full": self.disk_full,
            "capacity_samples": self._cfg.capacity_samples, "capacity_gib": self._cfg.capacity_gib,
        }
        self._stats_json = json.dumps(stats)
        # one swap of the whole dict: the receive thread reads it
        self._max_seq = {robot: r["max_seq"] for robot, r in stats["robots"].items()}

    def _bad_counts(self) -> dict[str, int]:
        with self._bad_lock:
            return dict(self.bad)

    def _on_stats(self, query: zenoh.Query) -> None:
        query.reply(REPLAY_STATS, self._stats_json)  # runs on a zenoh thread: only hands over a string
