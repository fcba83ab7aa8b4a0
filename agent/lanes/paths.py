"""The maximum-likelihood path per entry/exit pair, vectorised over pairs x curves x points (docs/method.md §9).

Candidates per pair: the reference's quadratic Beziers through one seeded set of control points
shared by all pairs, plus (ours) cubic Beziers whose end tangents follow the DP at the entry and
exit, which can follow the L shape of a junction turn. A cascade of feasibility checks on growing
subsets of the Bezier samples drops most curves cheaply (a necessary condition, so nothing feasible
is lost). Ours, coarse to fine: on each subset a pair also keeps only its best candidates by a
coarse score (the path integral of the NLL as a Riemann sum over the samples), so only
`coarse_keep` per pair and family are resampled at equal arc length and get the exact S. The best
per pair are checked at <= 1 px spacing in score order until one passes (docs/method.md §9 (a)). Ours:
the winner is then refined by a few rounds of seeded perturbations of its inner control points.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.lanes.config import LaneGraphConfig, PixelParams
from agent.lanes.raster import TWO_PI, Grid

log = logging.getLogger(__name__)

EPS = 1e-24  # inside -log(p + eps) (docs/method.md §9, Pairs and paths)
_FINE_BATCH = 8  # candidates per pair checked at <= 1 px per round, after the best alone
PointsFn = Callable[[int, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True, slots=True)
class FieldCosts:
    """A field prepared for gathers: flat arrays over the (N, N) cells."""

    slp: np.ndarray  # (N*N,) float32, 0 outside F
    dp: np.ndarray  # (M*N*N,) float32 pmf, bin-major
    feasible: np.ndarray  # (N*N,) bool
    n: int
    bins: int
    everywhere: bool  # F is the whole frame: a point inside the frame is feasible


@dataclass(frozen=True, slots=True)
class PairPaths:
    """The best curve of every pair as a cubic control polygon; pairs without one have nll = inf."""

    controls_rc: np.ndarray  # (P, 4, 2) float64 (row, col), full grid; NaN where none
    nll: np.ndarray  # (P,) float64 S, nats
    length_m: np.ndarray  # (P,) float64


def cubic(ctrl: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., T, 2) points of the cubic Bezier with (..., 4, 2) control polygons at parameters t (T,)."""
    basis = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3])  # (4, T)
    return np.swapaxes(np.swapaxes(ctrl, -1, -2) @ basis, -1, -2)


