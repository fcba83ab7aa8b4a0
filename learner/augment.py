"""Online training augmentation: one geometric draw T per sample, applied to dense maps and polylines alike.

docs/method.md §8. T maps *output* grid indices to *source* grid indices in four steps: the
separable quadratic warp f per axis, then zoom, rotation and translation. Dense maps use it
backward (cv2.remap); polylines use its exact inverse forward, so both land on the same index axes.
Indices are continuous (row, col) with cell centres at integers, as cv2 uses them; polylines are
converted from metres by the caller (the one conversion point, agent/lanes/raster.py).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from agent.perception.bev.input import CAMERA, EPS, INTENSITY, UNOBSERVED
from learner.config import AugmentConfig

log = logging.getLogger(__name__)

DENSIFY_PX = 0.5  # polylines are densified to this spacing before warping (docs/method.md §8) ...
SIMPLIFY_PX = 0.1  # ... and simplified back to this tolerance after it


@dataclass(frozen=True, slots=True)
class Warp:
    """The quadratic f(x') = a x' + b x'^2 on one axis: f(0) = 0, f(N-1) = N-1, f(centre) = N/2."""

    size_px: int
    a: float = 1.0
    b: float = 0.0

    @classmethod
    def centred_at(cls, size_px: int, centre_px: float) -> Warp:
        """The warp that moves output index `centre_px` (N/2 + d) to the middle N/2 (docs/method.md §8)."""
        n1, w = size_px - 1, centre_px
        a = (size_px / 2 - w * w / n1) / (w * (1 - w / n1))
        return cls(size_px, a, (1 - a) / n1)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Output index -> source index. Beyond [0, N-1] f continues linearly, so it stays invertible."""
        n1 = self.size_px - 1
        inside = self.a * x + self.b * x * x
        below = self.a * x
        above = n1 + (self.a + 2 * self.b * n1) * (x - n1)
        return np.where(x < 0, below, np.where(x > n1, above, inside))

    def invert(self, xi: np.ndarray) -> np.ndarray:
        """Source index -> output index, the exact inverse of `apply` (the quadratic formula)."""
        n1 = self.size_px - 1
        if abs(self.b) < 1e-9:
            inside = xi / self.a
        else:
            disc = np.maximum(self.a * self.a + 4 * self.b * xi, 0.0)
            inside = (-self.a + np.sqrt(disc)) / (2 * self.b)
        below = xi / self.a
        above = n1 + (xi - n1) / (self.a + 2 * self.b * n1)
        return np.where(xi < 0, below, np.where(xi > n1, above, inside))


@dataclass(frozen=True, slots=True)
class Sampling:
    """Where each output cell of one draw reads the source grid, relative to the window of source cells it reads."""

    row: np.ndarray  # (N, N) float32 source row of each output cell, minus rows.start
    col: np.ndarray  # (N, N) float32 source col, minus cols.start
    rows: slice  # the source rows and cols read (bilinear's neighbours included), within the source grid
    cols: slice

    def crop(self, maps: np.ndarray) -> np.ndarray:
        """(..., Hs, Ws) source maps -> (..., h, w), the window `remap` reads: decode only that much."""
        return maps[..., self.rows, self.cols]

    def remap(self, window: np.ndarray, fill: np.ndarray | float, *, nearest: bool = False) -> np.ndarray:
        """(C, h, w) maps of the window -> (C, N, N) float32; cells outside the source get `fill` (per channel)."""
        n = self.row.shape[0]
        fills = np.broadcast_to(np.asarray(fill, dtype=np.float64), (window.shape[0],))
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        out = np.empty((window.shape[0], n, n), dtype=np.float32)
        for ch in range(window.shape[0]):
            out[ch] = cv2.remap(
                np.ascontiguousarray(window[ch], dtype=np.float32), self.col, self.row, interp,
                borderMode=cv2.BORDER_CONSTANT, borderValue=float(fills[ch]),
            )
        return out


def _reach(src: np.ndarray, size_px: int) -> slice:
    """The source cells that sampling at `src` reads: bilinear's floor and floor + 1, a cell of margin for cv2's
    1/32 px rounding, clipped to [0, size) yet never empty (cells beyond it read the border fill either way).

    The window starts at an even index: cv2 rounds half to even, so an odd shift would move a nearest cell."""
    lo = min(max(int(np.floor(src.min())) - 1, 0), size_px - 1)
    lo -= lo % 2
    return slice(lo, min(max(int(np.floor(src.max())) + 3, lo + 1), size_px))


@dataclass(frozen=True, slots=True)
class Transform:
    """One geometric draw T from an output grid onto a source grid, both square and centred on the pose."""

    src_size_px: int
    src_resolution_m: float
    out_size_px: int
    out_resolution_m: float
    rotation_rad: float = 0.0  # a source heading theta becomes theta + rotation in the output
    shift_m: tuple[float, float] = (0.0, 0.0)  # output centre in source metres (x right, y up)
    zoom: float = 1.0  # the output view side becomes out_size * out_resolution * zoom metres
    warp_row: Warp | None = None  # None = no warp on that axis
    warp_col: Warp | None = None

    def source_of(self, rc_out: np.ndarray) -> np.ndarray:
        """(K, 2) output (row, col) -> (K, 2) source (row, col): the backward map of the dense remap."""
        rc_out = np.asarray(rc_out, dtype=np.float64)
        return np.stack(self._source(rc_out[:, 0], rc_out[:, 1]), axis=1)

    def _source(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`source_of` on broadcastable output rows and cols: each warp runs on its own axis only."""
        row = self.warp_row.apply(row) if self.warp_row else row
        col = self.warp_col.apply(col) if self.warp_col else col
        c_out, c_src = (self.out_size_px - 1) / 2, (self.src_size_px - 1) / 2
        scale = self.out_resolution_m * self.zoom
        qx, qy = (col - c_out) * scale, (c_out - row) * scale  # view frame, metres
        # p = R(-phi) q + t
        cos, sin = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        px = cos * qx + sin * qy + self.shift_m[0]
        py = -sin * qx + cos * qy + self.shift_m[1]
        return c_src - py / self.src_resolution_m, c_src + px / self.src_resolution_m

    def output_of(self, rc_src: np.ndarray) -> np.ndarray:
        """(K, 2) source (row, col) -> (K, 2) output (row, col): the exact inverse of `source_of`."""
        rc_src = np.asarray(rc_src, dtype=np.float64)
        c_out, c_src = (self.out_size_px - 1) / 2, (self.src_size_px - 1) / 2
        px = (rc_src[:, 1] - c_src) * self.src_resolution_m - self.shift_m[0]
        py = (c_src - rc_src[:, 0]) * self.src_resolution_m - self.shift_m[1]
        # q = R(phi) (p - t)
        cos, sin = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        scale = self.out_resolution_m * self.zoom
        col = c_out + (cos * px - sin * py) / scale
        row = c_out - (sin * px + cos * py) / scale
        row = self.warp_row.invert(row) if self.warp_row else row
        col = self.warp_col.invert(col) if self.warp_col else col
        return np.stack([row, col], axis=1)

    def sampling(self) -> Sampling:
        """Where every output cell reads the source: the backward map of the dense remap, once per draw."""
        axis = np.arange(self.out_size_px, dtype=np.float64)
        map_row, map_col = (m.astype(np.float32) for m in self._source(axis[:, None], axis[None, :]))
        rows, cols = _reach(map_row, self.src_size_px), _reach(map_col, self.src_size_px)
        # float32 minus an integer is exact here, so cv2 reads the very cells it read on the whole grid
        return Sampling(map_row - np.float32(rows.start), map_col - np.float32(cols.start), rows, cols)

    def remap(self, maps: np.ndarray, fill: np.ndarray | float, *, nearest: bool = False) -> np.ndarray:
        """(C, Hs, Ws) source maps -> (C, N, N) float32; cells outside the source get `fill` (per channel).

        Bilinear for r, eps and RGB, `nearest` for counts, masks and the object layer (docs/method.md §8).
        """
        at = self.sampling()
        return at.remap(at.crop(maps), fill, nearest=nearest)

    def polyline(self, rc_src: np.ndarray) -> np.ndarray:
        """(K, 2) source polyline -> (K', 2) output polyline through the images of all K vertices (see `polylines`)."""
        return self.polylines([rc_src])[0]

    def polylines(self, rcs_src: Sequence[np.ndarray]) -> list[np.ndarray]:
        """(K, 2) source polylines -> (K', 2) output polylines through the images of all their vertices.

        Under a warp each segment is densified to <= 0.5 px, mapped, and simplified back to within
        0.1 px (docs/method.md §8): the curve is exact, and the rasteriser does not see a vertex (a disc
        and integer-step headings, docs/method.md §3) every half pixel. Without a warp T is affine and
        maps segments to segments exactly. All polylines go through numpy and shapely at once.
        """
        rcs = [np.asarray(rc, dtype=np.float64).reshape(-1, 2) for rc in rcs_src]
        if not rcs:
            return []
        sizes = [len(rc) for rc in rcs]
        if self.warp_row is None and self.warp_col is None or max(sizes) < 2:
            return np.split(self.output_of(np.concatenate(rcs)), np.cumsum(sizes)[:-1])
        pts = np.concatenate(rcs)
        line_of_pt = np.repeat(np.arange(len(rcs)), sizes)
        starts = line_of_pt[:-1] == line_of_pt[1:]  # a segment per pair of consecutive vertices of one polyline
        a, b, line = pts[:-1][starts], pts[1:][starts], line_of_pt[:-1][starts]
        seg = b - a
        pieces = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / DENSIFY_PX), 1).astype(np.int64)
        # each segment densified on its own, both ends included: a + (b - a) j / pieces, as `densify` does
        owner = np.repeat(np.arange(len(seg)), pieces + 1)
        j = np.arange(len(owner)) - np.repeat(np.cumsum(pieces + 1) - pieces - 1, pieces + 1)
        dense = a[owner] + seg[owner] * (j / pieces[owner])[:, None]
        end = j == pieces[owner]
        dense[end] = b  # the next vertex exactly, not a + (b - a)
        first_seg = np.r_[True, line[1:] != line[:-1]]
        coords, of = simplify(self.output_of(dense), owner, SIMPLIFY_PX)
        # each segment's start repeats the previous end, but for the first segment of a polyline
        joint = np.r_[False, of[1:] != of[:-1]] & ~first_seg[of]
        coords, of_line = coords[~joint], line[of[~joint]]
        out = dict(zip(np.unique(of_line).tolist(), np.split(coords, np.flatnonzero(np.diff(of_line)) + 1),
                       strict=True))
        return [out[k] if len(rc) >= 2 else self.output_of(rc) for k, rc in enumerate(rcs)]


