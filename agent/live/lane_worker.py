"""The local lane-graph fit and the global lane map, in the agent's process or in a child process.

Both are numpy-heavy Python that holds the GIL for most of the time they take per inference
(longer on an untrained net's field). In the agent's process they starved the frame loop: a realtime
drive dropped frames and its odometry lost a turn. The live agent therefore
runs them in `LaneWorker`, a child (core/worker.py, on a pipe) that owns the fitter and the lane map; the
inference thread sends it each field and waits on the pipe without the GIL. The child runs just below the
frame loop's priority (`[agent.inference] lanes_nice`) and far above the learner's (docs/architecture.md,
Priorities), so under load inference falls behind and skips frames (counted) instead of the frame loop
dropping sweeps, and training yields to both. A call that fails in the child is answered with the error,
raised in the parent as a WorkerError, and the child serves on (the inference thread skips that
frame and counts it). The child answers a field with its local graph first and fuses the field into the
lane map after the answer, refitting one tile at a time and yielding to the next field when one waits:
a lane-map update never adds to the frame -> lane graph lag, and the map it changed goes out with the
next answer. A child that dies (killed, out of memory) is started again (core/worker.py `restart`, at most
`MAX_RESTARTS` a run): the call in flight fails like a field that could not be fitted (skipped, counted by the
inference thread), and the lane map starts empty in the new child, the lanes fused before are gone from it
(its evidence lives in the child alone; docs/reliability.md). `LocalLanes` is the same contract in process,
for tests and tools.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.lanes.config import LanesSection
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.graph import LaneGraph
from agent.lanes.lane_map import MapLane
from agent.lanes.raster import Grid
from agent.lanes.segments import SegmentedLaneMap
from core.errors import DslpError, WorkerError
from core.worker import Child, Worker

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Field:
    """One DSLP field and where it lies, as the inference thread hands it over."""

    slp: np.ndarray  # (N, N) float32 probability, sample frame
    dp: np.ndarray  # (M, N, N) float32 pmf over direction bins
    feasible: np.ndarray  # (N, N) bool, F of docs/method.md §9
    observed: np.ndarray  # (N, N) bool, cells that count as observed in the lane map's weights
    T_world_base: np.ndarray  # (4, 4) float64, the sample frame in the world
    anchor: int  # pose-graph node the field hangs from
    T_world_anchor: np.ndarray | None  # (4, 4) that node's pose when the frame was offered
    model_version: str
    segment: int = 0  # the run's segment between pose jumps: the field fuses only into that segment's map


@dataclass(frozen=True, slots=True)
class Fitted:
    """What one field gave: its local graph and, when the map was refitted and changed, the whole map."""

    graph: LaneGraph  # sample frame
    lane_map: tuple[MapLane, ...] | None
    fit_ms: float  # CPU of the local fit
    map_ms: float  # CPU of fusing the field and refitting the map (in the child: the previous field's)
    map_error: str | None = None  # in the child: why fusing the previous field failed (the map carries on)


@dataclass(frozen=True, slots=True)
class CallFailed:
    """The child's answer to a call that raised: what it raised, the child still serving."""

    error: str


class LocalLanes:
    """Verbs: `fit` a field (and fuse it into the map), `reanchor`, `final_map`; in this process."""

    def __init__(self, cfg: LanesSection, grid: Grid, max_refits: int) -> None:
        self.grid = grid
        self._fitter = LaneGraphFitter(cfg.graph, grid)
        self._map = SegmentedLaneMap(cfg.map, self._fitter)
        self._max_refits = max_refits

    def fit(self, field: Field, update_map: bool) -> Fitted:
        """The field's graph; the field fused into the map, which is refitted (boundedly) when `update_map`."""
        t0 = time.thread_time()
        graph = self.graph(field)
        t1 = time.thread_time()
        changed = self.fuse(field, update_map)
        return Fitted(graph, changed, 1e3 * (t1 - t0), 1e3 * (time.thread_time() - t1))

    def graph(self, field: Field) -> LaneGraph:
        """The field's local lane graph (docs/method.md §9); ValueError for a field the map could not take."""
        for name, T in (("T_world_base", field.T_world_base), ("T_world_anchor", field.T_world_anchor)):
            if T is not None and (np.shape(T) != (4, 4) or not np.isfinite(T).all()):
                raise ValueError(f"the field's {name} is no finite 4x4 transform (shape {np.shape(T)})")
        return self._fitter.fit(field.slp, field.dp, field.feasible)

    def fuse(self, field: Field, update_map: bool, yield_to: Callable[[], bool] = lambda: False
             ) -> tuple[MapLane, ...] | None:
        """Fuse the field into the map; when `update_map`, refit up to `max_refits` tiles, one at a time,
        stopping early once `yield_to()` is true (the rest wait for the next update). The map if it changed."""
        self._map.accumulate(field.segment, field.slp, field.dp, field.feasible, field.T_world_base,
                             observed=field.observed, anchor=field.anchor, T_world_anchor=field.T_world_anchor,
                             model_version=field.model_version)
        changed = False
        for _ in range(self._max_refits if update_map else 0):
            if yield_to():
                break
            changed |= self._map.update(1)
        return self._map.lanes() if changed else None

    def reanchor(self, T_world_node: dict[int, np.ndarray]) -> None:
        """A loop closure moved these nodes: the map's evidence and lanes follow."""
        self._map.reanchor(T_world_node)

    def final_map(self) -> tuple[MapLane, ...]:
        """Refit everything that changed since the last update; the whole map."""
        self._map.update()
        return self._map.lanes()


