"""The agent's records written as JSON: the 1 Hz status, the metrics.jsonl line and summary.json, with their parts.

One definition each; `to_json()` writes the keys that tests/, tools/ and a robot's operators read
(docs/architecture.md, "Key expressions" and "Run directory"). Each stage's close returns its own part.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from agent.sources.base import SourceCounts, SourceSummary

log = logging.getLogger(__name__)

Entry = Mapping[str, object]  # one JSON object another module writes (a version gone live, a lane-map score)


@dataclass(frozen=True, slots=True)
class LearnerState:
    """The learners as the agent sees them: `state` "up", "starting", "gone" (was up, left) or "none"."""

    state: str
    learners: int  # up on the bus
    child_pid: int | None  # our learner child, if we started one
    child_exit_code: int | None


@dataclass(frozen=True, slots=True)
class ReplayState:
    """The replay daemon as the client sees it, and the samples waiting for an ack."""

    daemon_up: bool
    pending: int
    acked: int
    resent: int
    child_pid: int | None  # our daemon child, if we started one


@dataclass(frozen=True, slots=True)
class Status:
    """The `dslp/<robot>/status` JSON, once a second of wall time: rates, lag, counts, versions, the links."""

    robot_id: str
    wall_s: float
    frames: int
    frame_hz: float
    inferences: int
    inference_hz: float
    inference_lag_s: float | None  # median of the last 10; None before the first inference
    frames_skipped_by_inference: int
    samples: int
    loop_closures: int
    distance_m: float
    model_version: str
    start_weights: str
    versions_live: tuple[Entry, ...]
    versions_refused: int
    source: SourceCounts
    world_model_version: str | None
    world_model_versions_live: tuple[Entry, ...]
    learner: LearnerState
    replay: ReplayState
    worker_restarts: Mapping[str, int] = dataclasses.field(default_factory=dict)  # child -> restarts (core/worker.py)

    def to_json(self) -> dict[str, object]:
        """The JSON object, in field order."""
        return dataclasses.asdict(self) | {"source": self.source.to_json()}


@dataclass(frozen=True, slots=True)
class MetricsLine:
    """One line of metrics.jsonl: times, the source's counters, memory, each stage's median over the second."""

    wall_s: float
    sim_s: float  # sensor time
    source: SourceCounts
    rss_mib: float
    stage_ms: Mapping[str, float]  # stage -> median ms over the line's second

    def to_json(self) -> dict[str, object]:
        """The JSON object: the counters at top level, a `<stage>_ms` entry per stage."""
        return {"wall_s": self.wall_s, "sim_s": self.sim_s, **self.source.to_json(), "rss_mib": self.rss_mib,
                **{f"{k}_ms": v for k, v in self.stage_ms.items()}}


@dataclass(frozen=True, slots=True)
class StageTiming:
    """A stage's time per frame over the run."""

    median_ms: float
    p95_ms: float


@dataclass(frozen=True, slots=True)
class TruthScores:
    """SLAM and tracker scores against the source's ground-truth poses (agent/eval/slam.py)."""

    ate_alignment: str
    ate_rmse_m: float
    ate_rmse_odom_m: float
    loop_closures_false: int
    tracked_path_coverage: float  # the tracker on the true poses
    identity_switches: float
    gt_path_positions: float
    tracked_path_coverage_slam_poses: float  # the tracker through the optimised poses
    identity_switches_slam_poses: float
    ate_rmse_segments_m: tuple[float, ...] = ()  # per segment between pose jumps; ate_rmse_m pools them


@dataclass(frozen=True, slots=True)
class MappingSummary:
    """The mapping stages' part of the summary (also slam_summary.json): frames, closures, samples, scores."""

    frames: int  # registered
    frames_skipped: int
    distance_m: float
    pose_graph_nodes: int
    loop_closures_accepted: int
    loop_closures_rejected: int
    samples: int  # finalised
    samples_rejected: int
    tracks: int
    stage_median_ms: Mapping[str, float]
    truth: TruthScores | None  # None when the source has no ground-truth poses
    pose_jumps: int = 0  # poses that broke [agent.continuity]'s limits; each starts a segment
    segments: int = 1
    loop_closures_refused_across_jumps: int = 0
    jumps: tuple[Mapping[str, object], ...] = ()  # the first JUMPS_LISTED: stamp_ns, what, reason

    def to_json(self) -> dict[str, object]:
        """The entries, the truth scores at top level."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "truth"}
        return out | (dataclasses.asdict(self.truth) if self.truth is not None else {})


@dataclass(frozen=True, slots=True)
class Lag:
    """Seconds from a BEV crop to its inference's result."""

    median: float
    p95: float


@dataclass(frozen=True, slots=True)
class LiveSummary:
    """The live loop's part of the summary: weights versions, inferences, lane-map scores per version."""

    start_weights: str
    model_version: str
    versions_live: tuple[Entry, ...]
    versions_refused: tuple[Entry, ...]
    world_model_version: str | None
    world_model_versions_live: tuple[Entry, ...]
    world_model_versions_refused: tuple[Entry, ...]
    inferences: int
    inference_offered: int
    frames_skipped_by_inference: int
    inference_lag_s: Lag | None  # None without inferences
    lane_map_by_version: tuple[Entry, ...]  # agent/eval/version_maps.py

    def to_json(self) -> dict[str, object]:
        """The entries, in field order."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, slots=True)
class LearnerOutcome:
    """The learner link's part of the summary: the learners' last state and our child's log."""

    state: LearnerState
    log: str | None  # the learner child's log file; None without a child

    def to_json(self) -> dict[str, object]:
        """One `learner` entry."""
        return {"learner": dataclasses.asdict(self.state) | {"log": self.log}}


@dataclass(frozen=True, slots=True)
class ReplayOutcome:
    """The replay link's part of the summary: samples never acked by the daemon, and the client's errors."""

    samples_unacked: int
    samples_dropped: int
    replay_client_errors: int  # errors its worker caught and carried on after (an unwritable spool: each tick)

    def to_json(self) -> dict[str, object]:
        """The entries."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, slots=True)
class RunSummary:
    """summary.json: the source, the run's times and end, each stage's part (None when its close failed)."""

    source: SourceSummary
    sim_time_s: float
    wall_time_s: float
    rss_mib: float
    points_per_sweep_median: int
    timings: Mapping[str, StageTiming]  # stage -> time per frame, source stages included
    stopped_by: Literal["duration", "signal", "error"]
    error: str | None
    mapping: MappingSummary | None
    live: LiveSummary | None
    learner: LearnerOutcome | None
    replay: ReplayOutcome | None
    worker_restarts: Mapping[str, int] = dataclasses.field(default_factory=dict)  # child -> restarts (core/worker.py)

    @property
    def frames(self) -> int:
        """Frames registered (the source's count when the mapping stages did not finish)."""
        return self.mapping.frames if self.mapping is not None else self.source.frames

    def to_json(self) -> dict[str, object]:
        """The flat JSON object; a stage's `frames` replaces the source's, in its place."""
        out = {**self.source.to_json(), "sim_time_s": self.sim_time_s, "wall_time_s": self.wall_time_s,
               "rss_mib": self.rss_mib, "points_per_sweep_median": self.points_per_sweep_median,
               "timings": {k: dataclasses.asdict(v) for k, v in self.timings.items()},
               "stopped_by": self.stopped_by, "error": self.error, "worker_restarts": dict(self.worker_restarts)}
        for part in (self.mapping, self.live, self.learner, self.replay):
            if part is not None:
                out |= part.to_json()
        return out
