"""Benchmark the simulated lidar's ray caster on a procedural town (budget: <= 25 ms per 32 x 1024 sweep).

Run from the repository root: python -m tools.bench_raycast [--sweeps 30] [--profile]

The town: streets every 60 m (10 m roads, 2.5 m sidewalks at the curb height, curbs as polylines), box,
L- and U-shaped buildings around every block, poles along the sidewalks and cars on the streets: about
3,000 walls within 80 m of the sensor (the cars sit in the static index here, for simplicity). The ego
drives down a street at 10 m/s; each sweep is timed as `WallIndex.near` and `Lidar.cast` separately.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from agent.sources.sim.config import LidarConfig  # noqa: E402
from agent.sources.sim.raycast import (  # noqa: E402
    Lidar,
    WallIndex,
    Walls,
    box_walls,
    polygon_walls,
    polyline_walls,
)

BLOCK_M = 60.0  # street spacing
ROAD_HALF_M = 5.0
SIDEWALK_M = 2.5
CURB_M = 0.15
EXTENT_M = 240.0  # the town spans [-EXTENT_M, EXTENT_M]^2
STREETS = np.arange(-EXTENT_M, EXTENT_M + 1, BLOCK_M)  # street centrelines along x and along y
ROAD, SIDEWALK, BUILDING, POLE, CAR, CURB = range(1, 7)


class RasterGround:
    """Material and height on a 0.2 m raster: roads at 0, everything else at the curb height."""

    def __init__(self, resolution_m: float = 0.2) -> None:
        self._res = resolution_m
        n = int(2 * EXTENT_M / resolution_m)
        c = (np.arange(n) + 0.5) * resolution_m - EXTENT_M
        off = np.abs((c + BLOCK_M / 2) % BLOCK_M - BLOCK_M / 2)  # distance to the nearest street centreline
        road = (off[:, None] <= ROAD_HALF_M) | (off[None, :] <= ROAD_HALF_M)  # (ix, iy)
        self._material = np.where(road, ROAD, SIDEWALK).astype(np.uint8)
        self._height = np.where(road, 0.0, CURB_M).astype(np.float32)

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.clip(((xy + EXTENT_M) / self._res).astype(np.int64), 0, len(self._height) - 1)
        return self._material[idx[:, 0], idx[:, 1]], self._height[idx[:, 0], idx[:, 1]]


def town(rng: np.random.Generator) -> Walls:
    """The procedural town's walls."""
    return Walls.concat([_curbs(), _buildings(rng), _poles(rng), _cars(rng)])


def _curbs() -> Walls:
    """Curb polylines (vertices every 1.9 m) along both sides of every street, broken at the junctions."""
    lines = []
    for a, b in zip(STREETS[:-1], STREETS[1:], strict=True):
        run = np.linspace(a + ROAD_HALF_M, b - ROAD_HALF_M, 28)
        for s in STREETS:
            for side in (-ROAD_HALF_M, ROAD_HALF_M):
                lines.append(np.column_stack([run, np.full_like(run, s + side)]))
                lines.append(np.column_stack([np.full_like(run, s + side), run]))
    return polyline_walls(lines, 0.0, CURB_M, CURB, -1)


def _buildings(rng: np.random.Generator) -> Walls:
    """Box, L- and U-shaped footprints along the four sides of every block, traced every <= 2.5 m (as OSM)."""
    rings, heights = [], []
    for x0 in STREETS[:-1]:
        for y0 in STREETS[:-1]:
            for side in range(4):  # which side of the block the row faces
                c, s = np.cos(side * np.pi / 2), np.sin(side * np.pi / 2)
                u = ROAD_HALF_M + SIDEWALK_M + 1.0
                while u < BLOCK_M - 20:
                    front, depth = rng.uniform(8, 30), rng.uniform(8, 20)
                    v = ROAD_HALF_M + SIDEWALK_M + rng.uniform(1, 6) + depth / 2
                    ring = _footprint(rng.integers(3), front, depth) + [u + front / 2, v]
                    rings.append((ring - BLOCK_M / 2) @ np.array([[c, s], [-s, c]]) + BLOCK_M / 2 + [x0, y0])
                    heights.append(rng.uniform(4, 24))
                    u += front + rng.uniform(1, 12)
    return polygon_walls(rings, 0.0, np.array(heights), BUILDING, np.arange(len(rings)))


