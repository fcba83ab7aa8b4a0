"""`LaneGraphFitter.fit`: one DSLP field -> its maximum-likelihood directed lane graph (METHOD.md 9)."""

from __future__ import annotations

import logging

import numpy as np

from agent.lanes.config import LaneGraphConfig, PixelParams
from agent.lanes.entries import BorderPoints, find_border_points
from agent.lanes.graph import LaneGraph, LanePath, resample
from agent.lanes.paths import FieldCosts, PathSearch, cubic, resample_equal_arc, score_points
from agent.lanes.raster import Grid, bin_centres, metric_to_pixel, pixel_heading, pixel_to_metric
from agent.lanes.topology import build_topology

log = logging.getLogger(__name__)


class LaneGraphFitter:
    """Fits lane graphs to fields of one grid; the control points are drawn once, from `cfg.seed`."""

    def __init__(self, cfg: LaneGraphConfig, grid: Grid) -> None:
        self.cfg, self.grid = cfg, grid
        self._px = PixelParams.of(cfg, grid)
        self._search = PathSearch(cfg, grid)

    def fit(
        self, slp: np.ndarray, dp: np.ndarray, feasible: np.ndarray, known: np.ndarray | None = None
    ) -> LaneGraph:
        """Graph of one field: SLP (N, N) float32 probabilities, DP (M, N, N) float32 pmf, F (N, N) bool.

        `known` (N, N) bool, where given, marks the part of the frame the field covers; its edge is
        searched for entries and exits like the frame border (the lane map's windows).
        """
        costs = self._costs(slp, dp, feasible)
        slp_f = costs.slp.reshape(slp.shape)
        border = find_border_points(slp_f, dp, self.cfg, self._px, known)
        border = _snap(border, slp_f, self._px.search_factor)
        paths = self._best_paths(border, dp, costs)
        nodes, edges = build_topology(paths, self.cfg, lambda xy: self._score(xy, costs), self._to_pixel)
        return LaneGraph(grid=self.grid, nodes=nodes, edges=edges, paths=tuple(paths))

    def _costs(self, slp: np.ndarray, dp: np.ndarray, feasible: np.ndarray) -> FieldCosts:
        """Check the shapes and mask the SLP outside F (METHOD.md 9, Pre-processing)."""
        n = self.grid.size_px
        if slp.shape != (n, n) or feasible.shape != (n, n) or dp.ndim != 3 or dp.shape[1:] != (n, n):
            raise ValueError(
                f"field shapes {slp.shape}, {dp.shape}, {feasible.shape} do not fit a {n}^2 grid"
            )
        feasible = np.asarray(feasible, dtype=bool)
        masked = np.where(feasible, slp, 0).astype(np.float32)
        dp = np.ascontiguousarray(dp, dtype=np.float32)
        return FieldCosts(masked.ravel(), dp.ravel(), feasible.ravel(), n, dp.shape[0])

    def _score(self, xy_m: np.ndarray, costs: FieldCosts) -> tuple[float, float]:
        """(S, length m) of one sample-frame polyline, scored like a path (METHOD.md 9, Path score)."""
        rc = np.clip(self._to_pixel(xy_m), 0, self.grid.size_px - 1).astype(np.float32)
        res, step = self.grid.resolution_m, self.cfg.resample_step_m
        qr, qc, valid, length_px = resample_equal_arc(rc[None, :, 0], rc[None, :, 1], res, step)
        return float(score_points(qr, qc, valid, costs)[0]), float(length_px[0] * res)

    def _to_pixel(self, xy_m: np.ndarray) -> np.ndarray:
        """Sample-frame metres -> (row, col) on this fitter's grid."""
        return metric_to_pixel(xy_m, self.grid)

    def _best_paths(self, border: BorderPoints, dp: np.ndarray, costs: FieldCosts) -> list[LanePath]:
        """Pair entries and exits, search, then reject by S-bar and drop u-turns (METHOD.md 9 (b))."""
        ei, xi = np.meshgrid(
            np.arange(len(border.entries_rc)), np.arange(len(border.exits_rc)), indexing="ij"
        )
        ei, xi = ei.ravel(), xi.ravel()
        p0, p3 = border.entries_rc[ei], border.exits_rc[xi]
        far = np.linalg.norm(p0 - p3, axis=1) >= self._px.pair_distance_px  # the reference's only pruning
        ei, xi, p0, p3 = ei[far], xi[far], p0[far], p3[far]
        u0, u3 = _dp_heading(dp, p0, inward=True), _dp_heading(dp, p3, inward=False)
        found = self._search.search(p0, p3, u0, u3, costs)
        keep = np.isfinite(found.nll) & (found.nll <= self.cfg.max_nll_per_m * found.length_m)
        paths = []
        for k in np.flatnonzero(keep):
            dense = cubic(found.controls_rc[k], np.linspace(0, 1, 4 * self.cfg.bezier_steps))
            if self._is_u_turn(dense):
                continue
            xy = resample(pixel_to_metric(dense, self.grid), self.cfg.edge_step_m)
            paths.append(LanePath(int(ei[k]), int(xi[k]), xy, float(found.nll[k]), float(found.length_m[k])))
        paths = self._drop_lane_changes(paths)
        log.debug(
            "%d pairs, %d kept after S-bar <= %.2f, u-turns and lane changes",
            len(ei),
            len(paths),
            self.cfg.max_nll_per_m,
        )
        return paths

    def _drop_lane_changes(self, paths: list[LanePath]) -> list[LanePath]:
        """Ours: of paths sharing one end whose other ends lie within lane_change_m, keep the lowest S-bar."""
        order = sorted(range(len(paths)), key=lambda i: paths[i].nll_per_m)
        kept: list[int] = []
        for i in order:
            p = paths[i]
            clash = any(
                (p.entry == paths[j].entry and _close(p.xy_m[-1], paths[j].xy_m[-1], self.cfg.lane_change_m))
                or (p.exit == paths[j].exit and _close(p.xy_m[0], paths[j].xy_m[0], self.cfg.lane_change_m))
                for j in kept
            )
            if not clash:
                kept.append(i)
        return [paths[i] for i in sorted(kept)]

    def _is_u_turn(self, rc: np.ndarray) -> bool:
        """A path that leaves through the border side it came in by, heading back (neighbouring lanes)."""
        n = self.grid.size_px
        sides = [np.argmin([p[0], n - 1 - p[0], p[1], n - 1 - p[1]]) for p in (rc[0], rc[-1])]
        h0, h1 = pixel_heading(rc[1] - rc[0]), pixel_heading(rc[-1] - rc[-2])
        turn = np.abs(np.angle(np.exp(1j * (h1 - h0))))
        return bool(sides[0] == sides[1] and turn > np.radians(self.cfg.u_turn_angle_deg))


