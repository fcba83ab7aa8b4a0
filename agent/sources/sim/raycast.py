"""The simulated spinning lidar: a 2.5D ray caster against vertical walls and the ground (docs/libraries.md §10).

Firing order and conventions: the lidar frame has x forward, y left, z up. Column j of a sweep fires at
t_j = j / (azimuth_steps * rate_hz) s after the sweep start, all beams at once, at azimuth
-pi + 2 pi j / azimuth_steps (counter-clockwise from +x), so a sweep starts and ends behind the sensor.
Beam (ring) b points at elevation elevation_min_deg + b * step, ring 0 lowest. The pose at t_j is the
SE(3) interpolation (translation lerp, rotation slerp) between the sweep's start and end poses, and each
point is reported in the lidar frame at its own firing time, motion-distorted as a real spinning lidar.

The scene is 2.5D: the ground (height from `Ground.sample`) plus vertical walls with a height range.
Per column the horizontal ray meets walls at horizontal distances t; the beam with slope s (dz per
horizontal metre) hits a wall where its height o_z + s t lies in [z_min, z_max], so each (wall, column)
crossing covers a contiguous range of beams. Every beam takes its nearest covering crossing, else the
ground, else nothing. All crossings are kept (no K-nearest cut), so the result is exact.

Roof trick: a ray that reaches the back face of a closed prism from inside came in through its roof
(sensor above the prism: car roofs) or its underside (sensor below it: tree canopies), where it crosses
z_max (z_min) between entering the outline and the back face. A prism is the closed walls that share
(owner, z_min, z_max); two such prisms must not overlap. The ground is level at 0 (roads) or at the
height `Ground.sample` gives where the ray meets z = 0 (sidewalks, terrain): one refinement, exact on
level patches. Walls are vertical: a tilted sensor's beams keep their world elevation but share their
column's heading.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from agent.sources.sim.config import LidarConfig
from agent.sources.sim.walls import (
    WallIndex,
    Walls,
    box_walls,
    point_segment_distance,
    polygon_walls,
    polyline_walls,
    ragged_arange,
)

__all__ = ["Ground", "Hits", "Lidar", "WallIndex", "Walls", "box_walls", "polygon_walls", "polyline_walls"]

log = logging.getLogger(__name__)

_ROW_STRIDE = 4.0  # > pi: column c's elevations (rad) live in c * 4 + (-pi/2, pi/2) in one sorted key array
_T_QUANTUM = 2.0**20  # per metre: crossing distances are compared at ~1e-6 m, ties go to the lower pair index
_NONE = np.iinfo(np.int64).max
_U_SLACK = 1e-9  # fraction of a segment's length


class Ground(Protocol):
    """The ground surface of the scene: a material and height raster."""

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) world x, y -> (material (N,) uint8, height_m (N,) float32 above the road surface)."""
        ...


@dataclass(frozen=True, slots=True)
class Hits:
    """The returns of one sweep, ordered by firing time (column), then ring."""

    points_lidar: np.ndarray  # (N, 3) float64, lidar frame at each point's firing time (motion-distorted)
    point_time_s: np.ndarray  # (N,) float64, seconds since sweep start
    ring: np.ndarray  # (N,) uint8, beam index, 0 = lowest
    range_m: np.ndarray  # (N,) float32, measured range (noise included)
    world_xyz: np.ndarray  # (N, 3) float64, true hit position in the world (for the camera model)
    material: np.ndarray  # (N,) uint8, wall material, or the ground material at the hit
    owner: np.ndarray  # (N,) int32, wall owner, -1 for the ground
    cos_incidence: np.ndarray  # (N,) float32, |cos| of the angle between the ray and the surface normal


