"""Synthetic (x_present, x_full) samples for tests and benchmarks of the world model (docs/method.md §12).

A random road network around the ego: a gently curving main road through the ego, heading up, and
up to two crossing or T-joining side roads, drawn as thick polylines. The ego drives the main road's
right lane; x_present is what lidar saw within a radius of its past poses, x_full adds its next
`future_m` metres. An oncoming car, tracked ahead of the ego, gives a present trajectory in cells
the ego has not seen. Layer values follow docs/method.md §2: a Beta-like road posterior, bright lane
markings, grey asphalt, a per-sample verge colour, flat ground, and the unobserved fill elsewhere.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from agent.lanes.raster import Grid, metric_to_pixel
from agent.perception.bev.map import BevConfig
from learner.augment import UNOBSERVED
from replay.schema import LAYERS, Sample, Trajectory, to_unit_u8

log = logging.getLogger(__name__)

REACH_M = 40.0  # roads and the ego path run this far from the ego, beyond the frame
SPEED_MPS = 8.0
VERGES = np.array([[0.25, 0.45, 0.20], [0.55, 0.50, 0.45], [0.45, 0.35, 0.25]], np.float32)  # RGB in [0, 1]


def _draw(mask: np.ndarray, xy_m: np.ndarray, grid: Grid, width_m: float) -> None:
    rc = np.rint(metric_to_pixel(xy_m, grid)).astype(np.int32)
    thickness = max(1, round(width_m / grid.resolution_m))
    cv2.polylines(mask, [np.ascontiguousarray(rc[:, ::-1]).reshape(-1, 1, 2)], False, 1, thickness)


def _discs(centres_m: np.ndarray, radius_m: float, grid: Grid) -> np.ndarray:
    """(N, N) bool: cells within `radius_m` of any centre."""
    mask = np.zeros((grid.size_px, grid.size_px), np.uint8)
    for r, c in np.rint(metric_to_pixel(centres_m, grid)).astype(np.int32):
        cv2.circle(mask, (int(c), int(r)), max(1, round(radius_m / grid.resolution_m)), 1, -1)
    return mask.astype(bool)


def _track(xy_m: np.ndarray, t_s: np.ndarray, track_id: int, label: str) -> Trajectory:
    d = np.gradient(xy_m, axis=0)
    heading = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * math.pi)
    return Trajectory(track_id, label, xy_m.astype(np.float32), t_s.astype(np.float32), heading.astype(np.float32))


def synthetic_sample(rng: np.random.Generator, grid: Grid, *, seq: int = 0, future_m: float = 12.0) -> Sample:
    """One sample on `grid`; the same generator state gives the same sample."""
    n = grid.size_px
    y = np.arange(-REACH_M, REACH_M + 1.0)
    bend, slope = rng.uniform(-0.008, 0.008), rng.uniform(-0.3, 0.3)
    main = np.stack([bend * y**2 + slope * y, y], axis=1)
    main_w = rng.uniform(6.0, 10.0)
    road = np.zeros((n, n), np.uint8)
    marks = np.zeros((n, n), np.uint8)
    _draw(road, main, grid, main_w)
    _draw(marks, main, grid, 0.15)
    for _ in range(rng.choice(3, p=[0.3, 0.4, 0.3])):
        at = main[np.searchsorted(y, rng.uniform(-18.0, 22.0))]
        phi = math.radians(rng.uniform(-35.0, 35.0))
        d = np.array([math.cos(phi), math.sin(phi)])
        lo, hi = [(-REACH_M, REACH_M), (0.0, REACH_M), (-REACH_M, 0.0)][rng.integers(3)]  # cross or T
        side = at + np.linspace(lo, hi, 41)[:, None] * d
        _draw(road, side, grid, rng.uniform(5.0, 8.0))
        _draw(marks, side, grid, 0.15)
    road_b, marks_b = road.astype(bool), marks.astype(bool) & road.astype(bool)

    # the ego in the right lane, at the centre at t = 0; the oncoming car in the left lane
    normal = np.stack([np.ones_like(y), -(2 * bend * y + slope)], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    ego = main + normal * main_w / 4
    tracks = [_track(ego, y / SPEED_MPS, -1, "ego")]
    if rng.random() < 0.5:
        meet = rng.uniform(5.0, 25.0)
        tracks.append(_track((main - normal * main_w / 4)[::-1], (meet - y[::-1]) / SPEED_MPS, 1, "car"))

    radius = rng.uniform(10.0, 14.0)
    seen_present = _discs(ego[y <= 0], radius, grid)
    seen_full = seen_present | _discs(ego[(y > 0) & (y <= future_m)], radius, grid)

    full = np.empty((len(LAYERS), n, n), np.float32)
    full[0] = np.where(road_b, 0.85, 0.15) + rng.normal(0, 0.05, (n, n))
    full[1] = np.where(marks_b, 0.9, np.where(road_b, 0.05, 0.3)) + rng.normal(0, 0.03, (n, n))
    rgb = np.where(road_b[None], np.array([0.35, 0.35, 0.37], np.float32)[:, None, None],
                   VERGES[rng.integers(len(VERGES))][:, None, None])
    full[2:5] = rgb + rng.normal(0, 0.03, (3, n, n))
    counts = rng.integers(1, 20, (n, n)).astype(np.uint8)
    # the lidar's layers of a flat world: all ground, intensity as eps, no height
    full[5], full[6], full[7] = 0.9, full[1], 0.0
    full[8] = 1.0 - np.exp(-counts / BevConfig().density_scale)
    full = np.clip(full, 0, 1)
    full[:, ~seen_full] = UNOBSERVED[:, None]
    present = full.copy()
    present[:, ~seen_present] = UNOBSERVED[:, None]
    return Sample(
        robot_id="synthetic", seq=seq, stamp_ns=seq * 10**9, region=f"synthetic-{seq}",
        resolution_m=grid.resolution_m, T_world_sample=np.eye(4),
        present=to_unit_u8(present), full=to_unit_u8(full),
        present_count=counts * seen_present, full_count=counts * seen_full,
        static_vehicles=np.zeros((n, n), np.uint8), trajectories=tuple(tracks),
    )