def identity(
    src_size_px: int, src_resolution_m: float, out_size_px: int, out_resolution_m: float
) -> Transform:
    """The unaugmented crop: centred, heading-up, no zoom or warp (evaluation, and training with it off)."""
    return Transform(src_size_px, src_resolution_m, out_size_px, out_resolution_m)


def draw_transform(
    rng: np.random.Generator,
    cfg: AugmentConfig,
    src_size_px: int,
    src_resolution_m: float,
    out_size_px: int,
    out_resolution_m: float,
) -> Transform:
    """One parameter set T per sample, with the draws of docs/method.md §8."""
    n = out_size_px
    rotation = rng.uniform(0.0, 2 * math.pi) if cfg.rotation else 0.0
    radius, direction = rng.uniform(0.0, cfg.translation_max_m), rng.uniform(0.0, 2 * math.pi)
    zoom = 1.0 + float(np.clip(rng.normal(0.0, cfg.zoom_sigma), -cfg.zoom_max, cfg.zoom_max))
    d_max = cfg.warp_max_ratio * n

    def warp() -> Warp | None:
        # clip |g| to d_max, then a random sign: ~32 % of draws land on +-d_max (docs/method.md §8)
        g = rng.normal(cfg.warp_mean_ratio * d_max, d_max) if d_max > 0 else 0.0
        d = min(abs(g), d_max) * rng.choice((-1.0, 1.0))
        return Warp.centred_at(n, n / 2 + d) if d != 0 else None

    return Transform(
        src_size_px, src_resolution_m, out_size_px, out_resolution_m,
        rotation_rad=rotation,
        shift_m=(radius * math.cos(direction), radius * math.sin(direction)),
        zoom=zoom, warp_row=warp(), warp_col=warp(),
    )


