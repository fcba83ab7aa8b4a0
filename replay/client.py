"""The agent's side of the replay daemon: send samples, spool them until acked, re-send what is missing.

`send` publishes at once and never blocks on the daemon (congestion control DROP: a lost message
is re-sent) nor on the disk. A worker thread writes sent samples to the spool (one fsync per batch),
applies acks, watches the daemon's liveliness token and re-sends pending samples when the daemon
(re)appears or a sample stays unacked for `resend_after_s`. The daemon stores each
(robot_id, seq) once, so re-sending is always safe. The outbox holds at most `spool_max_samples`;
a spool that cannot be written (its disk full) keeps that many in memory and retries, dropping the
oldest with a count: the worker logs and counts every error and carries on, it never dies.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from pathlib import Path

import lmdb
import numpy as np
import zenoh

from core.errors import CodecError, DslpError, ReplayError
from replay import codec
from replay.config import ReplayConfig
from replay.schema import REPLAY_ACK, REPLAY_ALIVE, REPLAY_SAMPLES, REPLAY_STATS, Ack, Sample, key
from replay.spool import Spool

log = logging.getLogger(__name__)

_TICK_S = 0.05  # worker period
_RESEND_PER_TICK = 16  # re-sends per tick, so a reconnect does not flood the bus
_ERROR_LOG_EVERY_S = 10.0  # the worker's caught errors are all counted, and logged at most once in this long


class ReplayClient:
    """Delivers one robot's samples to the replay daemon, exactly once in the store."""

    def __init__(self, session: zenoh.Session, robot_id: str, spool_path: Path, cfg: ReplayConfig) -> None:
        self.robot_id = robot_id
        self._session = session
        self._resend_after_s = cfg.resend_after_s
        self._spool = Spool(spool_path, cfg.spool_max_samples, int(cfg.max_message_mib * 2**20))
        self._pub = session.declare_publisher(key(REPLAY_SAMPLES, robot=robot_id),
                                              encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
                                              congestion_control=zenoh.CongestionControl.DROP)
        self._acks = session.declare_subscriber(key(REPLAY_ACK, robot=robot_id))
        self._alive = session.liveliness().declare_subscriber(REPLAY_ALIVE, history=True)
        self._outbox: queue.Queue[Sample] = queue.Queue(cfg.spool_max_samples)  # sent, not yet published
        self._max_unspooled = cfg.spool_max_samples
        self._unwritten: list[tuple[int, bytes]] = []  # published, not yet in the spool (it could not be written)
        self._lock = threading.Lock()  # the spool, _sent_s and _unspooled are shared with the worker
        # sent and not yet in the spool: counted apart from the outbox, since a sample the worker has
        # taken out and is still encoding is in neither (`pending` read 0 there before any ack)
        self._unspooled = 0
        self._sent_s: dict[int, float] = {}  # seq -> monotonic time it was last published
        self.daemon_up = False
        self.acked = 0  # samples acked by the daemon
        self.resent = 0  # re-sends
        self.lost = 0  # samples given up before the spool held them (outbox full, unwritable spool, unencodable)
        self.errors = 0  # errors the worker caught and carried on after
        self._error_logged_s = -_ERROR_LOG_EVERY_S
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, name="replay-client", daemon=True)
        self._worker.start()

    @property
    def pending(self) -> int:
        """Samples sent and not yet acked."""
        with self._lock:
            return len(self._spool) + self._unspooled

    @property
    def dropped(self) -> int:
        """Unacked samples given up: the spool was full, or they never reached it."""
        return self._spool.dropped + self.lost

    def send(self, sample: Sample) -> None:
        """Hand over a finalised sample; the worker publishes it and spools it until acked. Returns at once."""
        if sample.robot_id != self.robot_id:
            raise ReplayError(f"a sample of {sample.robot_id!r} sent through the client of {self.robot_id!r}")
        with self._lock:
            self._unspooled += 1
        try:
            self._outbox.put_nowait(sample)  # encoded and published by the worker: a 512 px sample is ~3 MB
        except queue.Full:  # the worker is behind by a whole spool: give this one up rather than grow
            self._give_up(1, f"outbox full ({self._outbox.maxsize} samples): sample {sample.seq} dropped")

    def resume_seq(self, timeout_s: float = 2.0) -> int:
        """The first seq this robot may use: above the highest its spool ever held, from the robot's own record.

        Only a new spool asks the daemon for the robot's highest stored seq (waiting up to `timeout_s`), which
        bounds how far above it stores a seq (replay/daemon.py `MAX_SEQ_JUMP`); without a daemon it is 0.
        """
        with self._lock:
            own = self._spool.highest()
        if own is not None:
            return own + 1
        deadline = time.monotonic() + timeout_s
        while not self.daemon_up and time.monotonic() < deadline:
            time.sleep(_TICK_S)
        highest = -1
        if not self.daemon_up:
            log.warning("no replay daemon within %.1f s: seq resumes after the spool", timeout_s)
            return highest + 1
        for reply in self._session.get(REPLAY_STATS, timeout=timeout_s):
            if reply.ok is not None:
                robot = json.loads(reply.ok.payload.to_string())["robots"].get(self.robot_id)
                highest = max(highest, int(robot["max_seq"]) if robot else -1)
        return highest + 1

    def close(self) -> None:
        """Stop the worker; pending samples stay in the spool for the next run."""
        self._stop.set()
        self._worker.join()
        for entity in (self._alive, self._acks, self._pub):
            entity.undeclare()
        self._spool.close()

    def _publish(self, seq: int, blob: bytes) -> None:
        self._pub.put(blob)
        self._sent_s[seq] = time.monotonic()

    def _run(self) -> None:
        while not self._stop.wait(_TICK_S):
            for step in self._steps():
                self._guarded(step)
        self._guarded(self._spool_outbox)  # closing: everything sent is in the spool (or counted as lost)

    def _steps(self) -> tuple:
        due = (self._resend_due,) if self.daemon_up else ()
        return (self._spool_outbox, self._take_acks, self._watch_daemon, *due)

    def _guarded(self, step) -> None:
        """Run one step of the worker; an error is logged and counted, and the worker carries on."""
        try:
            step()
        except (DslpError, lmdb.Error, zenoh.ZError, OSError, ValueError) as e:
            if self._session.is_closed():  # nothing more can be sent or acked: end, the spool keeps the rest
                log.warning("replay client: the bus session closed under it; the worker stops")
                self._stop.set()
                return
            self.errors += 1
            now = time.monotonic()
            if now - self._error_logged_s >= _ERROR_LOG_EVERY_S:  # a full disk fails every tick: one line per period
                self._error_logged_s = now
                log.error("replay client: %s failed (%s: %s); %d errors so far, carrying on", step.__name__,
                          type(e).__name__, e, self.errors)

    def _spool_outbox(self) -> None:
        batch = []
        while True:
            try:
                sample = self._outbox.get_nowait()
            except queue.Empty:
                break
            try:
                blob = codec.encode(sample)
            except CodecError as e:
                self._give_up(1, f"sample {sample.seq} does not encode: {e}")
                continue
            self._pub.put(blob)
            batch.append((sample.seq, blob))
        batch = self._unwritten + batch
        if not batch:
            return
        with self._lock:
            now = time.monotonic()
            self._sent_s.update((seq, now) for seq, _ in batch)
            try:
                self._spool.add(batch)
            except ReplayError:
                over = max(len(batch) - self._max_unspooled, 0)  # kept in memory, at most a spool's worth
                self._unwritten = batch[over:]
                if over:
                    self._give_up(over, f"spool unwritable: {over} unspooled sample(s) dropped", locked=True)
                raise
            self._unwritten = []
            self._unspooled -= len(batch)

    def _give_up(self, n: int, why: str, *, locked: bool = False) -> None:
        if locked:
            self._unspooled -= n
        else:
            with self._lock:
                self._unspooled -= n
        self.lost += n
        log.warning("replay client: %s; %d lost so far", why, self.lost)

    def _take_acks(self) -> None:
        while (smp := self._acks.try_recv()) is not None:
            try:
                ack = codec.decode(smp.payload.to_bytes(), Ack)
            except CodecError as e:
                log.warning("replay client: bad ack on %s dropped: %s", smp.key_expr, e)
                continue
            seqs = [int(s) for s in np.asarray(ack.seqs) if s >= 0]  # a forged negative seq has no spool key
            with self._lock:
                self.acked += self._spool.remove(seqs)
                for s in seqs:
                    self._sent_s.pop(s, None)

    def _watch_daemon(self) -> None:
        while (smp := self._alive.try_recv()) is not None:
            self.daemon_up = smp.kind == zenoh.SampleKind.PUT
            log.info("replay daemon %s", "is up" if self.daemon_up else "went away")
            if self.daemon_up:
                with self._lock:
                    self._sent_s.clear()  # a (re)started daemon: everything pending is due now

    def _resend_due(self) -> None:
        now = time.monotonic()
        with self._lock:
            due = [s for s in self._spool.pending()
                   if now - self._sent_s.get(s, -np.inf) >= self._resend_after_s]
            for seq in due[:_RESEND_PER_TICK]:
                blob = self._spool.get(seq)
                if blob is not None:
                    self._publish(seq, blob)
                    self.resent += 1
