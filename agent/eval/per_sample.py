"""Per-sample evaluation of a DSLP field and of the graph fitted to it (docs/method.md §6 and 10).

A `SampleTruth` holds what one sample is scored against on the evaluation grid: its GT lane
centrelines, their raster g, their directional target (w, L) and the drivable set D. A
`SampleEvaluator` fits the graph to a field and returns every per-sample number; `summarise`
averages them over samples, skipping undefined (NaN) values and saying how many it skipped
(docs/method.md §10: IoU over an empty union).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import shapely

from agent.eval.baselines import LaneField
from agent.eval.field_metrics import densify, directional_accuracy, graph_scores, gt_raster, nll_dp, nll_slp
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.graph import LaneGraph
from agent.lanes.raster import DIRECTION_BINS, Grid, T_world_grid, direction_target

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class SampleTruth:
    """Ground truth of one sample on the evaluation grid (sample frame)."""

    gt_xy_m: tuple[np.ndarray, ...]  # each (K, 2) float64 GT centreline, driving direction
    g: np.ndarray  # (N, N) uint8 GT lane raster (docs/method.md §3, Ground-truth lanes)
    w_gt: np.ndarray  # (M, N, N) float32 pmf on mask_gt (docs/method.md §4)
    mask_gt: np.ndarray  # (N, N) bool GT-labelled cells
    drivable: np.ndarray  # (N, N) bool D (docs/method.md §6)


def sample_truth(
    gt_polylines_m: Sequence[np.ndarray], drivable: np.ndarray, grid: Grid, bins: int = DIRECTION_BINS
) -> SampleTruth:
    """The truth of one sample from its GT centrelines (sample frame) and its drivable set D."""
    xy = tuple(np.asarray(p, np.float64) for p in gt_polylines_m if len(p) >= 2)
    w, mask = direction_target([densify(p) for p in xy], grid, bins=bins)
    return SampleTruth(xy, gt_raster(xy, grid), w, mask, np.asarray(drivable, bool))


@dataclass(frozen=True, slots=True)
class SampleScores:
    """Every per-sample number; NaN where undefined."""

    nll_slp: float  # over N_obs (docs/method.md §6)
    nll_slp_all: float  # NLL_SLP*, over all N^2 cells
    nll_dp: float
    dir_acc: float
    iou: float  # docs/method.md §10, paper protocol
    f1: float  # standard, inside D
    f1_paper: float  # reference protocol: true negatives count as TP
    paths: int  # kept best paths (bag of paths)
    edges: int
    fit_ms: float

    def as_dict(self) -> dict[str, float]:
        """JSON-ready, NaN as None."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}


class SampleEvaluator:
    """Fits the graph to a field and scores field and graph against one sample's truth."""

    def __init__(self, fitter: LaneGraphFitter) -> None:
        self.fitter, self.grid = fitter, fitter.grid

    def score(self, field: LaneField, truth: SampleTruth) -> tuple[SampleScores, LaneGraph]:
        """(scores, fitted graph) of `field` (SLP (N, N), DP (M, N, N), F) against `truth`."""
        t0 = time.perf_counter()
        graph = self.fitter.fit(field.slp, field.dp, field.feasible)
        fit_ms = (time.perf_counter() - t0) * 1e3
        slp_obs, slp_all = nll_slp(field.slp, truth.g, truth.drivable, self.grid)
        raster = graph_scores(graph.edge_polylines_m(), truth.gt_xy_m, truth.drivable, self.grid)
        scores = SampleScores(
            nll_slp=slp_obs,
            nll_slp_all=slp_all,
            nll_dp=nll_dp(field.dp, truth.w_gt, truth.mask_gt),
            dir_acc=directional_accuracy(field.dp, truth.gt_xy_m, self.grid),
            iou=raster.iou,
            f1=raster.f1,
            f1_paper=raster.f1_paper,
            paths=len(graph.paths),
            edges=len(graph.edges),
            fit_ms=fit_ms,
        )
        return scores, graph


def summarise(scores: Sequence[SampleScores]) -> dict[str, dict[str, float | int | None]]:
    """Per metric: mean and std over the samples where it is defined, and how many were skipped."""
    out: dict[str, dict[str, float | int | None]] = {}
    for name in SampleScores.__dataclass_fields__:
        v = np.array([getattr(s, name) for s in scores], dtype=np.float64)
        ok = v[np.isfinite(v)]
        out[name] = {
            "mean": float(ok.mean()) if len(ok) else None,
            "std": float(ok.std()) if len(ok) else None,
            "samples": int(len(ok)),
            "skipped": int(len(v) - len(ok)),
        }
    return out


def summarise_by(scores: Sequence[SampleScores], groups: Sequence[Sequence[str]]) -> dict[str, dict]:
    """`summarise` per group; sample i belongs to every group named in groups[i] (e.g. its scene type)."""
    names = sorted({g for gs in groups for g in gs})
    return {name: summarise([s for s, gs in zip(scores, groups, strict=True) if name in gs]) for name in names}


class WorldTruth:
    """The run's world-frame GT lanes (gt/lanes.geojson), to check where a sample's GT lanes land."""

    def __init__(self, world_xy_m: Sequence[np.ndarray]) -> None:
        self._tree = shapely.STRtree([shapely.LineString(p) for p in world_xy_m if len(p) >= 2])

    def misplacement_m(self, gt_xy_m: Sequence[np.ndarray], T_world_sample: np.ndarray) -> float:
        """Median distance (m) from a sample's GT lane vertices, placed by its ego pose, to the world GT lanes.

        About 0 for the run's own samples; metres for samples of another run that shared the store
        (or a bug in placing them); NaN without GT vertices.
        """
        pts = [np.asarray(p, np.float64) for p in gt_xy_m if len(p)]
        if not pts:
            return float("nan")
        T = T_world_grid(T_world_sample)
        world = np.concatenate(pts) @ T[:2, :2].T + T[:2, 3]
        _, dist = self._tree.query_nearest(shapely.points(world), return_distance=True, all_matches=False)
        return float(np.median(dist))