def simplify(points: np.ndarray, owner: np.ndarray, tolerance_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Douglas-Peucker of the lines `points` (K, 2) grouped by sorted `owner` (K,) -> (coords, owner) as
    shapely.get_coordinates gives them; a line within the tolerance of its chord becomes its two ends here.

    Plain Douglas-Peucker: each line is one warped segment, a smooth arc that cannot cross itself, where the
    topology-preserving variant's checks (2.5x its cost) changed no vertex. GEOS sees only the lines that bend
    more (a few %): most are flat, and a call per line costs more than the distances of all of them.
    """
    start = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    end = np.r_[start[1:], len(owner)] - 1
    first, last = np.repeat(start, end - start + 1), np.repeat(end, end - start + 1)
    a, ab = points[first], points[last] - points[first]
    len2 = np.maximum((ab * ab).sum(axis=1), 1e-300)
    r = np.clip(((points - a) * ab).sum(axis=1) / len2, 0.0, 1.0)  # distance to the segment, not the line
    dist = np.hypot(*(points - a - r[:, None] * ab).T)
    # a margin for the last bits of rounding: a line that close to the tolerance goes to GEOS
    flat = np.maximum.reduceat(dist, start) < tolerance_px * (1 - 1e-6)
    line_of = np.repeat(np.arange(len(start)), end - start + 1)
    ends = flat[line_of] & ((first == np.arange(len(owner))) | (last == np.arange(len(owner))))
    coords, of = points[ends], owner[ends]
    bent = ~flat[line_of]
    if bent.any():
        ids, local = np.unique(owner[bent], return_inverse=True)
        lines = shapely.simplify(shapely.linestrings(points[bent], indices=local), tolerance_px,
                                 preserve_topology=False)
        more, more_of = shapely.get_coordinates(lines, return_index=True)
        coords, of = np.concatenate([coords, more]), np.concatenate([of, ids[more_of]])
        order = np.argsort(of, kind="stable")  # each line comes whole from one side, its points in order
        coords, of = coords[order], of[order]
    return coords, of


def densify(rc: np.ndarray, spacing_px: float) -> np.ndarray:
    """Insert points along each segment so consecutive points are at most `spacing_px` apart."""
    rc = np.asarray(rc, dtype=np.float64)
    if len(rc) < 2:
        return rc.copy()
    seg = np.diff(rc, axis=0)
    pieces = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / spacing_px), 1).astype(np.int64)
    start = np.repeat(np.arange(len(seg)), pieces)  # segment of each new point
    first = np.repeat(np.cumsum(pieces) - pieces, pieces)  # index of each segment's first new point
    frac = (np.arange(pieces.sum()) - first) / np.repeat(pieces, pieces)
    pts = rc[start] + seg[start] * frac[:, None]
    return np.concatenate([pts, rc[-1:]], axis=0)


def headings(rc: np.ndarray) -> np.ndarray:
    """(K, 2) polyline -> (K-1,) segment headings in [0, 2 pi): atan2(-d row, d col) (docs/method.md §1)."""
    d = np.diff(np.asarray(rc, dtype=np.float64), axis=0)
    return np.mod(np.arctan2(-d[:, 0], d[:, 1]), 2 * math.pi)


# probabilities of sharpen, Gaussian blur + sharpen, box blur + sharpen, scale
_INTENSITY_OPS = np.array([0.30, 0.15, 0.15, 0.40])
_SHARPEN = np.array([[0, -1, 0], [-1, 5, -1], [0, -1, 0]], dtype=np.float32)
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def jitter(bev: np.ndarray, observed: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Photometric augmentation of a (9, N, N) float32 BEV in [0, 1]; the road and ground layers, height and
    density are never touched.

    Intensity, eps and the lidar's intensity under one draw (one lidar's calibration): 1-3 operations, then
    clip; RGB: brightness, contrast, saturation, then a 3-px Gaussian blur; finally unobserved cells get their
    fill values back (docs/method.md §8).
    """
    out = bev.copy()
    both = _jitter_intensity(np.ascontiguousarray(out[[EPS, INTENSITY]].transpose(1, 2, 0)), rng, cfg)  # (N, N, 2)
    out[EPS], out[INTENSITY] = both[..., 0], both[..., 1]
    out[2:5] = _jitter_rgb(out[2:5], observed, rng, cfg)
    np.copyto(out, UNOBSERVED[:, None, None], where=~observed)
    return out


def camera_dropped(rng: np.random.Generator, cfg: AugmentConfig) -> bool:
    """Whether this training sample loses its camera layers (`camera_dropout`); draws nothing when it is 0."""
    return cfg.camera_dropout > 0 and bool(rng.random() < cfg.camera_dropout)


def drop_camera(bev: np.ndarray) -> np.ndarray:
    """A copy of a (9, N, N) BEV with r, eps, R, G, B at their unobserved fill everywhere: what a robot without
    a camera stores (docs/method.md §8, "Ours: camera dropout")."""
    out = bev.copy()
    out[CAMERA] = UNOBSERVED[CAMERA, None, None]
    return out


def _sharpen(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    alpha = rng.uniform(0.0, 1.0)  # blend of the sharpened image into the original
    return (1 - alpha) * x + alpha * cv2.filter2D(x, -1, _SHARPEN, borderType=cv2.BORDER_REPLICATE)


def _jitter_intensity(eps: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """(N, N, C) intensity layers, each under the same draw."""
    for op in rng.choice(4, size=rng.integers(1, 4), p=_INTENSITY_OPS):
        if op == 0:
            eps = _sharpen(eps, rng)
        elif op == 1:
            eps = _sharpen(cv2.GaussianBlur(eps, (3, 3), rng.uniform(0.1, 1.0)), rng)
        elif op == 2:
            eps = _sharpen(cv2.blur(eps, (3, 3)), rng)
        else:
            # ours: symmetric around 1; the reference's factor always darkens (docs/method.md §8)
            lo, hi = cfg.intensity_scale_range
            eps = eps * float(np.clip(rng.normal(1.0, cfg.intensity_scale_sigma), lo, hi))
    return np.clip(eps, 0.0, 1.0)


def _jitter_rgb(
    rgb: np.ndarray, observed: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig
) -> np.ndarray:
    j = cfg.colour_jitter
    brightness, contrast, saturation = rng.uniform(1 - j, 1 + j, size=3)
    rgb = rgb * brightness
    grey = np.tensordot(_LUMA, rgb, axes=1)  # (N, N)
    mean = float(grey[observed].mean()) if observed.any() else 0.0  # contrast about the observed mean
    rgb = (rgb - mean) * contrast + mean
    grey = np.tensordot(_LUMA, rgb, axes=1)
    rgb = np.clip(grey + saturation * (rgb - grey), 0.0, 1.0).astype(np.float32)
    sigma = rng.uniform(0.001, cfg.rgb_blur_sigma_max_px)
    blurred = cv2.GaussianBlur(np.ascontiguousarray(rgb.transpose(1, 2, 0)), (3, 3), sigma)
    return np.clip(blurred.transpose(2, 0, 1), 0.0, 1.0)
