"""Successive DSLP fields fused in world-frame tiles, weighted by observation and recency.

A tile holds weighted sums in one (C, T, T) float32 array: [weight, weight x SLP, weight x F,
weight x DP (M bins)], rows north to south and columns west to east at the field's resolution, so
the fused SLP and DP are weighted means and DP stays a pmf. Each tile remembers the pose-graph
anchor (keyframe) whose pose placed its latest evidence; a loop closure that moves the anchor
moves the tile's content rigidly with it (`reanchor`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from agent.lanes.config import LaneMapConfig
from agent.lanes.raster import DIRECTION_BINS, TWO_PI, Grid, T_world_grid

log = logging.getLogger(__name__)

Tile = tuple[int, int]  # (i, j): world x in [i, i + 1) * tile_m, y in [j, j + 1) * tile_m


@dataclass
class _TileData:
    sums: np.ndarray  # (T, T, 3 + M) float32, channels last for opencv
    anchor: int
    T_world_anchor: np.ndarray  # (4, 4) the anchor pose this content was placed with
    version: int = 0  # bumped on every change


def yaw_of(T: np.ndarray) -> float:
    """Yaw (rad, CCW from world x) of a (4, 4) pose."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def rotate_bins(dp: np.ndarray, angle_rad: float, axis: int) -> np.ndarray:
    """DP with every heading turned by `angle_rad`: a fractional circular shift of the bin axis."""
    bins = dp.shape[axis]
    shift = (angle_rad % TWO_PI) / (TWO_PI / bins)
    whole, frac = int(np.floor(shift)), float(shift - np.floor(shift))  # Python float: keeps the dtype
    return (1 - frac) * np.roll(dp, whole, axis=axis) + frac * np.roll(dp, whole + 1, axis=axis)