@dataclass(frozen=True, slots=True)
class _Rays:
    """Ray geometry of one sweep: A columns x B beams, world frame."""

    origin: np.ndarray  # (A, 3) float64, sensor position at each column's firing time
    heading: np.ndarray  # (A, 2) float64, unit horizontal direction of each column
    azimuth: np.ndarray  # (A,) float64, heading angle (rad), unwrapped so it increases with j
    slope: np.ndarray  # (A * B,) float64, dz per horizontal metre of each ray (column-major cells)
    range_per_m: np.ndarray  # (A * B,) float64, range per horizontal metre, sqrt(1 + slope^2)
    elevation_key: np.ndarray  # (A * B,) float64, c * _ROW_STRIDE + elevation (rad), sorted
    heading_lidar: np.ndarray  # (A, 3) float64, (heading, 0) in the lidar frame at the firing time
    up_lidar: np.ndarray  # (A, 3) float64, world +z in the lidar frame at the firing time


@dataclass(frozen=True, slots=True)
class _Crossings:
    """Horizontal rays meeting wall segments: one row per (wall, column) crossing."""

    wall: np.ndarray  # (P,) int64, index into the sweep's walls
    column: np.ndarray  # (P,) int64
    t: np.ndarray  # (P,) float64, horizontal distance from the sensor (m)
    slope_lo: np.ndarray  # (P,) float64, lowest ray slope that hits (-inf through a roof)
    slope_hi: np.ndarray  # (P,) float64, highest ray slope that hits (+inf through an underside)
    cap_dz: np.ndarray  # (P,) float64, roof / underside height above the sensor (m), NaN for a wall face


