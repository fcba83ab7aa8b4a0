"""kiss-icp in a child process, fed as frames arrive, so registration overlaps the rest of the front end.

kiss-icp holds the GIL for the whole of a registration (a Python thread beside it stops),
so in the agent's process odometry and everything after it (pose graph, tracker, BEV, samples, and
the inference and replay threads) ran one after the other, filling most of each frame's period, and
realtime drives dropped sweeps. Here a feeder thread takes each frame
from the source the moment it exists and sends its sweep to the child (core/worker.py); the frame loop receives the
frame with its `OdometryStep` once registered, while it was busy with the frame before. The steps
are exactly those of `Odometry.register` in order, so a run's poses do not change.

A child that dies is started again (core/worker.py `restart`): the frames sent to it and not answered are
skipped (counted like sparse sweeps), and the new kiss-icp starts a new odometry frame and local map, a
pose jump (agent/slam/continuity.py) that the first step after the restart reports as a failed
registration, so the run splits there.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from agent.slam.odometry import Odometry, OdometryConfig, OdometryHealth, OdometryStep
from core.errors import SensorError, WorkerError
from core.worker import Child, Worker
from replay.schema import Frame

log = logging.getLogger(__name__)

_END = object()


@dataclass(frozen=True, slots=True)
class _Sweep:
    """What registration needs of a frame (the rest of the frame stays in the agent)."""

    seq: int
    stamp_ns: int
    T_base_lidar: np.ndarray  # (4, 4)
    points: np.ndarray  # (N, 3) lidar frame
    point_time_s: np.ndarray  # (N,)


@dataclass(frozen=True, slots=True)
class Registered:
    """One frame and its odometry: the step, or the SensorError that skips the frame."""

    frame: Frame
    odometry: OdometryStep | SensorError
    cpu_ms: float  # the child's CPU time for this registration


class OdometryProcess:
    """Verb: iterate `Registered` frames of `frames`, in order; `close` stops the feeder and the child."""

    def __init__(self, cfg: OdometryConfig, frames: Iterable[Frame], depth: int = 3,
                 is_last: Callable[[Frame], bool] = lambda frame: False) -> None:
        """`depth`: frames sent ahead of the frame loop at most; `is_last(frame)` ends feeding after that frame."""
        self._worker = Worker("dslp-odometry", _serve, cfg.model_dump())  # two queues: sends return at once
        self._frames: queue.Queue = queue.Queue(maxsize=depth)  # (frame, child it was sent to), not yet handed on
        self._child = 0  # counts the children: a frame sent to one that died gets no answer
        self._fresh = False  # a new child's first step is still to come: it reports the pose jump
        self._lock = threading.Lock()  # a send and a restart do not interleave
        self._is_last = is_last
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._feed, args=(frames,), name="dslp-odometry-feed", daemon=True)
        self._get(-1)  # the child is up (kiss-icp imported) before the first frame is asked for

    def __iter__(self) -> Iterator[Registered]:
        # feeding starts with the frame loop: the simulator's realtime clock starts at its first frame
        self._thread.start()
        while (item := self._frames.get()) is not _END:
            frame, child = item
            yield Registered(frame, *self._result(frame.seq, child))
        if self._error is not None:
            raise self._error

    @property
    def restarts(self) -> int:
        """Children started in place of one that died."""
        return self._worker.restarts

    def close(self) -> None:
        """Stop feeding, then the child (a registration in progress is finished first)."""
        self._stop.set()
        while self._thread.ident is not None and self._thread.is_alive():
            try:
                self._frames.get(timeout=0.1)  # unblock a feeder waiting for room
            except queue.Empty:
                pass
        self._worker.stop(timeout_s=5.0)  # steps nobody asked for are dropped

    def _feed(self, frames: Iterable[Frame]) -> None:
        try:
            for frame in frames:
                s = frame.sweep
                with self._lock:
                    self._worker.send(_Sweep(frame.seq, frame.stamp_ns, frame.T_base_lidar, s.points, s.point_time_s))
                    child = self._child
                while not self._stop.is_set():
                    try:
                        self._frames.put((frame, child), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set() or self._is_last(frame):
                    return
        except Exception as e:  # handed to the frame loop, which raises it
            self._error = e
        finally:
            if not self._stop.is_set():
                self._frames.put(_END)

    def _result(self, seq: int, child: int) -> tuple[OdometryStep | SensorError, float]:
        if child != self._child:
            return SensorError(f"frame {seq} was sent to the odometry process that died"), 0.0
        try:
            answer = self._worker.recv()
        except WorkerError as e:  # it died, or an error other than a sparse sweep ended it
            self._restart(str(e).splitlines()[0])
            return SensorError(f"frame {seq} was lost with the odometry process that died"), 0.0
        kind, payload, cpu_ms = self._check(answer, seq)
        if kind == "skip":
            return SensorError(payload), cpu_ms
        if self._fresh:
            self._fresh = False
            payload = replace(payload, health=replace(payload.health or OdometryHealth(1.0, 0.0, 0.0),
                                                      failed="the odometry process restarted: a new odometry frame"))
        return payload, cpu_ms

    def _restart(self, why: str) -> None:
        """A new child in place of the dead one (WorkerError once too many died); the frames in flight are lost."""
        with self._lock:
            self._worker.restart(why)
            self._child += 1
            self._get(-1)  # its "ready": kiss-icp imported
        self._fresh = True

    def _get(self, seq: int) -> tuple[str, object, float]:
        """The child's next answer, which must be for frame `seq` (-1: the start-up "ready"); its failure raises."""
        return self._check(self._worker.recv(), seq)

    @staticmethod
    def _check(answer: tuple, seq: int) -> tuple[str, object, float]:
        kind, got, payload, cpu_ms = answer
        if got != seq:
            raise WorkerError(f"the odometry process answered frame {got} for frame {seq}")
        return kind, payload, cpu_ms


def _serve(child: Child, cfg_dict: dict) -> None:
    """Child: register each sweep in order; answer (kind, seq, step | message, cpu ms)."""
    odometry = Odometry(OdometryConfig(**cfg_dict))
    child.send(("ready", -1, None, 0.0))
    child.serve(lambda s: _register(odometry, s))


def _register(odometry: Odometry, s: _Sweep) -> tuple[str, int, OdometryStep | str, float]:
    """One sweep's answer: its step, or the SensorError's message that skips the frame (any other error ends us)."""
    t0 = time.thread_time()
    try:
        out = ("ok", s.seq, odometry.register_sweep(s.seq, s.stamp_ns, s.T_base_lidar, s.points, s.point_time_s))
    except SensorError as e:
        out = ("skip", s.seq, str(e))
    return (*out, 1e3 * (time.thread_time() - t0))
