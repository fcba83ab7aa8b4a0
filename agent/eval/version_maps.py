"""Lane-map quality per model version: each version's own lane map, scored against ground truth when it retires.

summary.json reports the lane map's precision/recall per model version, the first and the last included. The
global lane map fuses the fields of every version with a recency weight, so its score at a swap
mixes versions. Instead each version gets a map of its own, fed only with the fields it inferred;
when the next version goes live (in a child process at low priority, core/worker.py: fitting a whole
map holds the GIL for seconds, which would stall the frame loop) or the run ends, that map is fitted and
scored (GEO/TOPO P/R/F1, agent/eval/map_metrics.py) against the ground-truth lanes inside the
area its crops covered, the way tools/evaluate.py scores a run's map, and dropped. So at most one
extra map is held. A pose jump splits a version's map like the live one (agent/lanes/segments.py): each
segment is scored in the area of its own crops, and all segments pooled. Every `LIVE_SCORE_S` the live
lane map itself (as the lane worker last fitted it) is scored the same way in the area all crops
covered, so the status shows the map the robot has now. Simulation only: without gt/lanes.geojson there
is nothing to score against. A scorer that dies is started again (core/worker.py `restart`) and given the
jobs it had not answered, so no score is lost.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import shapely

from agent.eval.map_metrics import lanes_within, map_scores
from agent.lanes.config import LanesSection
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.geojson import geojson_to_lanes
from agent.lanes.graph import Lanes
from agent.lanes.lane_map import LaneMap, MapLane
from agent.lanes.raster import Grid
from agent.lanes.segments import SegmentedLaneMap
from agent.live.inference import InferenceResult
from agent.perception.bev.input import road_evidence
from agent.run_dir import read_run_geojson
from core.errors import WorkerError
from core.worker import Child, Worker

log = logging.getLogger(__name__)

_NICE = 15  # scoring is bookkeeping: it yields the cores to the live stages, yet runs before the learner (19)
LIVE_SCORE_S = 30.0  # wall seconds between scores of the live lane map (the status' lane F1)


@dataclass
class _VersionMap:
    version: str
    lane_map: SegmentedLaneMap
    crops: dict[int, list[shapely.Polygon]] = field(default_factory=dict)  # segment -> world squares, one an inference


def crop_square(T_world_base: np.ndarray, extent_m: float) -> shapely.Polygon:
    """The heading-up crop of side `extent_m` centred on the pose, world frame (`BevMap.crop_layers`)."""
    h = extent_m / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return shapely.Polygon(corners @ T_world_base[:2, :2].T + T_world_base[:2, 3])


def score_map(lane_map: LaneMap | SegmentedLaneMap, area: shapely.Geometry, gt: Lanes) -> dict:
    """Fit what changed, then GEO/TOPO scores of the map against the GT lanes, both clipped to `area`."""
    lane_map.update()
    pred = lanes_within(lane_map.as_lanes(), area)
    truth = lanes_within(gt, area)
    scores = {k: None if isinstance(v, float) and math.isnan(v) else round(v, 4)
              for k, v in asdict(map_scores(pred, truth)).items()}  # NaN (an empty graph) is not JSON
    return scores | {"lanes": len(pred.xy_m), "gt_lanes": len(truth.xy_m), "area_m2": round(float(area.area), 1)}


def map_lanes(lanes: tuple[MapLane, ...]) -> Lanes:
    """A fitted lane map's lanes as `Lanes` (successors by index; lanes never link across segments)."""
    index = {lane.id: i for i, lane in enumerate(lanes)}
    return Lanes(tuple(lane.xy_m for lane in lanes),
                 tuple(tuple(index[s] for s in lane.successors if s in index) for lane in lanes))


def score_lanes(lanes: tuple[MapLane, ...], area: shapely.Geometry, gt: Lanes) -> dict:
    """GEO/TOPO scores of already fitted lanes against the GT lanes, both clipped to `area`."""
    pred, truth = lanes_within(map_lanes(lanes), area), lanes_within(gt, area)
    return {k: None if isinstance(v, float) and math.isnan(v) else round(v, 4)
            for k, v in asdict(map_scores(pred, truth)).items()}


def score_segments(lane_map: SegmentedLaneMap, areas: dict[int, shapely.Geometry], gt: Lanes) -> dict:
    """`score_map` of all segments pooled (in the union of their areas), and of each segment in its own area."""
    pooled = score_map(lane_map, shapely.union_all(list(areas.values())), gt)
    return pooled | {"segments": [{"segment": k} | score_map(lane_map.maps[k], area, gt) for k, area in areas.items()]}


