"""The local lane-graph fit and the global lane map, in the agent's process or in a child process.

Both are numpy-heavy Python that holds the GIL for most of the 0.1 to 1 s they take per inference
(more on an untrained net's field). In the agent's process they starved the frame loop: a realtime
drive dropped a third of its frames and its odometry lost a turn (issue 3). The live agent therefore
runs them in `LaneWorker`, a child that owns the fitter and the lane map; the inference thread sends
it each field and waits on the pipe without the GIL. The child runs at a lower priority
(`[agent.inference] lanes_nice`), so under load inference falls behind and skips frames (counted)
instead of the frame loop dropping sweeps. `LocalLanes` is the same contract in process, for tests
and tools.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
import traceback
from dataclasses import dataclass

import numpy as np

from agent.lanes.config import LanesSection
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.graph import LaneGraph
from agent.lanes.lane_map import LaneMap, MapLane
from agent.lanes.raster import Grid
from core import errors
from core.lifeline import leave_group_signals_to_parent

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Field:
    """One DSLP field and where it lies, as the inference thread hands it over."""

    slp: np.ndarray  # (N, N) float32 probability, sample frame
    dp: np.ndarray  # (M, N, N) float32 pmf over direction bins
    feasible: np.ndarray  # (N, N) bool, F of METHOD.md 9
    observed: np.ndarray  # (N, N) bool, cells that count as observed in the lane map's weights
    T_world_base: np.ndarray  # (4, 4) float64, the sample frame in the world
    anchor: int  # pose-graph node the field hangs from
    T_world_anchor: np.ndarray | None  # (4, 4) that node's pose when the frame was offered
    model_version: str


@dataclass(frozen=True, slots=True)
class Fitted:
    """What one field gave: its local graph and, when the map was refitted and changed, the whole map."""

    graph: LaneGraph  # sample frame
    lane_map: tuple[MapLane, ...] | None
    fit_ms: float  # CPU of the local fit
    map_ms: float  # CPU of fusing the field and refitting the map


class LocalLanes:
    """Verbs: `fit` a field (and fuse it into the map), `reanchor`, `final_map`; in this process."""

    def __init__(self, cfg: LanesSection, grid: Grid, max_refits: int) -> None:
        self.grid = grid
        self._fitter = LaneGraphFitter(cfg.graph, grid)
        self._map = LaneMap(cfg.map, self._fitter)
        self._max_refits = max_refits

    def fit(self, field: Field, update_map: bool) -> Fitted:
        """The field's graph; the field fused into the map, which is refitted (boundedly) when `update_map`."""
        t0 = time.thread_time()
        graph = self._fitter.fit(field.slp, field.dp, field.feasible)
        t1 = time.thread_time()
        self._map.accumulate(field.slp, field.dp, field.feasible, field.T_world_base, observed=field.observed,
                             anchor=field.anchor, T_world_anchor=field.T_world_anchor,
                             model_version=field.model_version)
        changed = self._map.lanes() if update_map and self._map.update(self._max_refits) else None
        return Fitted(graph, changed, 1e3 * (t1 - t0), 1e3 * (time.thread_time() - t1))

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
        ctx = mp.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, name="dslp-lanes", daemon=True,
                                 args=(cfg.model_dump(), grid, max_refits, nice, child_conn))
        self._proc.start()
        child_conn.close()  # ours is the only other end: the child sees EOF when the agent is gone
        try:
            self._reply()  # "ready", or the child's start-up error (a bad [agent.lanes] value) raised here
        except errors.DslpError:
            self.close()
            raise

    def fit(self, field: Field, update_map: bool) -> Fitted:
        return self._call("fit", field, update_map)

    def reanchor(self, T_world_node: dict[int, np.ndarray]) -> None:
        self._call("reanchor", T_world_node)

    def final_map(self) -> tuple[MapLane, ...]:
        return self._call("final_map")

    def close(self, timeout_s: float = 10.0) -> None:
        """Ask the child to exit and wait; terminate it if it does not."""
        if self._proc.is_alive():
            try:
                self._conn.send(("close", ()))
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(timeout_s)
        if self._proc.is_alive():
            log.warning("lane worker did not stop within %.0f s; terminating it", timeout_s)
            self._proc.kill()  # it ignores SIGTERM (core/lifeline.py leave_group_signals_to_parent)
            self._proc.join()
        self._conn.close()

    def _call(self, verb: str, *args):
        try:
            self._conn.send((verb, args))
        except (BrokenPipeError, OSError) as e:
            raise RuntimeError(f"the lane worker process exited (code {self._proc.exitcode})") from e
        return self._reply()

    def _reply(self):
        """The child's answer; its error raised here (as the same DslpError where it was one)."""
        try:
            kind, *payload = self._conn.recv()
        except (EOFError, OSError) as e:
            self._proc.join(1.0)
            raise RuntimeError(f"the lane worker process exited (code {self._proc.exitcode}); "
                               "see its log above") from e
        if kind == "error":
            name, message, tb = payload
            log.debug("lane worker failed:\n%s", tb)
            cls = getattr(errors, name, None)
            if isinstance(cls, type) and issubclass(cls, errors.DslpError):
                raise cls(message)
            raise RuntimeError(f"lane worker: {name}: {message}\n{tb}")
        return payload[0] if payload else None


def _serve(cfg: dict, grid: Grid, max_refits: int, nice: int, conn) -> None:
    """Child: answer the agent's calls until it says close or goes away (EOF on the pipe)."""
    leave_group_signals_to_parent()  # the agent stops us (`close`, or EOF when it is gone)
    os.nice(nice)
    try:
        lanes = LocalLanes(LanesSection(**cfg), grid, max_refits)
    except Exception as e:
        conn.send(("error", type(e).__name__, str(e), traceback.format_exc()))
        return
    conn.send(("ready",))
    while True:
        try:
            verb, args = conn.recv()
        except (EOFError, OSError):
            return  # the agent exited, even by SIGKILL: nothing left to answer
        if verb == "close":
            return
        try:
            conn.send(("ok", getattr(lanes, verb)(*args)))
        except Exception as e:  # raised again in the agent's inference thread, which stops the agent
            conn.send(("error", type(e).__name__, str(e), traceback.format_exc()))