class WorldField:
    """World tiles of fused SLP / DP / F evidence."""

    def __init__(self, cfg: LaneMapConfig, grid: Grid, bins: int = DIRECTION_BINS) -> None:
        self.cfg, self.grid, self.bins = cfg, grid, bins
        self.tile_px = max(1, round(cfg.tile_m / grid.resolution_m))
        self.tile_m = self.tile_px * grid.resolution_m
        self._decay = np.float32(0.5 ** (1.0 / cfg.half_life_updates))
        self.tiles: dict[Tile, _TileData] = {}

    def accumulate(
        self, slp, dp, feasible, T_world_sample, *, observed=None, anchor=0, T_world_anchor=None
    ) -> None:
        """Add one field (SLP (N, N), DP (M, N, N), F (N, N), sample frame) of the ego pose T_world_sample (4, 4).

        `T_world_sample` is the ego pose at t_s (x ahead), as samples and the inference carry it;
        `observed` (N, N) bool weighs observed cells 1 and the others `unobserved_weight`.
        """
        T_world_frame = T_world_grid(T_world_sample)  # heading-up grid axes (docs/method.md §1)
        n = self.grid.size_px
        w = np.ones((n, n), np.float32)
        if observed is not None:
            w = np.where(observed, 1.0, self.cfg.unobserved_weight).astype(np.float32)
        dp_w = rotate_bins(np.asarray(dp, np.float32), yaw_of(T_world_frame), axis=0)  # to world headings
        dp_w *= w
        # one interleaved (N, N, 3 + M) stack: opencv warps all channels in one pass
        stack = cv2.merge([w, w * slp.astype(np.float32), w * feasible.astype(np.float32), *dp_w])
        pose = np.eye(4) if T_world_anchor is None else T_world_anchor
        self._splat(stack, self._world_from_grid_px(T_world_frame), anchor, pose, decay=True)

    def fused(
        self, origin_xy_m: np.ndarray, size_px: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(SLP, DP (M, n, n), F, weight) on a north-up window whose top-left corner is `origin_xy_m`."""
        out = np.zeros((size_px, size_px, 3 + self.bins), np.float32)
        s, t = self.grid.resolution_m, self.tile_px
        col0 = int(round(origin_xy_m[0] / s))
        row0 = int(round(-origin_xy_m[1] / s))  # rows grow southwards from world y = 0
        for i in range(col0 // t - 1, (col0 + size_px) // t + 1):
            for j in range(-(row0 + size_px) // t - 1, -row0 // t + 1):
                tile = self.tiles.get((i, j))
                c_lo, r_lo = i * t - col0, -(j + 1) * t - row0  # tile's top-left in window pixels
                a, b = (
                    slice(max(r_lo, 0), min(r_lo + t, size_px)),
                    slice(max(c_lo, 0), min(c_lo + t, size_px)),
                )
                if tile is None or a.start >= a.stop or b.start >= b.stop:
                    continue
                out[a, b] = tile.sums[a.start - r_lo : a.stop - r_lo, b.start - c_lo : b.stop - c_lo]
        planes = cv2.transpose(out.reshape(size_px * size_px, -1)).reshape(-1, size_px, size_px)  # channels first
        weight = planes[0]
        inv = np.where(weight > 0, 1.0 / np.maximum(weight, 1e-12), 0.0).astype(np.float32)
        slp, feas = planes[1] * inv, planes[2] * inv
        dp = planes[3:]
        dp *= inv
        dp[:, weight <= 0] = 1.0 / self.bins
        feasible = (weight >= self.cfg.min_weight) & (feas >= 0.5)
        return slp, dp, feasible, weight

    def reanchor(self, T_world_anchor: dict[int, np.ndarray]) -> dict[Tile, np.ndarray]:
        """Move each tile whose anchor got a new pose rigidly with it; returns {old tile: (4, 4) delta}."""
        moved: dict[Tile, np.ndarray] = {}
        for key, data in self.tiles.items():
            if data.anchor in T_world_anchor:
                delta = T_world_anchor[data.anchor] @ np.linalg.inv(data.T_world_anchor)
                if not np.allclose(delta, np.eye(4), atol=1e-9):
                    moved[key] = delta
        lifted = {key: self.tiles.pop(key) for key in moved}  # all out first: nothing moves twice
        for key, data in lifted.items():
            delta = moved[key]
            sums = data.sums.copy()
            sums[..., 3:] = rotate_bins(sums[..., 3:], yaw_of(delta), axis=-1)
            src = self._world_from_tile_px(key)
            world_from_src = np.column_stack(
                [delta[:2, :2] @ src[:, :2], delta[:2, :2] @ src[:, 2] + delta[:2, 3]]
            )
            self._splat(sums, world_from_src, data.anchor, T_world_anchor[data.anchor])
        log.debug("reanchor: %d tiles moved", len(moved))
        return moved

    def tile_origin_m(self, key: Tile) -> np.ndarray:
        """World (x, y) of the tile's south-west corner."""
        return np.array([key[0] * self.tile_m, key[1] * self.tile_m])

    def _world_from_grid_px(self, T_world_frame: np.ndarray) -> np.ndarray:
        """(2, 3) affine: sample pixel (col, row, 1) -> world (x, y), T_world_frame from `T_world_grid`."""
        n, s = self.grid.size_px, self.grid.resolution_m
        px_to_sample = np.array([[s, 0.0, (0.5 - n / 2) * s], [0.0, -s, (n / 2 - 0.5) * s]])
        return T_world_frame[:2, :2] @ px_to_sample + np.column_stack(
            [np.zeros((2, 2)), T_world_frame[:2, 3]]
        )

    def _world_from_tile_px(self, key: Tile) -> np.ndarray:
        """(2, 3) affine: tile pixel (col, row, 1) -> world (x, y)."""
        s = self.grid.resolution_m
        x0, y1 = key[0] * self.tile_m, (key[1] + 1) * self.tile_m
        return np.array([[s, 0.0, x0 + 0.5 * s], [0.0, -s, y1 - 0.5 * s]])

    def _splat(self, stack, world_from_src, anchor, T_world_anchor, *, decay: bool = False) -> list[Tile]:
        """Warp a (H, W, C) sums stack into every tile it overlaps; returns those tiles."""
        h, w = stack.shape[:2]
        corners = world_from_src @ np.array([[0, w - 1, 0, w - 1], [0, 0, h - 1, h - 1], [1, 1, 1, 1]], float)
        lo, hi = np.floor(corners.min(1) / self.tile_m), np.floor(corners.max(1) / self.tile_m)
        src_from_world = np.linalg.inv(np.vstack([world_from_src, [0, 0, 1]]))[:2]
        touched = []
        for i in range(int(lo[0]), int(hi[0]) + 1):
            for j in range(int(lo[1]), int(hi[1]) + 1):
                M = src_from_world @ np.vstack([self._world_from_tile_px((i, j)), [0, 0, 1]])
                part = cv2.warpAffine(
                    stack, M, (self.tile_px, self.tile_px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
                )
                if not part[..., 0].any():
                    continue
                tile = self.tiles.get((i, j))
                if tile is None:
                    tile = self.tiles[(i, j)] = _TileData(np.zeros_like(part), anchor, T_world_anchor.copy())
                if decay:
                    tile.sums *= self._decay  # recency: old evidence halves every half_life_updates
                tile.sums += part
                tile.anchor, tile.T_world_anchor = anchor, T_world_anchor.copy()
                tile.version += 1
                touched.append((i, j))
        return touched