class Lidar:
    """A spinning multi-beam lidar that casts its sweeps into a 2.5D scene."""

    def __init__(self, cfg: LidarConfig) -> None:
        self._cfg = cfg
        a, b = cfg.azimuth_steps, cfg.beams
        self._column_time_s = np.arange(a) / (a * cfg.rate_hz)  # (A,) firing time of each column
        azimuth = -np.pi + 2 * np.pi * np.arange(a) / a  # (A,) rad, lidar frame
        elevation = np.deg2rad(np.linspace(cfg.elevation_min_deg, cfg.elevation_max_deg, b))  # (B,)
        cos_el = np.cos(elevation)[None, :]
        # (A, B) components of the unit ray directions, lidar frame
        self._dir_lidar = (
            cos_el * np.cos(azimuth)[:, None],
            cos_el * np.sin(azimuth)[:, None],
            np.sin(elevation),
        )
        self._cos_az, self._sin_az = np.cos(azimuth)[:, None], np.sin(azimuth)[:, None]

    def cast(
        self,
        T_world_lidar_start: np.ndarray,
        T_world_lidar_end: np.ndarray,
        walls: Walls,
        ground: Ground,
        rng: np.random.Generator,
    ) -> Hits:
        """One sweep from the poses (4, 4) at its start and end, against walls (world) and the ground."""
        cfg = self._cfg
        rays = self._rays(T_world_lidar_start, T_world_lidar_end)
        crossings = _crossings(rays, walls, cfg.max_range_m)
        wall_t, pair = _first_walls(rays, crossings)  # (A*B,) horizontal distance (m), winning crossing
        ground_t = _ground(rays, ground, cfg.max_range_m)  # (A*B,) horizontal distance (m)
        t = np.minimum(wall_t, ground_t)
        range_true = t * rays.range_per_m
        # a first return nearer than min_range_m (the robot's own body) hides what lies behind it
        cell = np.flatnonzero((range_true >= cfg.min_range_m) & (range_true <= cfg.max_range_m))
        cell = cell[rng.random(len(cell)) >= cfg.dropout_rate]  # random dropouts
        pair = np.where(wall_t[cell] <= ground_t[cell], pair[cell], -1)  # -1: the ground is nearer
        return self._hits(rays, walls, crossings, cell, t[cell], pair, ground, rng)

    def _rays(self, T_start: np.ndarray, T_end: np.ndarray) -> _Rays:
        """Each column's pose, interpolated over the sweep, and the world geometry of its rays."""
        s = self._column_time_s * self._cfg.rate_hz  # (A,) fraction of the sweep
        r0 = Rotation.from_matrix(T_start[:3, :3])
        step = (r0.inv() * Rotation.from_matrix(T_end[:3, :3])).as_rotvec()
        R = (r0 * Rotation.from_rotvec(s[:, None] * step)).as_matrix()  # (A, 3, 3) slerp
        origin = T_start[:3, 3] + s[:, None] * (T_end[:3, 3] - T_start[:3, 3])
        x, y, z = self._dir_lidar
        up = R[:, 2, :]  # (A, 3) world +z in the lidar frame
        sin_el = np.clip(x * up[:, :1] + y * up[:, 1:2] + z * up[:, 2:], -1.0, 1.0)  # (A, B) world
        cos_el = np.sqrt(1.0 - sin_el**2)
        horizontal = R[:, :2, 0] * self._cos_az + R[:, :2, 1] * self._sin_az  # (A, 2) lidar heading, world
        heading = horizontal / np.linalg.norm(horizontal, axis=1, keepdims=True)
        key = np.arange(len(s))[:, None] * _ROW_STRIDE + np.arcsin(sin_el)
        return _Rays(
            origin=origin,
            heading=heading,
            azimuth=np.unwrap(np.arctan2(heading[:, 1], heading[:, 0])),
            slope=(sin_el / cos_el).ravel(),
            range_per_m=(1.0 / cos_el).ravel(),
            elevation_key=key.ravel(),
            heading_lidar=R[:, 0, :] * heading[:, :1] + R[:, 1, :] * heading[:, 1:],  # R^T (heading, 0)
            up_lidar=up,
        )

    def _hits(self, rays, walls, crossings, cell, t, pair, ground, rng) -> Hits:
        """The returns of the kept rays (pair: winning crossing, -1 ground): points, noise, surfaces."""
        col, ring = np.divmod(cell, self._cfg.beams)
        slope, norm = rays.slope[cell], rays.range_per_m[cell]
        world = np.empty((len(cell), 3))  # (N, 3) world
        origin = _rows(rays.origin, col)
        world[:, :2] = origin[:, :2] + t[:, None] * _rows(rays.heading, col)
        world[:, 2] = origin[:, 2] + t * slope
        range_true = t * norm
        range_m = range_true + rng.normal(0.0, self._cfg.range_noise_m, len(cell))
        # the lidar frame at each point's firing time: R^T (p_world - origin), stretched by the noise
        stretch = range_m / norm  # noisy horizontal distance
        p_lidar = stretch[:, None] * (
            _rows(rays.heading_lidar, col) + slope[:, None] * _rows(rays.up_lidar, col)
        )

        on_ground = np.flatnonzero(pair < 0)
        on_wall = np.flatnonzero(pair >= 0)
        wall = crossings.wall[pair[on_wall]]
        material = np.empty(len(cell), np.uint8)
        material[on_wall] = walls.material[wall]
        if len(on_ground):
            material[on_ground] = ground.sample(world[on_ground, :2])[0]
        owner = np.full(len(cell), -1, np.int32)
        owner[on_wall] = walls.owner[wall]
        # vertical normal for the ground, roofs and undersides; horizontal for wall faces
        cos_incidence = np.abs(slope) / norm
        face = np.isnan(crossings.cap_dz[pair[on_wall]])
        e = _rows(walls.p1, wall[face]) - _rows(walls.p0, wall[face])
        h = _rows(rays.heading, col[on_wall[face]])
        cross = np.abs(h[:, 0] * e[:, 1] - h[:, 1] * e[:, 0]) / np.hypot(e[:, 0], e[:, 1])
        cos_incidence[on_wall[face]] = cross / norm[on_wall[face]]
        return Hits(
            points_lidar=p_lidar,
            point_time_s=self._column_time_s[col],
            ring=ring.astype(np.uint8),
            range_m=range_m.astype(np.float32),
            world_xyz=world,
            material=material,
            owner=owner,
            cos_incidence=cos_incidence.astype(np.float32),
        )


