"""Vertical wall segments of the 2.5D scene, their builders, and a grid index over them (docs/libraries.md §10)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

log = logging.getLogger(__name__)

# Box corners in the box frame (x along the length, y left), counter-clockwise seen from above.
_BOX_CORNERS = np.array([[0.5, -0.5], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5]])


@dataclass(frozen=True, slots=True)
class Walls:
    """Vertical wall segments of the 2.5D scene (docs/libraries.md §10), world frame."""

    p0: np.ndarray  # (S, 2) float64, segment start x, y (m)
    p1: np.ndarray  # (S, 2) float64, segment end
    z_min: np.ndarray  # (S,) float32, wall bottom (m above the road surface): tree canopies start at 2.5 m
    z_max: np.ndarray  # (S,) float32, top of the wall
    material: np.ndarray  # (S,) uint8, material id (the caller's table)
    owner: np.ndarray  # (S,) int32, object id of the prism the wall belongs to (-1 for none)
    closed: np.ndarray  # (S,) bool, the wall is an edge of a closed prism outline ordered counter-clockwise

    def __post_init__(self) -> None:
        n = len(self.p0)
        if any(len(getattr(self, f.name)) != n for f in fields(self)):
            raise ValueError("every Walls field needs one row per segment")

    def __len__(self) -> int:
        return len(self.p0)

    @staticmethod
    def concat(parts: Sequence[Walls]) -> Walls:
        """All segments of `parts`, in order."""
        if not parts:
            return _make(np.empty((0, 2)), np.empty((0, 2)), [], [], [], [], [])
        return Walls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Walls)))

    def take(self, idx: np.ndarray) -> Walls:
        """The segments at `idx` (integer indices or a boolean mask)."""
        idx = np.flatnonzero(idx) if np.asarray(idx).dtype == bool else idx
        return Walls(*(np.take(getattr(self, f.name), idx, axis=0) for f in fields(self)))  # fast row gathers


def box_walls(
    center_xy: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    yaw: np.ndarray,
    z_min: np.ndarray,
    z_max: np.ndarray,
    material: np.ndarray,
    owner: np.ndarray,
) -> Walls:
    """Four counter-clockwise walls per box (K boxes, world frame, yaw rad CCW from +x; scalars broadcast)."""
    center_xy = np.asarray(center_xy, np.float64).reshape(-1, 2)
    k = len(center_xy)
    length, width, yaw = (np.broadcast_to(np.asarray(a, np.float64), (k,)) for a in (length, width, yaw))
    local = _BOX_CORNERS[None] * np.stack([length, width], axis=1)[:, None, :]  # (K, 4, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    corners = center_xy[:, None, :] + np.stack(
        [c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], axis=-1
    )
    p0 = corners.reshape(-1, 2)
    p1 = np.roll(corners, -1, axis=1).reshape(-1, 2)
    per_box = [np.repeat(np.broadcast_to(np.asarray(a), (k,)), 4) for a in (z_min, z_max, material, owner)]
    return _make(p0, p1, *per_box, np.ones(4 * k, bool))


def polygon_walls(
    rings: Sequence[np.ndarray],
    z_min: np.ndarray,
    z_max: np.ndarray,
    material: np.ndarray,
    owner: np.ndarray,
) -> Walls:
    """Closed prisms from outlines ((M, 2) world x, y each, either orientation; per-ring values broadcast)."""
    attrs = [np.broadcast_to(np.asarray(a), (len(rings),)) for a in (z_min, z_max, material, owner)]
    starts, ends, counts = [], [], []
    for ring in rings:
        ring = _drop_repeats(np.asarray(ring, np.float64).reshape(-1, 2))
        if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
            ring = ring[:-1]
        if _signed_area(ring) < 0:  # re-orient clockwise outlines: the roof test needs outward normals
            ring = ring[::-1]
        if len(ring) < 3:
            ring = ring[:0]
        starts.append(ring)
        ends.append(np.roll(ring, -1, axis=0))
        counts.append(len(ring))
    return _segments(starts, ends, counts, attrs, closed=True)


def polyline_walls(
    lines: Sequence[np.ndarray],
    z_min: np.ndarray,
    z_max: np.ndarray,
    material: np.ndarray,
    owner: np.ndarray,
) -> Walls:
    """Open walls (curbs, fences) along polylines ((M, 2) world x, y each; per-line values broadcast)."""
    attrs = [np.broadcast_to(np.asarray(a), (len(lines),)) for a in (z_min, z_max, material, owner)]
    starts, ends, counts = [], [], []
    for line in lines:
        line = _drop_repeats(np.asarray(line, np.float64).reshape(-1, 2))
        starts.append(line[:-1])
        ends.append(line[1:])
        counts.append(max(len(line) - 1, 0))
    return _segments(starts, ends, counts, attrs, closed=False)


class WallIndex:
    """Uniform-grid index of static walls so a sweep only tests walls near the sensor."""

    def __init__(self, walls: Walls, cell_m: float = 32.0) -> None:
        self._walls = walls
        self._cell_m = cell_m
        lo = np.floor(np.minimum(walls.p0, walls.p1) / cell_m).astype(np.int64)  # (S, 2) cell of the bbox min
        hi = np.floor(np.maximum(walls.p0, walls.p1) / cell_m).astype(np.int64)
        self._origin = lo.min(axis=0) if len(walls) else np.zeros(2, np.int64)
        self._shape = (hi.max(axis=0) - self._origin + 1) if len(walls) else np.ones(2, np.int64)
        # every wall goes into each cell its bounding box touches
        span = hi - lo + 1  # (S, 2) cells along x, y
        count = span[:, 0] * span[:, 1]
        wall = np.repeat(np.arange(len(walls)), count)
        k = ragged_arange(np.zeros(len(walls), np.int64), count)
        ix = lo[wall, 0] + k // span[wall, 1] - self._origin[0]
        iy = lo[wall, 1] + k % span[wall, 1] - self._origin[1]
        key = ix * self._shape[1] + iy
        order = np.argsort(key, kind="stable")
        self._key = key[order]  # (E,) sorted cell keys
        self._wall = wall[order]  # (E,) wall index per entry
        log.debug("indexed %d walls in %d cell entries of %.0f m", len(walls), len(key), cell_m)

    def near(self, center_xy: np.ndarray, radius_m: float) -> Walls:
        """Every wall with a point within `radius_m` of `center_xy` (world x, y), in index order."""
        c = np.asarray(center_xy, np.float64)[:2]
        lo = np.floor((c - radius_m) / self._cell_m).astype(np.int64) - self._origin
        hi = np.floor((c + radius_m) / self._cell_m).astype(np.int64) - self._origin
        lo, hi = np.maximum(lo, 0), np.minimum(hi, self._shape - 1)
        if np.any(hi < lo):
            return self._walls.take(np.zeros(0, np.int64))
        ix, iy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
        keys = (ix * self._shape[1] + iy).ravel()
        first = np.searchsorted(self._key, keys, "left")
        last = np.searchsorted(self._key, keys, "right")
        cand = np.unique(self._wall[ragged_arange(first, last - first)])
        d = point_segment_distance(
            c, np.take(self._walls.p0, cand, axis=0), np.take(self._walls.p1, cand, axis=0)
        )
        return self._walls.take(cand[d <= radius_m])


def point_segment_distance(point: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(S,) distance (m) from one point (2,) to each segment p0 -> p1 (S, 2)."""
    e = p1 - p0
    q = point - p0
    length2 = np.einsum("ij,ij->i", e, e)
    s = np.clip(np.einsum("ij,ij->i", q, e) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return np.hypot(*(q - s[:, None] * e).T)


def ragged_arange(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(start, start + count) for each (start, count) pair."""
    offsets = np.cumsum(counts) - counts
    return np.arange(counts.sum()) - np.repeat(offsets - starts, counts)


def _segments(starts: list, ends: list, counts: list, attrs: list, closed: bool) -> Walls:
    """Walls from per-outline segment lists, repeating each outline's attributes over its segments."""
    n = np.asarray(counts, np.int64)
    p0 = np.concatenate(starts) if starts else np.empty((0, 2))
    p1 = np.concatenate(ends) if ends else np.empty((0, 2))
    per = [np.repeat(a, n) for a in attrs]
    return _make(p0, p1, *per, np.full(len(p0), closed))


def _make(p0, p1, z_min, z_max, material, owner, closed) -> Walls:
    """Walls with the field dtypes of the record."""
    return Walls(
        p0=np.asarray(p0, np.float64).reshape(-1, 2),
        p1=np.asarray(p1, np.float64).reshape(-1, 2),
        z_min=np.asarray(z_min, np.float32),
        z_max=np.asarray(z_max, np.float32),
        material=np.asarray(material, np.uint8),
        owner=np.asarray(owner, np.int32),
        closed=np.asarray(closed, bool),
    )


def _drop_repeats(points: np.ndarray) -> np.ndarray:
    """The points without consecutive duplicates (zero-length walls)."""
    if len(points) < 2:
        return points
    keep = np.ones(len(points), bool)
    keep[1:] = np.any(points[1:] != points[:-1], axis=1)
    return points[keep]


def _signed_area(ring: np.ndarray) -> float:
    """Shoelace area (m^2) of an outline: positive when counter-clockwise."""
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
