"""kiss-icp in a child process, fed as frames arrive, so registration overlaps the rest of the front end.

kiss-icp holds the GIL for the whole 30-40 ms of a registration (a Python thread beside it stops),
so in the agent's process odometry and everything after it (pose graph, tracker, BEV, samples, and
the inference and replay threads) ran one after the other: about 80 ms of a 100 ms frame, and
realtime drives dropped 10-25 % of their sweeps (issue 3). Here a feeder thread takes each frame
from the source the moment it exists and sends its sweep to `_serve`; the frame loop receives the
frame with its `OdometryStep` once registered, while it was busy with the frame before. The steps
are exactly those of `Odometry.register` in order, so a run's poses do not change.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from agent.slam.odometry import Odometry, OdometryConfig, OdometryStep
from core.errors import SensorError
from core.lifeline import exit_with_parent, leave_group_signals_to_parent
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
        ctx = mp.get_context("spawn")
        self._in: mp.Queue = ctx.Queue()
        self._out: mp.Queue = ctx.Queue()
        self._proc = ctx.Process(target=_serve, args=(cfg.model_dump(), self._in, self._out),
                                 name="dslp-odometry", daemon=True)
        self._proc.start()
        self._frames: queue.Queue = queue.Queue(maxsize=depth)  # sent, not yet handed to the frame loop
        self._is_last = is_last
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._feed, args=(frames,), name="dslp-odometry-feed", daemon=True)
        self._get(-1)  # the child is up (kiss-icp imported) before the first frame is asked for

    def __iter__(self) -> Iterator[Registered]:
        # feeding starts with the frame loop: the simulator's realtime clock starts at its first frame
        self._thread.start()
        while (frame := self._frames.get()) is not _END:
            yield Registered(frame, *self._result(frame.seq))
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        """Stop feeding, then the child (a registration in progress is finished first)."""
        self._stop.set()
        while self._thread.ident is not None and self._thread.is_alive():
            try:
                self._frames.get(timeout=0.1)  # unblock a feeder waiting for room
            except queue.Empty:
                pass
        if self._proc.is_alive():
            self._in.put(None)
            deadline = time.monotonic() + 5.0
            while self._proc.is_alive() and time.monotonic() < deadline:
                try:  # unread steps: the child's queue must flush before it can exit
                    self._out.get(timeout=0.1)
                except queue.Empty:
                    pass
            if self._proc.is_alive():
                self._proc.kill()  # it ignores SIGTERM (core/lifeline.py leave_group_signals_to_parent)
            self._proc.join()
        self._in.cancel_join_thread()  # sweeps the child never read must not hold up the agent's exit

    def _feed(self, frames: Iterable[Frame]) -> None:
        try:
            for frame in frames:
                s = frame.sweep
                self._in.put(_Sweep(frame.seq, frame.stamp_ns, frame.T_base_lidar, s.points, s.point_time_s))
                while not self._stop.is_set():
                    try:
                        self._frames.put(frame, timeout=0.1)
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

    def _result(self, seq: int) -> tuple[OdometryStep | SensorError, float]:
        kind, payload, cpu_ms = self._get(seq)
        return (SensorError(payload) if kind == "skip" else payload), cpu_ms

    def _get(self, seq: int) -> tuple[str, object, float]:
        """The child's next answer, which must be for frame `seq` (-1: the start-up "ready")."""
        while True:
            try:
                kind, got, payload, cpu_ms = self._out.get(timeout=1.0)
                break
            except queue.Empty:
                if not self._proc.is_alive():
                    raise RuntimeError(f"the odometry process exited (code {self._proc.exitcode})") from None
        if kind == "error":
            raise RuntimeError(f"odometry process failed on frame {got}:\n{payload}")
        if got != seq:
            raise RuntimeError(f"odometry process answered frame {got} for frame {seq}")
        return kind, payload, cpu_ms

def _serve(cfg_dict: dict, inbox: mp.Queue, outbox: mp.Queue) -> None:
    """Child: register each sweep in order; answer (kind, seq, step | message, cpu ms)."""
    exit_with_parent(mp.parent_process().pid)  # blocked on the inbox, it would outlive an agent killed outright
    leave_group_signals_to_parent()  # the agent stops us
    odometry = Odometry(OdometryConfig(**cfg_dict))
    outbox.put(("ready", -1, None, 0.0))
    while (s := inbox.get()) is not None:
        t0 = time.thread_time()
        try:
            out = ("ok", s.seq, odometry.register_sweep(s.seq, s.stamp_ns, s.T_base_lidar, s.points, s.point_time_s))
        except SensorError as e:
            out = ("skip", s.seq, str(e))
        except Exception:
            out = ("error", s.seq, traceback.format_exc())
        outbox.put((*out, 1e3 * (time.thread_time() - t0)))
        if out[0] == "error":
            return