def _crossings(rays: _Rays, walls: Walls, reach_m: float) -> _Crossings:
    """Every (wall, column) pair whose horizontal ray meets the wall within `reach_m`."""
    wall, column = _candidates(rays, walls, reach_m)
    o, h = _rows(rays.origin, column), _rows(rays.heading, column)
    p0 = _rows(walls.p0, wall)
    e = _rows(walls.p1, wall) - p0
    q = p0 - o[:, :2]
    denom = h[:, 0] * e[:, 1] - h[:, 1] * e[:, 0]  # h x e; > 0 where h leaves a CCW outline through e
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (q[:, 0] * e[:, 1] - q[:, 1] * e[:, 0]) / denom  # o + t h = p0 + u e
        u = (q[:, 0] * h[:, 1] - q[:, 1] * h[:, 0]) / denom
    # a hair of slack on u keeps outlines watertight where a ray meets a corner exactly
    ok = np.flatnonzero((t > 0) & (t <= reach_m) & (u >= -_U_SLACK) & (u <= 1 + _U_SLACK))
    wall, column, t = wall[ok], column[ok], t[ok]
    exits = (denom[ok] > 0) & walls.closed[wall]
    top = walls.z_max[wall] - o[ok, 2]  # wall top above the sensor (m)
    bottom = walls.z_min[wall] - o[ok, 2]
    # roof trick: a ray reaching a closed prism's back face from inside came in through its roof
    # (sensor above the prism) or its underside (sensor below it: tree canopies), between the
    # distance where it entered the outline and the back face
    roof = exits & (top < 0)
    underside = exits & (bottom > 0)
    t_in = _entry_distance(walls, wall, column, t, exits, walls.closed[wall] & ((top < 0) | (bottom > 0)))
    with np.errstate(divide="ignore"):
        slope_lo = np.where(roof, top / t_in, bottom / t)
        slope_hi = np.where(underside, bottom / t_in, top / t)
    return _Crossings(
        wall=wall,
        column=column,
        t=t,
        slope_lo=slope_lo,
        slope_hi=slope_hi,
        cap_dz=np.where(roof, top, np.where(underside, bottom, np.nan)),
    )


def _entry_distance(walls, wall, column, t, exits, capped) -> np.ndarray:
    """(P,) for the `capped` crossings: distance (m) where the ray last entered the same prism, else 0.

    A prism is the closed walls sharing (owner, z_min, z_max); the sensor inside one has no entry (0).
    """
    t_in = np.zeros(len(t))
    sub = np.flatnonzero(capped)
    w = wall[sub]
    prism = (column[sub], walls.owner[w], walls.z_min[w], walls.z_max[w])
    order = np.lexsort((t[sub], *prism[::-1]))
    sub, prism = sub[order], [k[order] for k in prism]
    last = np.maximum.accumulate(np.where(~exits[sub], np.arange(len(sub)), -1))  # latest entry so far
    same = (last >= 0) & np.logical_and.reduce([k == k[last] for k in prism])
    t_in[sub[same]] = t[sub[last[same]]]
    return t_in


