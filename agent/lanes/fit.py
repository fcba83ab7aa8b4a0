"""`LaneGraphFitter.fit`: one DSLP field -> its maximum-likelihood directed lane graph (docs/method.md §9)."""

from __future__ import annotations

import itertools
import logging

import numpy as np

from agent.lanes.config import LaneGraphConfig, PixelParams
from agent.lanes.entries import BorderPoints, find_border_points
from agent.lanes.graph import LaneGraph, LanePath, pointwise, resample
from agent.lanes.paths import FieldCosts, PathSearch, cubic, resample_equal_arc, score_points
from agent.lanes.raster import Grid, bin_centres, metric_to_pixel, pixel_heading, pixel_to_metric
from agent.lanes.ridge import snap_to_ridge
from agent.lanes.support import unsupported_m
from agent.lanes.topology import build_topology
from agent.lanes.trace import MIN_RADIUS_M, trace_paths

log = logging.getLogger(__name__)

_SUPPORT_TOL = 1e-5  # float32 sums of a uniform pmf land on either side of (2k + 1) / M (support.py)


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
        border = self._supported(_snap(border, slp_f, self._px.search_factor), dp)
        paths = self._best_paths(border, dp, costs)
        nodes, edges = build_topology(paths, self.cfg, lambda xys: self._score(xys, costs), self._to_pixel)
        return LaneGraph(grid=self.grid, nodes=nodes, edges=edges, paths=tuple(paths))

    def _costs(self, slp: np.ndarray, dp: np.ndarray, feasible: np.ndarray) -> FieldCosts:
        """Check the shapes and mask the SLP outside F (docs/method.md §9, Pre-processing)."""
        n = self.grid.size_px
        if slp.shape != (n, n) or feasible.shape != (n, n) or dp.ndim != 3 or dp.shape[1:] != (n, n):
            raise ValueError(
                f"field shapes {slp.shape}, {dp.shape}, {feasible.shape} do not fit a {n}^2 grid"
            )
        feasible = np.asarray(feasible, dtype=bool)
        masked = np.where(feasible, slp, 0).astype(np.float32)
        dp = np.ascontiguousarray(dp, dtype=np.float32)
        return FieldCosts(masked.ravel(), dp.ravel(), feasible.ravel(), n, dp.shape[0], bool(feasible.all()))

    def _score(self, polylines_m: list[np.ndarray], costs: FieldCosts) -> tuple[np.ndarray, np.ndarray]:
        """(S, length m) of sample-frame polylines, each scored like a path (docs/method.md §9, Pairs and paths).

        They are padded to one length by repeating their last vertex, which adds no length.
        """
        if not polylines_m:
            return np.zeros(0), np.zeros(0)
        t = max(len(p) for p in polylines_m)
        rc = np.stack([np.concatenate([p, np.repeat(p[-1:], t - len(p), axis=0)]) for p in polylines_m])
        rc = np.clip(self._to_pixel(rc), 0, self.grid.size_px - 1).astype(np.float32)
        res, step = self.grid.resolution_m, self.cfg.resample_step_m
        qr, qc, valid, length_px = resample_equal_arc(rc[..., 0], rc[..., 1], res, step)
        return score_points(qr, qc, valid, costs), length_px * res

    def _to_pixel(self, xy_m: np.ndarray) -> np.ndarray:
        """Sample-frame metres -> (row, col) on this fitter's grid."""
        return metric_to_pixel(xy_m, self.grid)

    def _to_metric(self, rc: np.ndarray) -> np.ndarray:
        """(row, col) on this fitter's grid -> sample-frame metres."""
        return pixel_to_metric(rc, self.grid)

    def _best_paths(self, border: BorderPoints, dp: np.ndarray, costs: FieldCosts) -> list[LanePath]:
        """Pair entries and exits, search, then drop by S-bar, u-turns and direction support (docs/method.md §9 (b))."""
        ei, xi = np.meshgrid(
            np.arange(len(border.entries_rc)), np.arange(len(border.exits_rc)), indexing="ij"
        )
        ei, xi = ei.ravel(), xi.ravel()
        p0, p3 = border.entries_rc[ei], border.exits_rc[xi]
        far = np.linalg.norm(p0 - p3, axis=1) >= self._px.pair_distance_px  # the reference's only pruning
        u0, u3 = _dp_heading(dp, p0, inward=True), _dp_heading(dp, p3, inward=False)
        # ours: a pair in and out through one side with opposite DP headings is a u-turn whatever the path
        pair = far & ~self._u_turns(p0, p3, u0, u3)
        ei, xi, p0, p3, u0, u3 = ei[pair], xi[pair], p0[pair], p3[pair], u0[pair], u3[pair]
        found = self._search.search(p0, p3, u0, u3, costs)
        keep = np.flatnonzero(np.isfinite(found.nll) & (found.nll <= self.cfg.max_nll_per_m * found.length_m))
        dense = cubic(found.controls_rc[keep], np.linspace(0, 1, 4 * self.cfg.bezier_steps))  # (K, T, 2)
        turn = self._u_turns(dense[:, 0], dense[:, -1], dense[:, 1] - dense[:, 0], dense[:, -1] - dense[:, -2])
        slp = costs.slp.reshape(self.grid.size_px, self.grid.size_px)
        kept = keep[~turn]
        polylines = self._polylines(dense[~turn], slp, dp)
        # direction support of the final geometry: a Bezier that cuts a sharp bend by a metre or two is
        # unsupported there, the same path moved onto its lane is not; a lane switch stays unsupported
        ok = self._supported_paths(polylines, dp)
        nll, length = found.nll[kept], found.length_m[kept]
        if self.cfg.trace_half_width_m > 0 and not ok.all():
            polylines, ok, nll, length = self._retrace(dense[~turn], polylines, ok, nll, length, slp, dp, costs)
        paths = [
            LanePath(int(ei[k]), int(xi[k]), xy, float(s), float(ln))
            for k, xy, good, s, ln in zip(kept, polylines, ok, nll, length, strict=True)
            if good
        ]
        paths = self._drop_lane_changes(paths)
        log.debug(
            "%d pairs, %d kept after S-bar <= %.2f, u-turns, direction support and lane changes",
            len(ei),
            len(paths),
            self.cfg.max_nll_per_m,
        )
        return paths

    def _retrace(self, dense_rc, polylines, ok, nll, length, slp, dp, costs: FieldCosts) -> tuple:
        """Ours: the unsupported paths re-traced along their lanes (trace.py); a trace replaces its Bezier
        if it is supported and keeps S-bar <= tau_m, with its own S and length (docs/method.md §9 (b))."""
        cfg, res = self.cfg, self.grid.resolution_m
        redo = np.flatnonzero(~ok)
        traced = trace_paths(
            [dense_rc[j] for j in redo], slp, dp, step_px=cfg.trace_step_m / res,
            half_width_px=cfg.trace_half_width_m / res, min_radius_px=MIN_RADIUS_M / res,
            half_bins=cfg.support_half_bins,
        )  # fmt: skip
        traced = self._polylines(traced, slp, dp)
        s, ln = self._score(traced, costs)
        good = self._supported_paths(traced, dp) & (s <= cfg.max_nll_per_m * ln)
        polylines, ok, nll, length = list(polylines), ok.copy(), nll.copy(), length.copy()
        for j, xy, g, sj, lj in zip(redo, traced, good, s, ln, strict=True):
            if g:
                polylines[j], ok[j], nll[j], length[j] = xy, True, sj, lj
        log.debug("re-traced %d unsupported paths, %d now supported", len(redo), int(good.sum()))
        return polylines, ok, nll, length

    def _supported_paths(self, polylines_m: list[np.ndarray], dp: np.ndarray) -> np.ndarray:
        """(K,) bool: no stretch of a path (K_i, 2) m longer than max_unsupported_m lacks DP support (support.py)."""
        if not polylines_m:
            return np.zeros(0, dtype=bool)
        step_m = self.grid.resolution_m  # ~1 px, as unsupported_m wants
        rc = pointwise(self._to_pixel, [resample(xy, step_m) for xy in polylines_m])
        t = max(len(p) for p in rc)
        # padded by repeating the last vertex: zero-length segments add no length to any stretch
        padded = np.stack([np.concatenate([p, np.repeat(p[-1:], t - len(p), axis=0)]) for p in rc])
        return unsupported_m(padded, dp, self.cfg.support_half_bins, step_m) <= self.cfg.max_unsupported_m

    def _polylines(self, dense_rc, slp: np.ndarray, dp: np.ndarray) -> list[np.ndarray]:
        """(K_i, 2) sample-frame metres every edge_step_m of the kept curves (K of (T_i, 2) px), moved
        onto their lanes (ours, ridge.py)."""
        cfg, res = self.cfg, self.grid.resolution_m
        xy = [resample(p, cfg.edge_step_m) for p in pointwise(self._to_metric, list(dense_rc))]
        if cfg.ridge_iterations == 0:
            return xy
        rc = snap_to_ridge(
            pointwise(self._to_pixel, xy), slp, dp, half_width_px=cfg.ridge_half_width_m / res,
            smooth_px=cfg.ridge_smooth_m / res, iterations=cfg.ridge_iterations, half_bins=cfg.support_half_bins,
        )  # fmt: skip
        return [resample(p, cfg.edge_step_m) for p in pointwise(self._to_metric, rc)]

    def _supported(self, border: BorderPoints, dp: np.ndarray) -> BorderPoints:
        """Ours: only border points whose DP supports some heading into (entries) or out of (exits) the frame.

        A flat DP passes docs/method.md §9's direction test everywhere (half the mass, 0.5 > 0.4), so an
        uninformed field makes every strip cell an entry and an exit; no path from a point without
        direction support could be kept (support.py: more mass within +-k bins of a heading than a
        uniform pmf, at the cell or a neighbour), and searching their thousands of pairs took
        seconds per field.
        """
        return BorderPoints(
            entries_rc=border.entries_rc[self._supports(border.entries_rc, dp, inward=True)],
            exits_rc=border.exits_rc[self._supports(border.exits_rc, dp, inward=False)],
        )

    def _supports(self, rc: np.ndarray, dp: np.ndarray, *, inward: bool) -> np.ndarray:
        """(K,) bool: the DP at cells rc (K, 2) or a neighbour supports a heading into (out of) the frame."""
        bins, n = dp.shape[0], dp.shape[1]
        k = self.cfg.support_half_bins
        cells = np.clip(np.rint(rc).astype(int), 0, n - 1)
        to_centre = pixel_heading((n - 1) / 2 - rc)  # (K,)
        half = (np.cos(bin_centres(bins)[:, None] - to_centre[None, :]) > 0) == inward  # (M, K)
        ok = np.zeros(len(rc), dtype=bool)
        for dr, dc in itertools.product((-1, 0, 1), repeat=2):
            w = dp[:, np.clip(cells[:, 0] + dr, 0, n - 1), np.clip(cells[:, 1] + dc, 0, n - 1)]  # (M, K)
            window = sum(np.roll(w, s, axis=0) for s in range(-k, k + 1))  # mass within +-k bins of each bin
            ok |= (np.where(half, window, 0.0) > (2 * k + 1) / bins + _SUPPORT_TOL).any(axis=0)
        return ok

    def _drop_lane_changes(self, paths: list[LanePath]) -> list[LanePath]:
        """Ours: of paths into one exit from entries within lane_change_m, or from one entry to exits within
        fan_out_m, keep the lowest S-bar.

        The two differ because one lane may feed the two lanes of the road it turns into, or fork into a
        turn lane beside itself (a 4 m rule on that side too cost the GT-field four-ways of a grid drive
        IoU); two entry lanes into one exit lane are rare, and that is how a lane switch
        at a crossing shows (tests/test_lanes_fit.py, spurious turns).
        """
        cfg = self.cfg
        order = sorted(range(len(paths)), key=lambda i: paths[i].nll_per_m)
        kept: list[int] = []
        for i in order:
            p = paths[i]
            clash = any(
                (p.entry == paths[j].entry and _close(p.xy_m[-1], paths[j].xy_m[-1], cfg.fan_out_m))
                or (p.exit == paths[j].exit and _close(p.xy_m[0], paths[j].xy_m[0], cfg.lane_change_m))
                for j in kept
            )
            if not clash:
                kept.append(i)
        return [paths[i] for i in sorted(kept)]

    def _u_turns(self, a: np.ndarray, b: np.ndarray, ha: np.ndarray, hb: np.ndarray) -> np.ndarray:
        """(K,) paths from a to b (K, 2 px) with end headings ha, hb (K, 2 px) that leave through the
        border side they came in by, turning back (u-turns between neighbouring lanes)."""
        n = self.grid.size_px - 1
        side_a = np.argmin([a[:, 0], n - a[:, 0], a[:, 1], n - a[:, 1]], axis=0)
        side_b = np.argmin([b[:, 0], n - b[:, 0], b[:, 1], n - b[:, 1]], axis=0)
        cos = (ha * hb).sum(1) / np.maximum(np.linalg.norm(ha, axis=1) * np.linalg.norm(hb, axis=1), 1e-12)
        return (side_a == side_b) & (cos < np.cos(np.radians(self.cfg.u_turn_angle_deg)))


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