def _close(a: np.ndarray, b: np.ndarray, dist_m: float) -> bool:
    return bool(np.linalg.norm(a - b) < dist_m)


def _dp_heading(dp: np.ndarray, rc: np.ndarray, *, inward: bool) -> np.ndarray:
    """(K, 2) unit pixel directions (d_row, d_col): the DP's circular mean at cells rc (K, 2).

    Only the bins pointing into the frame (entries) or out of it (exits) count, so a cell that is
    both an entry and an exit gets the right one of its two modes.
    """
    cells = np.clip(np.rint(rc).astype(int), 0, dp.shape[1] - 1)
    w = dp[:, cells[:, 0], cells[:, 1]]  # (M, K)
    c = bin_centres(dp.shape[0])
    to_centre = pixel_heading((dp.shape[1] - 1) / 2 - rc)  # (K,)
    half = (np.cos(c[:, None] - to_centre[None, :]) > 0) == inward
    w = np.where(half, w, 0.0)
    theta = np.arctan2(np.sin(c) @ w, np.cos(c) @ w)
    return np.stack([-np.sin(theta), np.cos(theta)], axis=1)


def _snap(border: BorderPoints, slp: np.ndarray, factor: int) -> BorderPoints:
    """Move each point to the best full-resolution cell of its search cell, so it lies inside F."""
    if factor == 1:
        return border
    n = slp.shape[0] // factor
    blocks = slp[: n * factor, : n * factor].reshape(n, factor, n, factor).transpose(0, 2, 1, 3)
    best = blocks.reshape(n, n, factor * factor).argmax(axis=2)

    def snap(rc: np.ndarray) -> np.ndarray:
        cell = np.floor(rc / factor).astype(int)
        k = best[cell[:, 0], cell[:, 1]]
        return (cell * factor + np.stack([k // factor, k % factor], axis=1)).astype(np.float64)

    return BorderPoints(entries_rc=snap(border.entries_rc), exits_rc=snap(border.exits_rc))
