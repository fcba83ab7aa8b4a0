"""Lane-map quality per model version: each version's own lane map, scored against ground truth when it retires.

Issue 7 asks for the lane map's precision/recall at the first and the last model version. The
global lane map fuses the fields of every version with a recency weight, so its score at a swap
mixes versions. Instead each version gets a map of its own, fed only with the fields it inferred;
when the next version goes live (in a child process at low priority, core/worker.py: fitting a whole
map holds the GIL for seconds, which would stall the frame loop, issue 3) or the run ends, that map is fitted and
scored (GEO/TOPO P/R/F1, agent/eval/map_metrics.py) against the ground-truth lanes inside the
area its crops covered, the way tools/evaluate.py scores a run's map, and dropped. So at most one
extra map is held. Simulation only: without gt/lanes.geojson there is nothing to score against.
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
from agent.live.inference import InferenceResult
from core.worker import Child, Worker

log = logging.getLogger(__name__)

_NICE = 10  # scoring is bookkeeping: it yields the cores to the frame loop and inference


@dataclass
class _VersionMap:
    version: str
    lane_map: LaneMap
    crops: list[shapely.Polygon] = field(default_factory=list)  # world frame, one square per inference


def crop_square(T_world_base: np.ndarray, extent_m: float) -> shapely.Polygon:
    """The heading-up crop of side `extent_m` centred on the pose, world frame (`BevMap.crop_layers`)."""
    h = extent_m / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return shapely.Polygon(corners @ T_world_base[:2, :2].T + T_world_base[:2, 3])


def score_map(lane_map: LaneMap, area: shapely.Geometry, gt: Lanes) -> dict:
    """Fit what changed, then GEO/TOPO scores of the map against the GT lanes, both clipped to `area`."""
    lane_map.update()
    pred = lanes_within(lane_map.as_lanes(), area)
    truth = lanes_within(gt, area)
    scores = {k: None if isinstance(v, float) and math.isnan(v) else round(v, 4)
              for k, v in asdict(map_scores(pred, truth)).items()}  # NaN (an empty graph) is not JSON
    return scores | {"lanes": len(pred.xy_m), "gt_lanes": len(truth.xy_m), "area_m2": round(float(area.area), 1)}


class VersionMaps:
    """Verbs: `add` each inference (inference thread), `close` (after the thread) returns one entry per version."""

    def __init__(self, cfg: LanesSection, grid: Grid, gt: Lanes) -> None:
        self._cfg, self._grid, self._gt = cfg, grid, gt
        self._fitter = LaneGraphFitter(cfg.graph, grid)  # its own: the live one is in the lane worker
        self._current: _VersionMap | None = None
        self._done: list[tuple[str, int]] = []  # (version, inferences) of each map sent to be scored, in order
        self._scorer: Worker | None = None  # started with the first retired map

    def add(self, result: InferenceResult) -> None:
        """Fuse one inference into its version's map; a new version retires the previous map."""
        version = result.model_version or "untrained"
        if self._current is None or self._current.version != version:
            self._retire()
            self._current = _VersionMap(version, LaneMap(self._cfg.map, self._fitter))
        bev = result.job.bev
        feasible = bev[0] >= 0.5  # the same F and observed mask as the live map (agent/live/inference.py)
        self._current.lane_map.accumulate(result.slp, result.dp, feasible, result.job.T_world_base,
                                          observed=(bev[0] > 0.5) | ~feasible, model_version=version)
        self._current.crops.append(crop_square(result.job.T_world_base, self._grid.extent_m))

    def close(self) -> list[dict]:
        """Score the last version's map and wait for the others; entries in the order versions went live."""
        self._retire()
        if self._scorer is None:
            return []
        try:  # the scorer answers in the order the maps were sent
            return [{"version": v, "inferences": n} | self._scorer.recv() for v, n in self._done]
        finally:
            self._scorer.stop()

    def _retire(self) -> None:
        done, self._current = self._current, None
        if done is None:
            return
        if self._scorer is None:
            self._scorer = Worker("dslp-scorer", _score, self._gt, nice=_NICE)
        self._scorer.send((done.lane_map, shapely.union_all(done.crops)))
        self._done.append((done.version, len(done.crops)))
        log.info("lane map of %s retired after %d inferences: scoring it against ground truth", done.version,
                 len(done.crops))


def _score(child: Child, gt: Lanes) -> None:
    """The scoring process: score each (lane map, area) it is sent against `gt`, in order."""
    child.serve(lambda job: score_map(*job, gt))


class NullVersionMaps:
    """Without ground truth (a real robot, KITTI): nothing to score."""

    def add(self, result: InferenceResult) -> None:
        """Nothing."""

    def close(self) -> list[dict]:
        """No entries."""
        return []


def make_version_maps(cfg: LanesSection, grid: Grid, gt_path: Path) -> VersionMaps | NullVersionMaps:
    """`VersionMaps` when the run has ground-truth lanes (the simulated world), else the null object."""
    if not gt_path.is_file():
        return NullVersionMaps()
    return VersionMaps(cfg, grid, geojson_to_lanes(gt_path.read_text()))
