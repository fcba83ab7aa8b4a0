"""The simulated world in its own process, so the simulator and the SLAM front end use one core each.

In one process the GIL serialised much of the two (issue 3: two thirds of the frames dropped in
realtime pacing on 2 cores). The child builds the `SimSource` and sends each frame codec-encoded
through a bounded queue. Lockstep: the child waits for room, so the frames are the same as in one
process. Realtime: the child waits for room only until a frame's handover deadline (its due time
plus `driver_buffer_s`); a frame the agent could not take by then is counted as dropped, as are
the slots the simulator skipped because it was that far behind its clock. An error in
the child is raised in the agent with its message; `close` stops the child and waits for it.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import queue
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from agent.sources.sim.config import SimConfig
from agent.sources.sim.network import RoadNetwork
from agent.sources.sim.source import SimSource, SimStats
from agent.sources.sim.worlds import World
from core import errors
from core.lifeline import exit_with_parent, leave_group_signals_to_parent
from replay.codec import decode, encode
from replay.schema import Frame

log = logging.getLogger(__name__)

# frames in flight. Realtime: a few ready frames absorb the agent's short stalls (a closure, a node
# written to disk) that would otherwise cost consecutive sweeps, and the odometry with them (issue 3)
DEPTH = 5
POLL_S = 0.1  # how often a blocked side looks at the stop flag and the other side's health


@dataclass(frozen=True, slots=True)
class SimInfo:
    """What the agent needs of the simulated world besides its frames."""

    world: World
    net: RoadNetwork
    T_world_net: np.ndarray  # (4, 4) float64, the SUMO network into the run's world frame
    ego_loop_m: float
    buildings: int


def reached(stamp_ns: int, duration_s: float | None) -> bool:
    """Whether a frame at stamp_ns is the last of a run of duration_s seconds of sensor time."""
    return duration_s is not None and stamp_ns * 1e-9 >= duration_s - 1e-9


class SimProcess:
    """Verbs: iterate the frames, `close`. `info` and `stats` mirror the child's `SimSource`."""

    def __init__(self, cfg: SimConfig, cache_dir: Path, gt_dir: Path | None = None,
                 duration_s: float | None = None) -> None:
        """Start the child and wait until its world is built (raises the child's error if that fails)."""
        ctx = mp.get_context("spawn")
        self._queue: mp.Queue = ctx.Queue(maxsize=DEPTH)
        self._go, self._stop = ctx.Event(), ctx.Event()
        self._proc = ctx.Process(target=_serve, name="dslp-sim", daemon=True,
                                 args=(cfg.model_dump(), cache_dir, gt_dir, duration_s, self._queue, self._go,
                                       self._stop))
        self._proc.start()
        self.stats = SimStats()
        self._ended = False
        try:
            kind, *payload = self._get()
        except errors.DslpError:
            self.close()
            raise
        self.info: SimInfo = payload[0]  # the child sends "ready" first, or an error

    def __iter__(self) -> Iterator[Frame]:
        self._go.set()  # the realtime clock starts now, not while the agent was still starting up
        while not self._ended:
            kind, *payload = self._get()
            if kind == "end":
                self.stats, self._ended = payload[0], True
                return
            blob, self.stats = payload
            yield decode(blob, expect=Frame)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the child (a frame in progress is finished first) and wait for it to exit."""
        self._stop.set()
        self._go.set()
        deadline = _deadline(timeout_s)
        while self._proc.is_alive() and _now() < deadline:
            try:  # keep the queue moving: the child's feeder thread must flush before it can exit
                kind, *payload = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                continue
            if kind in ("end", "frame"):
                self.stats = payload[-1]
        if self._proc.is_alive():
            log.warning("simulator process did not stop within %.0f s; terminating it", timeout_s)
            self._proc.kill()  # it ignores SIGTERM (core/lifeline.py leave_group_signals_to_parent)
        self._proc.join()

    def _get(self) -> tuple:
        """The next message; the child's error re-raised here, or a SensorError if it died silently."""
        while True:
            try:
                msg = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise errors.SensorError(f"the simulator process exited (code {self._proc.exitcode}) "
                                             "without a frame or an error; see its log above") from None
                continue
            if msg[0] == "error":
                _, name, message, tb = msg
                log.error("simulator process failed:\n%s", tb)
                cls = getattr(errors, name, None)
                if isinstance(cls, type) and issubclass(cls, errors.DslpError):
                    raise cls(message)
                raise errors.SensorError(f"simulator process: {name}: {message}")
            return msg


def _serve(cfg_dict: dict, cache_dir: Path, gt_dir: Path | None, duration_s: float | None, out: mp.Queue,
           go, stop) -> None:
    """Child: build the world, wait for the agent, then send frames until the run's end or `stop`."""
    leave_group_signals_to_parent()  # the agent stops us
    exit_with_parent(mp.parent_process().pid)  # an agent killed outright (SIGKILL) must not leave us running
    source = None
    try:
        cfg = SimConfig(**cfg_dict)
        source = SimSource(cfg, cache_dir, gt_dir)
        out.put(("ready", SimInfo(source.world, source.net, source.T_world_net, source.ego_loop_m,
                                  source.scene.building_count)))
        while not go.wait(POLL_S):
            if stop.is_set():
                return
        late = 0  # rendered, but the agent's queue stayed full until the frame's handover deadline
        for frame in source:
            if stop.is_set():
                break
            stats = replace(source.stats, frames=source.stats.frames - late, dropped=source.stats.dropped + late,
                            late=late, timing_ms=dict(source.stats.timing_ms))
            # lockstep waits for room however long; realtime until the driver buffer would overflow
            until = source.handover_deadline if cfg.pace == "realtime" else math.inf
            if not _put(out, ("frame", encode(frame), stats), stop, until):
                if stop.is_set():
                    break
                late += 1
            if reached(frame.stamp_ns, duration_s):
                break
        s = source.stats
        # waits for room however long the agent takes: in realtime the last frame may have been dropped, so
        # "end" is what ends the agent's loop (a 5 s limit here ended a loaded 20-minute run with an error)
        _put(out, ("end", replace(s, frames=s.frames - late, dropped=s.dropped + late, late=late)), stop)
    except Exception as e:  # sent to the agent, which raises it in its frame loop
        out.put(("error", type(e).__name__, str(e), traceback.format_exc()))
    finally:
        if source is not None:
            source.close()


def _put(out: mp.Queue, msg: tuple, stop, until: float = math.inf) -> bool:
    """Blocking put that gives up when `stop` is set (the agent closing; a dead agent ends us by lifeline)
    or at monotonic time `until`."""
    while not stop.is_set():
        wait = min(POLL_S, until - time.monotonic())
        if wait <= 0:
            return False
        try:
            out.put(msg, timeout=wait)
            return True
        except queue.Full:
            continue
    return False


def _now() -> float:
    return time.monotonic()


def _deadline(seconds: float) -> float:
    return _now() + seconds
