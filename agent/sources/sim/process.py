"""The simulated world in its own process, so the simulator and the SLAM front end use one core each.

In one process the GIL serialised much of the two (realtime pacing on 2 cores dropped
most frames). The child builds the `SimSource` and sends each frame codec-encoded
through a bounded queue. Lockstep: the child waits for room, so the frames are the same as in one
process. Realtime: the child waits for room only until a frame's handover deadline (its due time
plus `driver_buffer_s`); a frame the agent could not take by then is counted as dropped, as are
the slots the simulator skipped because it was that far behind its clock. An error in
the child is raised in the agent with its message (core/worker.py); `close` stops the child and waits for it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from agent.eval.gt_lanes import GroundTruthLanes
from agent.sources.base import SourceCounts, SourceSummary, reached
from agent.sources.sim.config import SimConfig
from agent.sources.sim.driver import DrivingStats
from agent.sources.sim.network import RoadNetwork
from agent.sources.sim.source import SimSource, SimStats
from agent.sources.sim.worlds import World
from core import errors
from core.worker import Child, Worker
from replay.codec import decode, encode
from replay.schema import Frame

log = logging.getLogger(__name__)

# frames in flight. Realtime: a few ready frames absorb the agent's short stalls (a closure, a node
# written to disk) that would otherwise cost consecutive sweeps, and the odometry with them
DEPTH = 5


@dataclass(frozen=True, slots=True)
class SimInfo:
    """What the agent needs of the simulated world besides its frames."""

    world: World
    net: RoadNetwork
    T_world_net: np.ndarray  # (4, 4) float64, the SUMO network into the run's world frame
    ego_loop_m: float
    buildings: int


@dataclass(frozen=True, slots=True)
class SimSummary(SourceSummary):
    """The summary.json entries of a simulated run."""

    world: str
    world_key: str
    seed: int
    pace: str
    dropped_frames_at_handover: int
    ego_loop_m: float
    gt_lanes: int
    buildings: int
    driving: DrivingStats = DrivingStats()  # distance, standstills, the safety driver's stops resolved, teleports


class SimProcess:
    """A `Source`: iterate the frames, `close`; `info` and `stats` mirror the child's `SimSource`."""

    def __init__(self, cfg: SimConfig, cache_dir: Path, gt_dir: Path | None = None,
                 duration_s: float | None = None) -> None:
        """Start the child and wait until its world is built (raises the child's error if that fails)."""
        self._cfg = cfg
        self._worker = Worker("dslp-sim", _serve, cfg.model_dump(), cache_dir, gt_dir, duration_s,
                              outbox_size=DEPTH)
        self.stats = SimStats()
        self._ended = False
        try:
            kind, *payload = self._get()
        except errors.DslpError:
            self.close()
            raise
        self.info: SimInfo = payload[0]  # the child sends "ready" first, or an error
        self._lanes = GroundTruthLanes(self.info.net, self.info.T_world_net)
        log.info("world %s, seed %d, %s pacing", self.info.world.name, cfg.seed, cfg.pace)

    def __iter__(self) -> Iterator[Frame]:
        self._worker.send("go")  # the realtime clock starts now, not while the agent was still starting up
        while not self._ended:
            kind, *payload = self._get()
            if kind == "end":
                self.stats, self._ended = payload[0], True
                return
            blob, self.stats = payload
            yield decode(blob, expect=Frame)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the child (a frame in progress is finished first) and wait for it to exit."""
        for kind, *payload in self._worker.stop(timeout_s):  # the frames it still sent carry the newest stats
            if kind in ("end", "frame"):
                self.stats = payload[-1]

    def counts(self) -> SourceCounts:
        """Frames taken, dropped and the last frame's points."""
        s = self.stats
        return SourceCounts(s.frames, s.dropped, s.points_last)

    def summary(self) -> SimSummary:
        """The world, the pacing and the frames taken and dropped."""
        info, s = self.info, self.stats
        return SimSummary("sim", s.frames, s.dropped, info.world.name, info.world.key, self._cfg.seed,
                          self._cfg.pace, s.late, round(info.ego_loop_m, 1), len(info.net.lanes), info.buildings,
                          s.driving.rounded())

    def timing_ms(self) -> Mapping[str, float]:
        """The simulator's stage times of the last frame (traffic, lidar, camera...), ms."""
        return dict(self.stats.timing_ms)

    def gt_lanes(self) -> GroundTruthLanes:
        """The world's lanes, in the run's world frame."""
        return self._lanes

    def _get(self) -> tuple:
        """The next message; the child's DslpError re-raised here, any other failure as a SensorError."""
        try:
            return self._worker.recv()
        except errors.WorkerError as e:  # its traceback, or how it exited without a frame or an error
            raise errors.SensorError(f"simulator process: {e}") from e


def _serve(child: Child, cfg_dict: dict, cache_dir: Path, gt_dir: Path | None, duration_s: float | None) -> None:
    """Child: build the world, wait for the agent's "go", then send frames until the run's end or a stop."""
    cfg = SimConfig(**cfg_dict)
    source = SimSource(cfg, cache_dir, gt_dir)
    try:
        child.send(("ready", SimInfo(source.world, source.net, source.T_world_net, source.ego_loop_m,
                                     source.scene.building_count)))
        if child.recv() is None:  # stopped before the first frame
            return
        late = 0  # rendered, but the agent's queue stayed full until the frame's handover deadline
        for frame in source:
            if child.stopping:
                break
            stats = replace(source.stats, frames=source.stats.frames - late, dropped=source.stats.dropped + late,
                            late=late, timing_ms=dict(source.stats.timing_ms))
            # lockstep waits for room however long; realtime until the driver buffer would overflow
            until = source.handover_deadline if cfg.pace == "realtime" else math.inf
            if not child.offer(("frame", encode(frame), stats), until):
                if child.stopping:
                    break
                late += 1
            if reached(frame.stamp_ns, duration_s):
                break
        s = source.stats
        # waits for room however long the agent takes: in realtime the last frame may have been dropped, so
        # "end" is what ends the agent's loop (a time limit here ended a loaded long run with an error)
        child.offer(("end", replace(s, frames=s.frames - late, dropped=s.dropped + late, late=late)))
    finally:
        source.close()
