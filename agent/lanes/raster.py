"""The sample grid, its one metric <-> pixel conversion, and the label rasterisers (docs/method.md §1, 3, 4).

Pixel coordinates are float (row, col) with integer values at cell centres, so `np.rint` gives the
cell. Sample-frame metres are (x right, y up = heading at t_s); the ego sits at the grid centre.
Everything here is numpy + opencv: per polyline or per segment at most, never per pixel.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import shapely

log = logging.getLogger(__name__)

TWO_PI = 2.0 * np.pi
ANGLE_STEPS = 3600  # von Mises lookup resolution: 0.1 deg (docs/method.md §4)
DIRECTION_BINS = 36  # M direction bins of the DP histogram, 10 deg each (docs/method.md §4)
KAPPA = 88.0  # von Mises concentration of the directional target, sigma ~ 6.1 deg (docs/method.md §4)
DIRECTION_WIDTH_PX = 2  # direction labels: segments 2 px wide ... (docs/method.md §3)
DIRECTION_DISC_PX = 2  # ... and a disc of radius 2 px at interior vertices


@dataclass(frozen=True, slots=True)
class Grid:
    """A square sample grid centred on the ego (docs/method.md §1)."""

    size_px: int = 256  # N
    resolution_m: float = 0.2  # s, m/px

    @property
    def extent_m(self) -> float:
        """Side of the frame in metres."""
        return self.size_px * self.resolution_m


# the heading-up sample frame (x right, y ahead) in the ego frame (x ahead, y left): a -90 deg turn
_T_EGO_GRID = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def T_world_grid(T_world_ego: np.ndarray) -> np.ndarray:
    """(4, 4) pose of the heading-up sample frame from the ego pose at t_s (docs/method.md §1).

    Samples, fields and the inference carry the ego pose (x along the heading, yaw psi) as their
    `T_world_sample`; the sample frame's metres are (x, y) = R(pi/2 - psi)(p - p_e), x right and y
    ahead, so the sample frame sits in the world at R(psi - pi/2) (the other sign misplaces the lane map).
    """
    return np.asarray(T_world_ego, dtype=np.float64) @ _T_EGO_GRID


def metric_to_pixel(xy_m: np.ndarray, grid: Grid) -> np.ndarray:
    """(K, 2) sample-frame metres -> (K, 2) float (row, col): the one y/row conversion (docs/method.md §1)."""
    xy = np.asarray(xy_m, dtype=np.float64)
    half = grid.size_px / 2.0
    col = xy[..., 0] / grid.resolution_m + half - 0.5
    row = half - 0.5 - xy[..., 1] / grid.resolution_m
    return np.stack([row, col], axis=-1)


def pixel_to_metric(rc: np.ndarray, grid: Grid) -> np.ndarray:
    """(K, 2) float (row, col) -> (K, 2) sample-frame metres; the inverse of `metric_to_pixel`."""
    rc = np.asarray(rc, dtype=np.float64)
    half = grid.size_px / 2.0
    x = (rc[..., 1] + 0.5 - half) * grid.resolution_m
    y = (half - 0.5 - rc[..., 0]) * grid.resolution_m
    return np.stack([x, y], axis=-1)


def heading_to_bin(theta_rad: np.ndarray, bins: int = DIRECTION_BINS) -> np.ndarray:
    """b(theta) = floor(theta / Delta) mod M, bin k covering [k Delta, (k+1) Delta) (docs/method.md §4)."""
    theta = np.mod(np.asarray(theta_rad, dtype=np.float64), TWO_PI)
    return np.floor(theta / (TWO_PI / bins)).astype(np.int64) % bins


def bin_centres(bins: int = DIRECTION_BINS) -> np.ndarray:
    """(M,) bin centres c_k = (k + 0.5) Delta, rad; never linspace(0, 2 pi, M) (docs/method.md §13)."""
    return (np.arange(bins) + 0.5) * (TWO_PI / bins)


def pixel_heading(d_rc: np.ndarray) -> np.ndarray:
    """Headings (rad, [0, 2 pi)) of (..., 2) pixel increments: atan2(-d_row, d_col) (docs/method.md §1)."""
    return np.mod(np.arctan2(-d_rc[..., 0], d_rc[..., 1]), TWO_PI)


@lru_cache(maxsize=8)
def von_mises_table(kappa: float = KAPPA, bins: int = DIRECTION_BINS) -> np.ndarray:
    """(3600, M) float32: v_k = exp(kappa (cos(c_k - theta_q) - 1)) for theta_q = q * 0.1 deg."""
    theta = np.arange(ANGLE_STEPS) * (TWO_PI / ANGLE_STEPS)
    table = np.exp(kappa * (np.cos(bin_centres(bins)[None, :] - theta[:, None]) - 1.0)).astype(np.float32)
    table.setflags(write=False)
    return table


def crop_polylines(polylines_m: Sequence[np.ndarray], grid: Grid) -> list[np.ndarray]:
    """Sample-frame polylines -> (K, 2) float pixel pieces cut exactly at the frame edge (docs/method.md §3)."""
    keep = [np.asarray(p, dtype=np.float64) for p in polylines_m if len(p) >= 2]
    if not keep:
        return []
    rc = metric_to_pixel(np.concatenate(keep), grid)
    index = np.repeat(np.arange(len(keep)), [len(p) for p in keep])
    lines = shapely.linestrings(rc[:, ::-1], indices=index)  # shapely (x, y) = (col, row)
    edge = grid.size_px - 0.5
    parts = shapely.get_parts(shapely.clip_by_rect(lines, -0.5, -0.5, edge, edge))
    parts = parts[~shapely.is_empty(parts) & (shapely.get_type_id(parts) == 1)]
    coords, owner = shapely.get_coordinates(parts, return_index=True)
    splits = np.flatnonzero(np.diff(owner)) + 1
    return [c[:, ::-1] for c in np.split(coords, splits) if len(c) >= 2]


def integer_vertices(rc: np.ndarray, grid: Grid) -> np.ndarray:
    """(K, 2) int32 cells of a cropped polyline with consecutive duplicates dropped (docs/method.md §3)."""
    cells = np.clip(np.rint(rc), 0, grid.size_px - 1).astype(np.int32)
    keep = np.ones(len(cells), dtype=bool)
    keep[1:] = np.any(cells[1:] != cells[:-1], axis=1)
    return cells[keep]


def _cv_points(cells: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(cells[:, ::-1]).reshape(-1, 1, 2)  # opencv wants (x = col, y = row)


def draw_polylines(polylines_m: Sequence[np.ndarray], grid: Grid, *, width_px: int) -> np.ndarray:
    """(N, N) bool: the polylines drawn `width_px` wide (predicted edges for IoU, docs/method.md §10)."""
    img = np.zeros((grid.size_px, grid.size_px), dtype=np.uint8)
    pts = [_cv_points(integer_vertices(p, grid)) for p in crop_polylines(polylines_m, grid)]
    if pts:
        cv2.polylines(img, pts, isClosed=False, color=1, thickness=width_px)
    return img.astype(bool)


def slp_label(
    polylines_m: Sequence[np.ndarray], grid: Grid, *, line_px: int = 1, dilate_px: int = 1
) -> np.ndarray:
    """(N, N) uint8 {0, 1} SLP label: 1-px lines, then a (2 dilate_px + 1)^2 dilation (docs/method.md §3)."""
    img = draw_polylines(polylines_m, grid, width_px=line_px).astype(np.uint8)
    if dilate_px > 0:
        img = cv2.dilate(img, np.ones((2 * dilate_px + 1,) * 2, np.uint8))
    return img


def direction_target(
    polylines_m: Sequence[np.ndarray],
    grid: Grid,
    *,
    width_px: int = DIRECTION_WIDTH_PX,
    disc_px: int = DIRECTION_DISC_PX,
    kappa: float = KAPPA,
    bins: int = DIRECTION_BINS,
) -> tuple[np.ndarray, np.ndarray]:
    """Directional target (docs/method.md §3-4): w (M, N, N) float32 pmf on labelled cells, mask L (N, N) bool.

    Each polyline adds at most one angle per cell (segments `width_px` wide, interior vertices a disc
    of radius `disc_px` with the circular mean of the adjacent headings); polylines combine by
    element-wise max of their von Mises vectors, then each labelled cell is normalised to a pmf.
    """
    n = grid.size_px
    table = von_mises_table(float(kappa), bins)
    angle_q = np.empty((n, n), dtype=np.int32)
    drawn = []
    for rc in crop_polylines(polylines_m, grid):
        cells = integer_vertices(rc, grid)
        if len(cells) >= 2:
            drawn.append(draw_angles(angle_q, cells, width_px, disc_px))
    # the von Mises vectors of the drawn cells only, a few % of the frame
    labelled = np.unique(np.concatenate([flat for flat, _ in drawn])) if drawn else np.zeros(0, np.int64)
    v = np.zeros((len(labelled), bins), dtype=np.float32)
    for flat, q in drawn:
        at = np.searchsorted(labelled, flat)
        v[at] = np.maximum(v[at], table[q])
    keep = v.any(axis=1)
    w = np.zeros((bins, n * n), dtype=np.float32)
    w[:, labelled[keep]] = (v[keep] / v[keep].sum(axis=1, keepdims=True)).T
    mask = np.zeros(n * n, dtype=bool)
    mask[labelled[keep]] = True
    return w.reshape(bins, n, n), mask.reshape(n, n)


def draw_angles(
    img: np.ndarray, cells: np.ndarray, width_px: int, disc_px: int
) -> tuple[np.ndarray, np.ndarray]:
    """Draw one polyline's quantised segment headings into `img`; return (flat cells, angle indices)."""
    img.fill(-1)
    theta = pixel_heading(np.diff(cells, axis=0).astype(np.float64))
    q_seg = np.rint(theta / TWO_PI * ANGLE_STEPS).astype(np.int32) % ANGLE_STEPS
    pts = cells[:, ::-1].tolist()
    for i, q in enumerate(q_seg.tolist()):
        cv2.line(img, pts[i], pts[i + 1], q, thickness=width_px)
    if disc_px > 0 and len(cells) > 2:
        mean = np.arctan2(np.sin(theta[:-1]) + np.sin(theta[1:]), np.cos(theta[:-1]) + np.cos(theta[1:]))
        q_vtx = np.rint(np.mod(mean, TWO_PI) / TWO_PI * ANGLE_STEPS).astype(np.int32) % ANGLE_STEPS
        for p, q in zip(pts[1:-1], q_vtx.tolist(), strict=True):
            cv2.circle(img, p, disc_px, q, thickness=-1)
    flat = np.flatnonzero(img.ravel() >= 0)
    return flat, img.ravel()[flat]