def quadratic_as_cubic(p0: np.ndarray, c: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """(..., 4, 2): the quadratic Bezier (P0, C, P2) as the cubic (P0, (P0 + 2C)/3, (2C + P2)/3, P2)."""
    return np.stack([p0, (p0 + 2 * c) / 3, (2 * c + p2) / 3, p2], axis=-2)


class PathSearch:
    """Scores every candidate curve of every pair on a field and keeps the best per pair."""

    def __init__(self, cfg: LaneGraphConfig, grid: Grid) -> None:
        self._cfg, self._grid = cfg, grid
        px = PixelParams.of(cfg, grid)
        rng = np.random.default_rng(cfg.seed)
        centre = grid.size_px / 2 - 0.5
        c = rng.normal(centre, px.sigma_px, size=(cfg.control_points, 2))
        self.control_rc = c[np.all((c >= 0) & (c <= grid.size_px - 1), axis=1)]  # discarded, not redrawn
        self._jitter = rng.normal(size=(cfg.refine_samples, 2, 2))
        t = np.linspace(0.0, 1.0, cfg.bezier_steps)
        # cascade of t subsets; the last one also tabulates the arc length (chord sag < 5 cm at R >= 6 m)
        sizes = sorted({min(4, cfg.arc_samples), min(10, cfg.arc_samples), cfg.arc_samples})
        self._t = [t[np.unique(np.round(np.linspace(0, len(t) - 1, k)).astype(int))] for k in sizes]
        self._ctrl = [
            [(2 * u * (1 - u) * self.control_rc[:, i : i + 1]).astype(np.float32) for i in (0, 1)]
            for u in self._t
        ]
        self._basis = [
            np.stack([(1 - u) ** 3, 3 * u * (1 - u) ** 2, 3 * u**2 * (1 - u), u**3]).astype(np.float32)
            for u in self._t
        ]
        h = (np.arange(cfg.tangent_handles) + 1) / max(cfg.tangent_handles, 1)
        self._handles = np.stack(np.meshgrid(h, h, indexing="ij"), axis=-1).reshape(-1, 2)  # (H, 2) a/D, b/D
        self._chunk = max(1, int(cfg.chunk_mib * 2**20 / (cfg.arc_samples * 4 * 12)))
        self._step_px = np.float32(cfg.resample_step_m / grid.resolution_m)

    def search(
        self, p0: np.ndarray, p3: np.ndarray, u0: np.ndarray, u3: np.ndarray, costs: FieldCosts
    ) -> PairPaths:
        """Best curve per pair: entries P0 (P, 2), exits P3 (P, 2), unit headings u0, u3 (P, 2), pixels."""
        quad = self._quadratic(p0, p3, costs)
        cands = [quad]
        if len(self._handles):
            d = np.linalg.norm(p3 - p0, axis=1, keepdims=True)
            a, b = self._handles[:, 0][None, :, None], self._handles[:, 1][None, :, None]
            inner = np.stack(
                [p0[:, None] + a * d[:, None] * u0[:, None], p3[:, None] - b * d[:, None] * u3[:, None]], 2
            )
            pair = np.repeat(np.arange(len(p0)), len(self._handles))
            cands.append(self._explicit(p0, p3, pair, inner.reshape(-1, 2, 2), costs, self._cfg.coarse_keep))
        best = self._pick(p0, p3, _concat(cands), costs)
        for sigma_m in self._cfg.refine_sigmas_m:
            best = self._refine(p0, p3, best, sigma_m / self._grid.resolution_m, costs)
        log.debug("path search: %d pairs, %d quadratic curves scored", len(p0), len(quad[0]))
        return best

    def _quadratic(self, p0, p3, costs: FieldCosts) -> tuple[np.ndarray, ...]:
        """The reference family: every pair with every shared control point (gathers, no products)."""
        n_ctrl = len(self.control_rc)
        terms = [
            [((1 - u) ** 2 * p0[:, i : i + 1] + u**2 * p3[:, i : i + 1]).astype(np.float32) for i in (0, 1)]
            for u in self._t
        ]

        def points(level: int, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            pi, si = idx // n_ctrl, idx % n_ctrl
            (pr, pc), (cr, cc) = terms[level], self._ctrl[level]
            return pr[pi] + cr[si], pc[pi] + cc[si]

        owner = np.arange(len(p0) * n_ctrl) // n_ctrl
        idx, scores, lengths = self._cascade(owner, points, costs, self._cfg.coarse_keep, inside=True)
        pi, c = idx // n_ctrl, self.control_rc[idx % n_ctrl]
        inner = quadratic_as_cubic(p0[pi], c, p3[pi])[:, 1:3]
        return pi, inner, scores, lengths

    def _explicit(
        self, p0, p3, pair: np.ndarray, inner: np.ndarray, costs: FieldCosts, keep: int
    ) -> tuple[np.ndarray, ...]:
        """Cubic candidates given by their inner control points (K, 2, 2), one product per level."""
        ctrl = np.concatenate([p0[pair][:, None], inner, p3[pair][:, None]], axis=1).astype(np.float32)

        def points(level: int, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return ctrl[idx, :, 0] @ self._basis[level], ctrl[idx, :, 1] @ self._basis[level]

        idx, scores, lengths = self._cascade(pair, points, costs, keep)
        return pair[idx], inner[idx], scores, lengths

    def _cascade(
        self, owner: np.ndarray, points: PointsFn, costs: FieldCosts, keep: int, *, inside: bool = False
    ) -> tuple[np.ndarray, ...]:
        """Indices of the candidates (pair `owner` (K,)) feasible on every t subset, with S and length (m).

        Ours, coarse to fine: after each subset but the last, a pair keeps only its best candidates
        by the coarse score on that subset, `keep` before the last subset and 4x as many per
        coarser one; only those reach the exact S. `inside`: every point is known to lie in the
        frame (quadratics: the convex hull property).
        """
        feasible = _in_f if inside else _all_feasible
        idx, last = np.arange(len(owner)), len(self._t) - 1
        for level in range(last):
            level_keep = keep * 4 ** (last - 1 - level)
            rank = level_keep < np.bincount(owner[idx]).max(initial=0)
            ok, coarse = np.empty(len(idx), bool), np.empty(len(idx), np.float32)
            for sl in self._chunks(len(idx)):
                r, c = points(level, idx[sl])
                good = ok[sl] = feasible(r, c, costs)
                if rank:
                    coarse[sl][good] = coarse_score(r[good], c[good], costs, self._step_px)
            idx = idx[ok]
            if rank:
                idx = idx[_best_per_group(owner[idx], coarse[ok], level_keep)]
        ok, scores, lengths = np.empty(len(idx), bool), np.empty(len(idx)), np.empty(len(idx))
        for sl in self._chunks(len(idx)):
            r, c = points(last, idx[sl])
            good = ok[sl] = feasible(r, c, costs)
            scores[sl][good], lengths[sl][good] = self._score(r[good], c[good], costs)
        return idx[ok], scores[ok], lengths[ok]

    def _chunks(self, n: int) -> list[slice]:
        return [slice(lo, lo + self._chunk) for lo in range(0, n, self._chunk)]

    def _score(self, r: np.ndarray, c: np.ndarray, costs: FieldCosts) -> tuple[np.ndarray, np.ndarray]:
        """S and length (m) of (K, T) Bezier samples resampled at equal arc length (docs/method.md §9)."""
        qr, qc, valid, length_px = resample_equal_arc(
            r, c, self._grid.resolution_m, self._cfg.resample_step_m
        )
        return score_points(qr, qc, valid, costs), length_px * self._grid.resolution_m

    def _refine(self, p0, p3, best: PairPaths, sigma_px: float, costs: FieldCosts) -> PairPaths:
        """One round of seeded perturbations of each winner's inner control points; never worse."""
        has = np.flatnonzero(np.isfinite(best.nll))
        inner = best.controls_rc[has][:, None, 1:3] + sigma_px * self._jitter[None]
        inner = np.clip(inner.reshape(-1, 2, 2), 0, self._grid.size_px - 1)
        pair = np.repeat(has, self._jitter.shape[0])
        moved = self._pick(p0, p3, self._explicit(p0, p3, pair, inner, costs, self._cfg.coarse_keep), costs)
        better = moved.nll < best.nll
        return PairPaths(
            controls_rc=np.where(better[:, None, None], moved.controls_rc, best.controls_rc),
            nll=np.where(better, moved.nll, best.nll),
            length_m=np.where(better, moved.length_m, best.length_m),
        )

    def _pick(self, p0, p3, cands: tuple[np.ndarray, ...], costs: FieldCosts) -> PairPaths:
        """Walk each pair's candidates in score order until one is feasible at <= 1 px spacing."""
        pair, inner, scores, lengths = cands
        n_pairs = len(p0)
        order = np.lexsort((scores, pair))
        order = order[np.isfinite(scores[order])]
        pair, inner, scores, lengths = pair[order], inner[order], scores[order], lengths[order]
        first = np.searchsorted(pair, np.arange(n_pairs))
        count = np.searchsorted(pair, np.arange(n_pairs), side="right") - first
        best = np.full(n_pairs, -1)
        rank, batch = 0, 1  # the best usually passes: try it alone, then the next ones in batches
        while rank < count.max(initial=0):
            todo = np.flatnonzero((best < 0) & (count > rank))
            if len(todo) == 0:
                break
            offs = np.arange(rank, rank + batch)
            owner = np.repeat(todo, batch)
            sel = np.tile(offs, len(todo)) < count[owner]
            owner, idx = owner[sel], (first[owner] + np.tile(offs, len(todo)))[sel]
            ctrl = np.concatenate([p0[owner][:, None], inner[idx], p3[owner][:, None]], axis=1)
            ok = _fine_feasible(ctrl, costs)
            for o, i in zip(owner[ok][::-1], idx[ok][::-1], strict=True):  # lowest S wins per pair
                best[o] = i
            rank, batch = rank + batch, _FINE_BATCH
        has = best >= 0
        controls = np.full((n_pairs, 4, 2), np.nan)
        nll, length = np.full(n_pairs, np.inf), np.zeros(n_pairs)
        controls[has] = np.concatenate([p0[has][:, None], inner[best[has]], p3[has][:, None]], axis=1)
        nll[has], length[has] = scores[best[has]], lengths[best[has]]
        return PairPaths(controls_rc=controls, nll=nll, length_m=length)


def _concat(cands: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...]:
    return tuple(np.concatenate(parts) for parts in zip(*cands, strict=True))


def _fine_feasible(ctrl: np.ndarray, costs: FieldCosts) -> np.ndarray:
    """Feasibility of (K, 4, 2) cubics at <= 1 px spacing: |B'(t)| <= 3 max |P_i+1 - P_i| px per unit t.

    Each curve gets its own number of samples; all samples go through one flat gather. Where F is the
    whole frame, a curve whose control polygon lies in the frame does too (convex hull): only the
    others are sampled.
    """
    if len(ctrl) == 0:
        return np.zeros(0, dtype=bool)
    if not costs.everywhere:
        return _sampled_feasible(ctrl, costs)
    ok = ((ctrl >= 0) & (ctrl <= costs.n - 1)).all(axis=(1, 2))  # in the frame with its control polygon
    rest = np.flatnonzero(~ok)
    if len(rest):
        ok[rest] = _sampled_feasible(ctrl[rest], costs)
    return ok


def _sampled_feasible(ctrl: np.ndarray, costs: FieldCosts) -> np.ndarray:
    """_fine_feasible of (K >= 1, 4, 2) cubics from their samples."""
    steps = np.ceil(3 * np.linalg.norm(np.diff(ctrl, axis=1), axis=2).max(axis=1)).astype(np.int64) + 2
    owner = np.repeat(np.arange(len(ctrl)), steps)
    start = np.cumsum(steps) - steps
    t = (np.arange(len(owner)) - start[owner]) / (steps[owner] - 1)
    basis = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3], axis=1)  # (S, 4)
    pts = np.einsum("sk,skd->sd", basis, ctrl[owner])
    ok = _all_feasible(pts[:, 0:1], pts[:, 1:2], costs)
    return np.logical_and.reduceat(ok, start)


def _cells(r: np.ndarray, c: np.ndarray, n: int) -> np.ndarray:
    """Flat cell index of pixel coordinates in [0, N - 1] (truncation of x + 0.5 rounds)."""
    return (r + 0.5).astype(np.int32) * n + (c + 0.5).astype(np.int32)


def _in_f(r: np.ndarray, c: np.ndarray, costs: FieldCosts) -> np.ndarray:
    """(K,) True where every one of the (K, T) points, all inside the frame, lies in F."""
    if costs.everywhere:
        return np.ones(r.shape[0], dtype=bool)
    return costs.feasible[_cells(r, c, costs.n)].all(axis=-1)


def _all_feasible(r: np.ndarray, c: np.ndarray, costs: FieldCosts) -> np.ndarray:
    """(K,) True where every one of the (K, T) points lies in F (and inside the frame)."""
    inside = ((r > -0.5) & (r < costs.n - 0.5) & (c > -0.5) & (c < costs.n - 0.5)).all(axis=-1)
    if costs.everywhere:
        return inside
    cells = _cells(np.clip(r, 0, costs.n - 1), np.clip(c, 0, costs.n - 1), costs.n)
    return inside & costs.feasible[cells].all(axis=-1)


def coarse_score(r: np.ndarray, c: np.ndarray, costs: FieldCosts, step_px: float) -> np.ndarray:
    """(K,) float32 estimate of S from (K, T) Bezier samples: the path integral of the per-point NLL
    as a Riemann sum over the samples, one score point per `step_px` of length (ours, coarse to fine)."""
    dr, dc = np.diff(r, axis=1), np.diff(c, axis=1)
    weight = np.sqrt(dr * dr + dc * dc) * (1 / step_px)  # score points per segment
    cell = _cells(r[:, :-1], c[:, :-1], costs.n)
    p = costs.slp[cell] * costs.dp[_bin_of(dr, dc, costs.bins) * (costs.n * costs.n) + cell]
    return -(weight * np.log(p + np.float32(EPS))).sum(axis=1)


def _bin_of(d_row: np.ndarray, d_col: np.ndarray, bins: int) -> np.ndarray:
    """int32 bin b(theta) of pixel increments (docs/method.md §4): floor(theta / Delta + M), less M past M."""
    b = (np.arctan2(-d_row, d_col) * np.float32(bins / TWO_PI) + np.float32(bins)).astype(np.int32)
    return np.where(b >= bins, b - bins, b)


def _best_per_group(group: np.ndarray, score: np.ndarray, k: int) -> np.ndarray:
    """Indices of the (at most) k lowest scores of every group, in ascending index order."""
    if len(group) == 0:
        return np.zeros(0, np.int64)
    key = score.astype(np.float64)
    order = np.argsort(key + group * (key.max() - key.min() + 1.0))  # by group, then score
    g = group[order]
    starts = np.flatnonzero(np.concatenate([[True], g[1:] != g[:-1]]))
    first = np.repeat(starts, np.diff(np.append(starts, len(g))))  # start of each element's group in that order
    return np.sort(order[np.arange(len(g)) - first < k])


def resample_equal_arc(
    r: np.ndarray, c: np.ndarray, resolution_m: float, step_m: float
) -> tuple[np.ndarray, ...]:
    """(K, T) polylines (rows r, cols c) -> points at equal arc length, n = max(2, floor(L / step)) each.

    Returns (K, n_max) rows, cols, validity mask and the (K,) lengths in px. The segment of each
    target comes from counting polyline vertices below it (one bincount), not a per-row search.
    """
    k, t = r.shape
    dr, dc = np.diff(r, axis=1), np.diff(c, axis=1)
    cum = np.zeros((k, t), dtype=np.float32)
    np.cumsum(np.sqrt(dr * dr + dc * dc), axis=1, out=cum[:, 1:])
    length = cum[:, -1].astype(np.float64)
    n = np.maximum(2, np.floor(length * resolution_m / step_m).astype(np.int64))
    n_max = int(n.max()) if k else 2
    spacing = (length / (n - 1)).astype(np.float32)
    # first target j with j * spacing >= cum[i], per vertex i >= 1; counting them gives each target's segment
    jstart = np.ceil(cum[:, 1:] * (1 / np.maximum(spacing, 1e-6))[:, None] - 1e-4).astype(np.int64)
    np.minimum(jstart, n_max, out=jstart)
    jstart += (np.arange(k) * (n_max + 1))[:, None]
    seg = np.bincount(jstart.ravel(), minlength=k * (n_max + 1)).reshape(k, n_max + 1)
    seg = np.minimum(np.cumsum(seg, axis=1)[:, :n_max], t - 2)
    flat = seg + (np.arange(k) * t)[:, None]  # into (K, T) arrays
    flat_d = seg + (np.arange(k) * (t - 1))[:, None]  # into (K, T - 1) arrays
    seglen = np.diff(cum, axis=1).ravel()
    s = np.arange(n_max, dtype=np.float32)[None, :] * spacing[:, None]
    frac = np.clip((s - cum.ravel()[flat]) / np.maximum(seglen[flat_d], 1e-6), 0.0, 1.0)
    qr = r.ravel()[flat] + frac * dr.ravel()[flat_d]
    qc = c.ravel()[flat] + frac * dc.ravel()[flat_d]
    valid = np.arange(n_max)[None, :] < n[:, None]
    return qr, qc, valid, length


def score_points(qr: np.ndarray, qc: np.ndarray, valid: np.ndarray, costs: FieldCosts) -> np.ndarray:
    """S of (K, n) resampled points: SLP NLL over unique cells + DP NLL per segment (docs/method.md §9)."""
    flat = np.where(valid, _cells(qr, qc, costs.n), -1)
    srt = np.sort(flat, axis=1)
    unique = (srt >= 0) & np.concatenate([np.ones_like(srt[:, :1], bool), srt[:, 1:] != srt[:, :-1]], axis=1)
    slp_nll = np.where(unique, -np.log(costs.slp[np.maximum(srt, 0)] + np.float32(EPS)), 0.0).sum(1)
    bins = _bin_of(np.diff(qr, axis=1), np.diff(qc, axis=1), costs.bins)  # heading of p_i -> p_i+1
    w = costs.dp[bins * (costs.n * costs.n) + np.maximum(flat[:, :-1], 0)]
    dp_nll = np.where(valid[:, 1:], -np.log(w + np.float32(EPS)), 0.0).sum(1)
    return slp_nll.astype(np.float64) + dp_nll