def _footprint(kind: int, front: float, depth: float) -> np.ndarray:
    """A box, L or U outline centred at 0 with vertices every <= 2.5 m; L-shapes clockwise (re-oriented)."""
    f, d = front / 2, depth / 2
    shapes = [
        [[-f, -d], [f, -d], [f, d], [-f, d]],
        [[-f, -d], [f, -d], [f, 0], [0, 0], [0, d], [-f, d]],
        [[-f, -d], [f, -d], [f, d], [f / 3, d], [f / 3, 0], [-f / 3, 0], [-f / 3, d], [-f, d]],
    ]
    corners = np.array(shapes[kind], float)
    edges = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        n = int(np.ceil(np.hypot(*(b - a)) / 2.5))
        edges.append(a + np.linspace(0, 1, n, endpoint=False)[:, None] * (b - a))
    ring = np.concatenate(edges)
    return ring[::-1] if kind == 1 else ring


def _along_streets(rng: np.random.Generator, per_m: float, offsets: list[float]) -> np.ndarray:
    """(K, 2) random points along every street, `per_m` per metre, at one of `offsets` across it."""
    n = rng.poisson(per_m * 2 * EXTENT_M, 2 * len(STREETS))
    pts = []
    for i, k in enumerate(n):
        along = rng.uniform(-EXTENT_M, EXTENT_M, k)
        across = STREETS[i // 2] + rng.choice(offsets, k)
        pts.append(np.column_stack([along, across] if i % 2 == 0 else [across, along]))
    return np.concatenate(pts)


def _poles(rng: np.random.Generator) -> Walls:
    """Poles and tree trunks (0.3 m square, 6 m) about every 6.5 m along both sidewalks."""
    xy = _along_streets(rng, 2 / 6.5, [-ROAD_HALF_M - 0.8, ROAD_HALF_M + 0.8])
    return box_walls(xy, 0.3, 0.3, 0.0, 0.0, 6.0, POLE, 20_000 + np.arange(len(xy)))


def _cars(rng: np.random.Generator) -> Walls:
    """Parked and driving cars (4.5 x 1.8 x 1.5 m), one per 11 m of street."""
    xy = _along_streets(rng, 1 / 11.0, [-3.8, -1.8, 1.8, 3.8])
    return box_walls(xy, 4.5, 1.8, rng.normal(0, 0.05, len(xy)), 0.0, 1.5, CAR, 30_000 + np.arange(len(xy)))


def pose(x: float, y: float, yaw: float, z: float) -> np.ndarray:
    """(4, 4) planar pose."""
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = x, y, z
    return T


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", type=int, default=30)
    parser.add_argument("--profile", action="store_true", help="print a cProfile of the casts")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    walls = town(rng)
    ground = RasterGround()
    index = WallIndex(walls)
    cfg = LidarConfig()
    lidar = Lidar(cfg)
    speed, period = 10.0, 1.0 / cfg.rate_hz
    near_ms, cast_ms, points, counts = [], [], [], []
    profile = cProfile.Profile()
    for k in range(args.sweeps + 3):  # 3 warm-up sweeps
        x = -100.0 + k * speed * period * 7  # a new place every sweep, along the street y = 0
        T0, T1 = pose(x, 0.0, 0.0, cfg.mount_height_m), pose(x + speed * period, 0.0, 0.0, cfg.mount_height_m)
        t0 = time.perf_counter()
        near = index.near(T0[:2, 3], cfg.max_range_m + speed * period)
        t1 = time.perf_counter()
        if args.profile and k >= 3:
            profile.enable()
        hits = lidar.cast(T0, T1, near, ground, rng)
        profile.disable()
        t2 = time.perf_counter()
        if k >= 3:
            near_ms.append(1e3 * (t1 - t0))
            cast_ms.append(1e3 * (t2 - t1))
            points.append(len(hits.range_m))
            counts.append(len(near))
    print(f"town: {len(walls)} walls; within reach of the sensor: median {np.median(counts):.0f}")
    print(f"points per sweep: median {np.median(points):.0f} of {cfg.beams * cfg.azimuth_steps} rays")
    for name, ms in (("WallIndex.near", near_ms), ("Lidar.cast", cast_ms)):
        print(
            f"{name}: median {np.median(ms):.2f} ms, p95 {np.percentile(ms, 95):.2f} ms over {len(ms)} sweeps"
        )
    if args.profile:
        pstats.Stats(profile).sort_stats("tottime").print_stats(15)


if __name__ == "__main__":
    main()