class LaneWorker:
    """`LocalLanes` in a child process at a lower priority; the same verbs, each a round trip on a pipe, and `close`."""

    def __init__(self, cfg: LanesSection, grid: Grid, max_refits: int, nice: int) -> None:
        self.grid = grid
        self.map_failures = 0  # fields the child could not fuse into the lane map (logged there and here)
        self._worker = Worker("dslp-lanes", _serve, cfg.model_dump(), grid, max_refits, nice=nice, pipe=True)
        try:
            self._worker.recv()  # "ready", or the child's start-up error (a bad [agent.lanes] value) raised here
        except DslpError:
            self.close()
            raise

    @property
    def restarts(self) -> int:
        """Children started in place of one that died."""
        return self._worker.restarts

    def fit(self, field: Field, update_map: bool) -> Fitted:
        """The field's graph now; the map the previous field changed, if any (this one is fused after)."""
        fitted = self._call("fit", field, update_map)
        if fitted.map_error is not None:
            self.map_failures += 1
            log.warning("dslp-lanes: fusing a field into the lane map failed (%s); %d so far, the map carries on",
                        fitted.map_error, self.map_failures)
        return fitted

    def reanchor(self, T_world_node: dict[int, np.ndarray]) -> None:
        self._call("reanchor", T_world_node)

    def final_map(self) -> tuple[MapLane, ...]:
        return self._call("final_map")

    def close(self, timeout_s: float = 10.0) -> None:
        """Ask the child to exit and wait; kill it if it does not."""
        self._worker.stop(timeout_s)

    def _call(self, verb: str, *args):
        """One round trip; the child's error raised here (in the inference thread, which skips the frame).
        A child gone meanwhile is restarted with an empty lane map: a field in flight is lost (the call
        fails), any other call is made again on the new child."""
        try:
            reply = self._round_trip(verb, args)
        except WorkerError as e:  # it died, or an error that is no field's fault ended it: a new child serves on
            self._worker.restart(str(e).splitlines()[0])  # WorkerError once the restarts are spent
            self._worker.recv()  # its "ready"
            log.warning("dslp-lanes: the new child starts with an empty lane map (the lanes fused so far are lost)")
            if verb == "fit":  # the field may be what ended it: not offered to the new child
                raise WorkerError("dslp-lanes: the field in flight was lost with the child that died; a new "
                                  "one serves on") from e
            reply = self._round_trip(verb, args)
        if isinstance(reply, CallFailed):
            raise WorkerError(f"dslp-lanes: {verb} failed: {reply.error}; the lane child carries on")
        return reply

    def _round_trip(self, verb: str, args: tuple):
        self._worker.send((verb, args))
        return self._worker.recv()


def _serve(child: Child, cfg: dict, grid: Grid, max_refits: int) -> None:
    """Child: answer the agent's calls until it says stop or goes away (EOF on the pipe)."""
    lanes = LocalLanes(LanesSection(**cfg), grid, max_refits)
    child.send("ready")
    fused: tuple[MapLane, ...] | None = None  # the map as the last fuse changed it, not yet sent
    fuse_ms, fuse_error = 0.0, None
    while (call := child.recv()) is not None:
        verb, args = call
        t0 = time.thread_time()
        reply = _guarded(verb, lanes.graph, args[0]) if verb == "fit" else _guarded(verb, getattr(lanes, verb), *args)
        if verb == "fit" and not isinstance(reply, CallFailed):
            reply = Fitted(reply, fused, 1e3 * (time.thread_time() - t0), fuse_ms, fuse_error)
            fused = None
        child.send(reply)
        if verb == "fit":  # after the answer: the map never delays the local graph (module docstring)
            t1 = time.thread_time()
            changed = _guarded("fuse", lanes.fuse, *args, child.pending)
            fuse_ms, fuse_error = 1e3 * (time.thread_time() - t1), None
            if isinstance(changed, CallFailed):
                fuse_error = changed.error
            elif changed is not None:
                fused = changed


def _guarded(verb: str, call: Callable[..., object], *args) -> object:
    """`call(*args)`, or a `CallFailed` for an error that is one field's fault: the child serves on."""
    try:
        return call(*args)
    except (DslpError, ValueError, ArithmeticError, IndexError) as e:
        log.exception("dslp-lanes: %s failed", verb)
        return CallFailed(f"{type(e).__name__}: {e}")