class VersionMaps:
    """Verbs: `add` each inference (inference thread), `close` (after the thread) returns one entry per version."""

    has_truth = True

    def __init__(self, cfg: LanesSection, grid: Grid, gt: Lanes) -> None:
        self._cfg, self._grid, self._gt = cfg, grid, gt
        self._fitter = LaneGraphFitter(cfg.graph, grid)  # its own: the live one is in the lane worker
        self._current: _VersionMap | None = None
        self._done: list[tuple[str, int]] = []  # (version, inferences) of each map sent to be scored, in order
        self._scores: list[dict] = []  # the scorer's answers received so far, in the same order
        self._scorer: Worker | None = None  # started with the first map to score
        self._unanswered: deque[tuple] = deque()  # jobs sent, in order, not yet scored: a new scorer gets them again
        self._lock = threading.Lock()  # the inference thread sends, the frame loop receives: one restarts the scorer
        self._live_lanes: tuple[MapLane, ...] | None = None  # the live lane map, as it last changed
        self._new_crops: list[shapely.Polygon] = []  # crops since the last live score, of every version
        self._seen: shapely.Geometry = shapely.Polygon()  # the area all earlier crops covered
        self._live_sent_s = time.monotonic()
        self._live_pending = False  # a live score was asked for and not yet answered
        self._live: float | None = None  # the live map's last GEO F1

    def add(self, result: InferenceResult) -> None:
        """Fuse one inference into its version's map; a new version retires the previous map."""
        version = result.model_version or "untrained"
        if self._current is None or self._current.version != version:
            self._retire()
            self._current = _VersionMap(version, SegmentedLaneMap(self._cfg.map, self._fitter))
        job = result.job
        road = road_evidence(job.bev)  # the same F and observed mask as the live map (agent/live/inference.py)
        feasible = road >= 0.5
        self._current.lane_map.accumulate(job.segment, result.slp, result.dp, feasible, job.T_world_base,
                                          observed=(road > 0.5) | ~feasible, model_version=version)
        square = crop_square(job.T_world_base, self._grid.extent_m)
        self._current.crops.setdefault(job.segment, []).append(square)
        self._new_crops.append(square)
        if result.lane_map is not None:
            self._live_lanes = result.lane_map
        if (self._live_lanes is not None and not self._live_pending
                and time.monotonic() - self._live_sent_s >= LIVE_SCORE_S):
            self._seen = shapely.union_all([self._seen, *self._new_crops])
            self._new_crops, self._live_sent_s, self._live_pending = [], time.monotonic(), True
            self._send(("live", self._live_lanes, self._seen))

    def latest(self) -> tuple[str, float] | None:
        """(which map, GEO F1) of the newest score so far, without waiting (the status' lane F1): the live
        map's, else that of the newest retired version's map."""
        if self._scorer is None:
            return None
        while True:
            try:
                self._take(self._recv(timeout_s=0))
            except TimeoutError:
                break
        if self._live is not None:
            return "the live map", self._live
        for (version, _), score in zip(reversed(self._done[:len(self._scores)]), reversed(self._scores), strict=True):
            if score.get("geo_f1") is not None:
                return f"{version}'s map", score["geo_f1"]
        return None

    @property
    def restarts(self) -> int:
        """Scorers started in place of one that died."""
        return self._scorer.restarts if self._scorer is not None else 0

    def _take(self, reply: tuple[str, dict]) -> None:
        kind, score = reply
        if kind == "live":
            self._live, self._live_pending = score.get("geo_f1"), False
        else:  # the scorer answers in the order the maps were sent
            self._scores.append(score)

    def _send(self, job: tuple) -> None:
        if self._scorer is None:
            self._scorer = Worker("dslp-scorer", _score, self._gt, nice=_NICE)
        with self._lock:
            self._unanswered.append(job)
            try:
                self._scorer.send(job)
            except WorkerError as e:
                self._restart(e)

    def _recv(self, timeout_s: float | None = None) -> tuple[str, dict]:
        """The scorer's next answer; one that died is restarted first (WorkerError once too many died)."""
        with self._lock:
            while True:
                try:
                    reply = self._scorer.recv(timeout_s)
                except WorkerError as e:
                    self._restart(e)
                    continue
                self._unanswered.popleft()
                return reply

    def _restart(self, e: WorkerError) -> None:
        self._scorer.restart(str(e).splitlines()[0])
        for job in self._unanswered:
            self._scorer.send(job)
        log.info("dslp-scorer: the new scorer got the %d jobs the old one had not answered", len(self._unanswered))

    def close(self) -> list[dict]:
        """Score the last version's map and wait for the others; entries in the order versions went live."""
        self._retire()
        if self._scorer is None:
            return []
        try:
            while len(self._scores) < len(self._done):
                self._take(self._recv())
            return [{"version": v, "inferences": n} | score
                    for (v, n), score in zip(self._done, self._scores, strict=True)]
        finally:
            self._scorer.stop()

    def _retire(self) -> None:
        done, self._current = self._current, None
        if done is None:
            return
        self._send(("version", done.lane_map, {k: shapely.union_all(c) for k, c in done.crops.items()}))
        inferences = sum(len(c) for c in done.crops.values())
        self._done.append((done.version, inferences))
        log.info("lane map of %s retired after %d inferences in %d segments: scoring it against ground truth",
                 done.version, inferences, len(done.crops))


def _score(child: Child, gt: Lanes) -> None:
    """The scoring process, in order: a version's (lane map, {segment: area}) fitted and scored against `gt`,
    or the live map's fitted lanes in the area seen so far."""
    child.serve(lambda job: (job[0], (score_segments if job[0] == "version" else score_lanes)(*job[1:], gt)))


class NullVersionMaps:
    """Without ground truth (a real robot, KITTI): nothing to score."""

    has_truth = False
    restarts = 0  # no scorer process

    def add(self, result: InferenceResult) -> None:
        """Nothing."""

    def latest(self) -> None:
        """Nothing scored."""
        return None

    def close(self) -> list[dict]:
        """No entries."""
        return []


def make_version_maps(cfg: LanesSection, grid: Grid, gt_path: Path) -> VersionMaps | NullVersionMaps:
    """`VersionMaps` when the run has ground-truth lanes (the simulated world), else the null object."""
    if not gt_path.is_file():
        return NullVersionMaps()
    return VersionMaps(cfg, grid, geojson_to_lanes(read_run_geojson(gt_path)))  # metres, either file form
