"""Lane-map quality per model version: each version's own lane map, scored against ground truth when it retires.

summary.json reports the lane map's precision/recall per model version, the first and the last included. The
global lane map fuses the fields of every version with a recency weight, so its score at a swap
mixes versions. Instead each version gets a map of its own, fed only with the fields it inferred;
when the next version goes live (in a child process at low priority, core/worker.py: fitting a whole
map holds the GIL for seconds, which would stall the frame loop) or the run ends, that map is fitted and
scored (GEO/TOPO P/R/F1, agent/eval/map_metrics.py) against the ground-truth lanes inside the
area its crops covered, the way tools/evaluate.py scores a run's map, and dropped. So at most one
extra map is held. A pose jump splits a version's map like the live one (agent/lanes/segments.py): each
segment is scored in the area of its own crops, and all segments pooled. Simulation only: without
gt/lanes.geojson there is nothing to score against.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import shapely

from agent.eval.map_metrics import lanes_within, map_scores
from agent.lanes.config import LanesSection
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.geojson import geojson_to_lanes
from agent.lanes.graph import Lanes
from agent.lanes.lane_map import LaneMap
from agent.lanes.raster import Grid
from agent.lanes.segments import SegmentedLaneMap
from agent.live.inference import InferenceResult
from core.worker import Child, Worker

log = logging.getLogger(__name__)

_NICE = 10  # scoring is bookkeeping: it yields the cores to the frame loop and inference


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
        self._scorer: Worker | None = None  # started with the first retired map

    def add(self, result: InferenceResult) -> None:
        """Fuse one inference into its version's map; a new version retires the previous map."""
        version = result.model_version or "untrained"
        if self._current is None or self._current.version != version:
            self._retire()
            self._current = _VersionMap(version, SegmentedLaneMap(self._cfg.map, self._fitter))
        job = result.job
        feasible = job.bev[0] >= 0.5  # the same F and observed mask as the live map (agent/live/inference.py)
        self._current.lane_map.accumulate(job.segment, result.slp, result.dp, feasible, job.T_world_base,
                                          observed=(job.bev[0] > 0.5) | ~feasible, model_version=version)
        self._current.crops.setdefault(job.segment, []).append(crop_square(job.T_world_base, self._grid.extent_m))

    def latest(self) -> tuple[str, float] | None:
        """(version, GEO F1) of the newest map scored so far, without waiting (the status' lane F1)."""
        scorer = self._scorer
        if scorer is None:
            return None
        while len(self._scores) < len(self._done):  # the scorer answers in the order the maps were sent
            try:
                self._scores.append(scorer.recv(timeout_s=0))
            except TimeoutError:
                break
        for (version, _), score in zip(reversed(self._done[:len(self._scores)]), reversed(self._scores), strict=True):
            if score.get("geo_f1") is not None:
                return version, score["geo_f1"]
        return None

    def close(self) -> list[dict]:
        """Score the last version's map and wait for the others; entries in the order versions went live."""
        self._retire()
        if self._scorer is None:
            return []
        try:
            self._scores += [self._scorer.recv() for _ in self._done[len(self._scores):]]
            return [{"version": v, "inferences": n} | score
                    for (v, n), score in zip(self._done, self._scores, strict=True)]
        finally:
            self._scorer.stop()

    def _retire(self) -> None:
        done, self._current = self._current, None
        if done is None:
            return
        if self._scorer is None:
            self._scorer = Worker("dslp-scorer", _score, self._gt, nice=_NICE)
        self._scorer.send((done.lane_map, {k: shapely.union_all(c) for k, c in done.crops.items()}))
        inferences = sum(len(c) for c in done.crops.values())
        self._done.append((done.version, inferences))
        log.info("lane map of %s retired after %d inferences in %d segments: scoring it against ground truth",
                 done.version, inferences, len(done.crops))


def _score(child: Child, gt: Lanes) -> None:
    """The scoring process: score each (lane map, {segment: area}) it is sent against `gt`, in order."""
    child.serve(lambda job: score_segments(*job, gt))


class NullVersionMaps:
    """Without ground truth (a real robot, KITTI): nothing to score."""

    has_truth = False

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
    return VersionMaps(cfg, grid, geojson_to_lanes(gt_path.read_text()))