def _candidates(rays: _Rays, walls: Walls, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(wall, column) pairs whose column heading lies in the wall's angular span seen from the sensor."""
    mid = 0.5 * (rays.origin[0, :2] + rays.origin[-1, :2])
    drift = 0.5 * np.hypot(*(rays.origin[-1, :2] - rays.origin[0, :2]))  # farthest column origin from mid
    dist = point_segment_distance(mid, walls.p0, walls.p1)
    near = np.flatnonzero(dist <= reach_m + drift)
    dist = dist[near]
    d0, d1 = _rows(walls.p0, near) - mid, _rows(walls.p1, near) - mid
    a0 = np.arctan2(d0[:, 1], d0[:, 0])
    turn = np.angle(np.exp(1j * (np.arctan2(d1[:, 1], d1[:, 0]) - a0)))  # (-pi, pi], from p0 to p1
    # the sensor drifts from mid during the sweep: widen each span by the most it can shift
    ratio = np.where(dist > drift, drift / np.where(dist > 0, dist, 1.0), 1.0)
    pad = np.arcsin(ratio) + 1e-9
    width = np.abs(turn) + 2 * pad
    az = rays.azimuth
    lo = az[0] + np.mod(a0 + np.minimum(turn, 0.0) - pad - az[0], 2 * np.pi)
    full = width >= 2 * np.pi
    first, count = [], []
    for k in (-1, 0, 1):  # the unwrapped headings may run a little past one turn
        j0 = np.searchsorted(az, lo + 2 * np.pi * k, "left")
        j1 = np.searchsorted(az, lo + width + 2 * np.pi * k, "right")
        first.append(np.where(full, 0, j0))
        count.append(np.where(full, len(az) if k == 0 else 0, j1 - j0))
    first, count = np.concatenate(first), np.concatenate(count)
    return np.repeat(np.tile(near, 3), count), ragged_arange(first, count)


def _first_walls(rays: _Rays, c: _Crossings) -> tuple[np.ndarray, np.ndarray]:
    """Per ray (A*B,): horizontal distance (m) to the nearest wall it hits (inf if none), that crossing."""
    n_beams = rays.slope.size // len(rays.origin)
    # the beams of a crossing's column whose slope lies in [slope_lo, slope_hi]: a contiguous range
    row = c.column * _ROW_STRIDE
    b_lo = np.searchsorted(rays.elevation_key, row + np.arctan(c.slope_lo), "left") - c.column * n_beams
    b_hi = np.searchsorted(rays.elevation_key, row + np.arctan(c.slope_hi), "right") - c.column * n_beams
    n = np.maximum(b_hi - b_lo, 0)
    pair = np.repeat(np.arange(len(c.t)), n)  # (E,) one entry per (crossing, beam) hit
    cell = c.column[pair] * n_beams + ragged_arange(b_lo, n)
    t = _hit_distance(rays, c, pair, cell)
    # nearest entry per ray: minimum of (quantised distance, crossing) packed into one int64
    bits = max(len(c.t).bit_length(), 1)
    best = np.full(rays.slope.size, _NONE)
    np.minimum.at(best, cell, ((t * _T_QUANTUM).astype(np.int64) << bits) | pair)
    hit = np.flatnonzero(best != _NONE)
    winner = np.full(rays.slope.size, -1)
    winner[hit] = best[hit] & ((1 << bits) - 1)
    wall_t = np.full(rays.slope.size, np.inf)
    wall_t[hit] = _hit_distance(rays, c, winner[hit], hit)
    return wall_t, winner


def _hit_distance(rays: _Rays, c: _Crossings, pair: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) at which ray `cell` hits crossing `pair`: its face, or its roof."""
    t = c.t[pair]
    capped = np.flatnonzero(~np.isnan(c.cap_dz[pair]))
    t[capped] = c.cap_dz[pair[capped]] / rays.slope[cell[capped]]
    return t


def _ground(rays: _Rays, ground: Ground, reach_m: float) -> np.ndarray:
    """Per ray (A*B,): horizontal distance (m) to the ground, inf for rays that miss it within reach."""
    n_beams = rays.slope.size // len(rays.origin)
    slope = rays.slope
    o_z = np.repeat(rays.origin[:, 2], n_beams)
    t = np.full(slope.size, np.inf)
    with np.errstate(divide="ignore"):
        t_road = np.where(slope < 0, o_z / -slope, np.inf)  # where the ray meets the road level z = 0
    cell = np.flatnonzero(t_road <= reach_m)
    if len(cell) == 0:
        return t
    col = cell // n_beams
    xy = _rows(rays.origin, col)[:, :2] + t_road[cell, None] * _rows(rays.heading, col)
    # sidewalks and terrain stand at the curb height: recompute the hit at the sampled height
    _, height_m = ground.sample(xy)
    t_ground = (o_z[cell] - height_m) / -slope[cell]
    t[cell] = np.where(t_ground > 0, t_ground, np.inf)
    return t


def _rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[idx] for a 2-D array: np.take gathers rows much faster than fancy indexing here."""
    return np.take(a, idx, axis=0)
