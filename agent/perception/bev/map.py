"""The BEV map: world-frame tiles of per-cell sums, re-rendered from node rasters after a closure.

Cells hold sums (`SUMS`); the nine layers of docs/method.md §2 (replay/schema.py `LAYERS`) are derived
only when cropping. The camera's, over the n_cam points the camera labelled: r = (n_road + 1)/(n_cam + 2),
eps = sigmoid(a (i_bar - b)) with i_bar = sum road intensity / (n_road + 1), RGB = mean colour / 255.
The lidar's, over all n kept returns, n_ground of them within `ground_clearance_m` of the ground:
ground = (n_ground + 1)/(n + 2), intensity = sigmoid(a (i_g - b)) with i_g = sum ground intensity /
(n_ground + 1), height = mean height above the ground / max_height_m, density = 1 - exp(-n / density_scale).
Plus the observation count n and the static-vehicle layer n_static / (n_static + n). A cell without
points gets each layer's fill from the same formulas. Crops come out as samples store them (uint8 k/255). Every sweep
also goes into its pose-graph node's raster (node frame, half the cell size), from which the tiles
a closure moved are rebuilt (docs/architecture.md, stage 5).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from agent.perception.bev.store import SpillStore
from agent.slam.pose_graph import Anchor
from core.config import Section
from replay.schema import LAYERS, Detection, Sweep, from_unit_u8

log = logging.getLogger(__name__)

SUMS = ("n_road", "n_cam", "intensity_road", "red", "green", "blue",  # the camera's
        "n", "n_ground", "intensity_ground", "height", "n_static")  # the lidar's; n_static last
KEEP, STATIC, MOVING = 0, 1, 2
_LOCAL_BITS = 20  # a cell within a tile of up to 1024 px, tile indices of up to ±2**19 (27,000 km at 0.2 m x 256)
_LOCAL_MASK = (1 << _LOCAL_BITS) - 1
_TILE_OFFSET = 1 << (_LOCAL_BITS - 1)


class BevConfig(Section):
    """`[agent.bev]`."""

    resolution_m: float = Field(0.2, gt=0)
    tile_px: int = Field(256, ge=16, le=1 << (_LOCAL_BITS // 2))
    max_height_m: float = 3.0
    ground_clearance_m: float = Field(0.2, gt=0)  # a return this near the ground height is a ground return
    density_scale: float = Field(8.0, gt=0)  # returns per cell at which density reaches 1 - 1/e
    road_threshold: float = Field(0.5, gt=0, lt=1)
    # recalibrated for the simulated lidar: asphalt returns ~0.02-0.07, paint ~0.3-0.8; slope x
    # midpoint stays 3.6 so that i_bar = 0 still gives 0.027 (docs/method.md §2)
    intensity_slope: float = Field(24.0, gt=0)
    intensity_midpoint: float = Field(0.15, gt=0)
    box_margin_m: float = Field(0.3, ge=0)
    keep_radius_m: float = Field(250.0, gt=0)
    spill: Literal["disk", "drop"] = "disk"
    rebuild_budget_ms: float = Field(15.0, gt=0)  # per frame, for re-rendering tiles a closure made stale
    rebuild_tiles: int = Field(4, ge=1)  # stale tiles re-rendered together, nearest the robot first
    # only stale tiles this near are re-rendered; farther ones wait until the robot comes back (each
    # closure made the whole loop stale again, and the frame loop re-rendered it from disk, node by node)
    rebuild_radius_m: float = Field(150.0, gt=0)


@dataclass(frozen=True, slots=True)
class BevCrop:
    """A heading-up crop as samples store it: the nine layers, the observation count, the static-vehicle layer."""

    maps: np.ndarray  # (9, H, W) uint8 k/255 (replay/schema.py to_unit_u8), replay/schema.py LAYERS
    count: np.ndarray  # (H, W) float32, kept lidar returns per cell (static vehicles' apart)
    static: np.ndarray | None  # (H, W) uint8 k/255, P(static vehicle); None when not asked for (`Mosaic.layers`)


def classify_points(points_lidar: np.ndarray, detections: tuple[Detection, ...], moving: np.ndarray,
                    margin_m: float) -> np.ndarray:
    """(N,) KEEP / STATIC / MOVING per point, from this sweep's boxes and their tracks' motion."""
    cls = np.full(len(points_lidar), KEEP, np.int8)
    x, y = (np.ascontiguousarray(points_lidar[:, k], np.float32) for k in (0, 1))
    for det, mov in zip(detections, moving, strict=True):
        half = np.asarray(det.size_m) / 2 + margin_m
        # a cheap circle test first; the exact box test runs on the few points inside it
        near = np.flatnonzero((x - det.center_m[0]) ** 2 + (y - det.center_m[1]) ** 2 <= half[0] ** 2 + half[1] ** 2)
        d = points_lidar[near] - det.center_m
        c, s = np.cos(det.yaw_rad), np.sin(det.yaw_rad)
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
        inside = near[np.all(np.abs(local) <= half, axis=1)]
        cls[inside] = np.maximum(cls[inside], MOVING if mov else STATIC)
    return cls


class BevMap:
    """Verbs: `accumulate` a sweep, `reanchor` after a closure, `split` at a pose jump, `crop` around any pose."""

    def __init__(self, cfg: BevConfig, spill_dir: Path | None) -> None:
        self._cfg = cfg
        on_disk = spill_dir if cfg.spill == "disk" else None
        self.tiles = SpillStore(on_disk / "tiles" if on_disk else None, "tile")
        self.nodes = SpillStore(on_disk / "nodes" if on_disk else None, "node", replaced_only=True)
        self._pending: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._node_tiles: dict[int, set[tuple[int, int]]] = {}
        self._node_radius: dict[int, float] = {}  # m, how far a node's cells reach from its origin
        self._spill_nodes = on_disk is not None
        self._open_node: int | None = None
        self.stale: set[tuple[int, int]] = set()  # tiles whose sums predate a closure
        self._job: _Rebuild | None = None
        self._mosaic_buf = np.empty(0, np.float32)  # storage of this thread's crops (`crop_layers`)

    def accumulate(self, sweep: Sweep, points_base: np.ndarray, point_class: np.ndarray,
                   T_world_base: np.ndarray, anchor: Anchor, height_m: np.ndarray) -> None:
        """Add one deskewed sweep (base frame) to the tiles and to its node's raster.

        Args:
            height_m: (N,) each point's height above the ground (agent/perception/ground.py).
        """
        keep = (points_base[:, 2] <= self._cfg.max_height_m) & (point_class != MOVING)  # docs/method.md §2
        kept = np.flatnonzero(keep)  # once, for the arrays indexed by it
        p, vals = points_base[kept], self._point_sums(sweep, kept, point_class[kept], height_m[kept])
        xy_world = p[:, :2] @ T_world_base[:2, :2].T + T_world_base[:2, 3]
        self._splat(xy_world, vals, self._node_tiles.setdefault(anchor.node_id, set()))
        # node raster: half-size cells in the node frame, summed per sweep
        xy_node = p[:, :2] @ anchor.T_node_base[:2, :2].T + anchor.T_node_base[:2, 3]
        if len(xy_node):
            reach = float(np.sqrt(np.einsum("ij,ij->i", xy_node, xy_node).max()))
            self._node_radius[anchor.node_id] = max(self._node_radius.get(anchor.node_id, 0.0), reach)
        # kept per point until the fold: at half the cell size a sweep's points hardly share cells, so
        # summing each sweep first cost time for nothing
        pending = self._pending.setdefault(anchor.node_id, [])
        pending.append((np.floor(xy_node / (self._cfg.resolution_m / 2)).astype(np.int64), vals))
        if len(pending) >= _FOLD_SWEEPS:
            self._node_cells(anchor.node_id)  # folded as we go: closing a node never folds hundreds at once
        if anchor.node_id != self._open_node:
            previous, self._open_node = self._open_node, anchor.node_id
            self._close_node(previous)

    def split(self) -> int:
        """The pose jumped: forget every tile and node raster, so no crop mixes cells of two segments of
        the run (agent/slam/continuity.py); returns the tiles dropped. Memory and spill files go with them."""
        dropped = self.tiles.clear()
        self.nodes.clear()
        self._pending.clear()
        self._node_tiles.clear()
        self._node_radius.clear()
        self.stale.clear()
        self._open_node, self._job = None, None
        log.info("BEV map reset at a pose jump: %d tiles dropped", dropped)
        return dropped

    def reanchor(self, moved: Iterable[int], T_world_node: Callable[[int], np.ndarray]) -> int:
        """Mark every tile a moved node touches now or may touch at its new pose stale; returns their number.

        `rebuild` re-renders them, a frame's budget at a time: re-rendering all at once stalled the frame
        loop at each closure on a long drive, every node of the loop having moved.
        """
        self._job = None  # a rebuild in progress used the old poses
        cell = self._cfg.resolution_m * self._cfg.tile_px
        before = len(self.stale)
        for n in (n for n in moved if n in self._node_tiles):  # a node of an earlier segment is forgotten
            self.stale |= self._node_tiles[n]
            x, y = T_world_node(n)[:2, 3]
            r = self._node_radius.get(n, 0.0) + self._cfg.resolution_m
            ti, tj = np.meshgrid(np.arange(np.floor((x - r) / cell), np.floor((x + r) / cell) + 1),
                                 np.arange(np.floor((y - r) / cell), np.floor((y + r) / cell) + 1), indexing="ij")
            self.stale |= {(int(a), int(b)) for a, b in zip(ti.ravel(), tj.ravel(), strict=True)}
        return len(self.stale) - before

    def rebuild(self, xy_robot: np.ndarray, T_world_node: Callable[[int], np.ndarray],
                budget_s: float | None = None) -> int:
        """Re-render the stale tiles within `rebuild_radius_m` of the robot from the node rasters for up to
        `budget_s` (default: the configured budget; `math.inf`: all of them); returns how many were replaced.
        Farther stale tiles keep their sums until the robot comes near them again.

        A batch of tiles nearest the robot is rendered into scratch tiles node by node and swapped in
        whole once every node reaching it is in, so a crop never sees a half-rendered tile. The open
        node and nodes started meanwhile are rendered at the swap, after their last sweep.
        """
        deadline = time.perf_counter() + (self._cfg.rebuild_budget_ms / 1e3 if budget_s is None else budget_s)
        done = 0
        while self.stale and time.perf_counter() < deadline:
            if self._job is None:
                self._job = self._start_job(xy_robot, T_world_node)
                if self._job is None:  # none near the robot
                    break
            job = self._job
            while (job.nodes or job.current) and time.perf_counter() < deadline:
                if job.current is None:
                    job.current = self._cells_in(job, job.nodes.pop(), T_world_node)
                else:
                    self._render_chunk(job)
            if job.nodes or job.current:
                break
            for n in sorted(set(self._node_tiles) - job.frozen):  # the open node, and any started meanwhile
                job.current = self._cells_in(job, n, T_world_node)
                while job.current:
                    self._render_chunk(job)
            for key in job.tiles:
                if key in job.scratch:
                    self.tiles.put(key, job.scratch[key])
                elif key in self.tiles:
                    self.tiles.drop(key)
            self.stale -= job.tiles
            done += len(job.tiles)
            self._job = None
        return done

    def _start_job(self, xy_robot: np.ndarray, T_world_node: Callable[[int], np.ndarray]) -> _Rebuild | None:
        cell = self._cfg.resolution_m * self._cfg.tile_px
        stale = sorted(self.stale)
        distance = np.hypot(*((np.array(stale, np.float64) + 0.5) * cell - xy_robot[:2]).T)
        nearest = np.argsort(distance, kind="stable")[:self._cfg.rebuild_tiles]
        tiles = {stale[k] for k in nearest if distance[k] <= self._cfg.rebuild_radius_m}
        if not tiles:
            return None
        lo = np.min([np.array(t) * cell for t in tiles], axis=0)
        hi = np.max([(np.array(t) + 1) * cell for t in tiles], axis=0)  # a box around the batch

        def reaches(n: int) -> bool:
            c = T_world_node(n)[:2, 3]
            gap = np.maximum(np.maximum(lo - c, c - hi), 0.0)  # from the node's origin to the box
            return bool(np.hypot(*gap) <= self._node_radius.get(n, 0.0) + self._cfg.resolution_m)

        frozen = {n for n in self._node_tiles if n != self._open_node}
        return _Rebuild(tiles, lo, hi, sorted((n for n in frozen if reaches(n)), reverse=True), frozen)

    def _cells_in(self, job: _Rebuild, n: int, T_world_node: Callable[[int], np.ndarray]) -> _NodePart:
        """Node n's cells at its current pose that fall in the job's tiles (its raster then leaves memory)."""
        cells = self._node_cells(n)
        self._close_node(n)
        if cells is None:
            return _NodePart(n, np.zeros((0, 2)), np.zeros((0, len(SUMS)), np.float32))
        xy = self._cells_to_world(cells[0], T_world_node(n))
        inside = np.all((xy >= job.lo) & (xy < job.hi), axis=1)
        return _NodePart(n, xy[inside], cells[1][inside])

    def _render_chunk(self, job: _Rebuild) -> None:
        """The next cells of the node in hand into the scratch tiles; its footprint is updated when it is done."""
        part = job.current
        end = part.done + _REBUILD_CHUNK
        self._splat(part.xy[part.done:end], part.sums[part.done:end], part.touched, only=job.tiles, into=job.scratch)
        part.done = end
        if end >= len(part.xy):
            self._node_tiles[part.node] = (self._node_tiles.get(part.node, set()) - job.tiles) | part.touched
            job.current = None

    def crop(self, T_world_center: np.ndarray, size_px: int, res_m: float) -> np.ndarray:
        """(9, size_px, size_px) float32 heading-up layers around a pose (docs/method.md §1), k/255."""
        return from_unit_u8(self.crop_layers(T_world_center, size_px, res_m).maps)

    def crop_layers(self, T_world_center: np.ndarray, size_px: int, res_m: float) -> BevCrop:
        """Channels, counts and static layer of a heading-up crop; row 0 is ahead of the pose."""
        mosaic = self.mosaic(T_world_center, size_px, res_m, self._mosaic_buf)
        self._mosaic_buf = mosaic.storage  # the same, or a larger one kept for the next crop
        return mosaic.layers()

    def evict(self, xy_robot: np.ndarray, T_world_node: Callable[[int], np.ndarray]) -> int:
        """Push tiles and node rasters beyond keep_radius_m out of memory; returns how many."""
        r, side = self._cfg.keep_radius_m, self._cfg.tile_px * self._cfg.resolution_m

        def far_tile(k: tuple[int, int]) -> bool:
            return bool(np.hypot((k[0] + 0.5) * side - xy_robot[0], (k[1] + 0.5) * side - xy_robot[1]) > r)

        def far_node(n: int) -> bool:
            return bool(np.hypot(*(T_world_node(n)[:2, 3] - xy_robot[:2])) > r)

        for n in [n for n in self._pending if far_node(n)]:
            self._node_cells(n)  # fold pending sweeps in before the raster leaves memory
        return self.tiles.evict(far_tile) + self.nodes.evict(lambda n: n not in self._pending and far_node(n))

    def _close_node(self, n: int | None) -> None:
        """A finished node's raster (~25 MB at 0.1 m over a 20 m stretch) goes to disk until a closure
        needs it; without a spill directory it stays in memory until it is far (`evict`)."""
        if n is None or n == self._open_node or not self._spill_nodes:
            return
        self._node_cells(n)  # fold its pending sweeps in
        self.nodes.evict(lambda k: k == n)

    def _point_sums(self, sweep: Sweep, index: np.ndarray, cls: np.ndarray, height_m: np.ndarray) -> np.ndarray:
        """(N, 11) float32 per point of `index`, in `SUMS` order; `height_m` (N,) above the ground."""
        kept = cls == KEEP
        road_prob = sweep.road_prob[index]
        labelled = np.isfinite(road_prob) & kept  # the camera saw it
        road = labelled & (road_prob >= self._cfg.road_threshold)
        ground = kept & (np.abs(height_m) <= self._cfg.ground_clearance_m)
        intensity = sweep.intensity[index]
        out = np.empty((len(cls), len(SUMS)), np.float32)
        out[:, 0], out[:, 1] = road, labelled
        out[:, 2] = intensity * road
        out[:, 3:6] = sweep.rgb[index]
        out[~labelled, 3:6] = 0.0
        out[:, 6], out[:, 7] = kept, ground
        out[:, 8] = intensity * ground
        out[:, 9] = height_m * kept
        out[:, 10] = cls == STATIC
        return out

    def _splat(self, xy_world: np.ndarray, vals: np.ndarray, footprint: set, only: set | None = None,
               into: dict | None = None) -> None:
        """Add per-point values to the tiles (or to the scratch tiles `into`), recording the tiles touched."""
        if not len(xy_world):
            return
        T = self._cfg.tile_px
        keys, sums = _tile_cell_sums(np.floor(xy_world / self._cfg.resolution_m).astype(np.int64), T, vals)
        # keys are sorted tile first, so each tile's cells are one slice
        tile = keys >> _LOCAL_BITS
        starts = np.flatnonzero(np.r_[True, tile[1:] != tile[:-1]])
        for a, b in zip(starts.tolist(), [*starts[1:].tolist(), len(keys)], strict=True):
            t = int(tile[a])
            key = ((t >> _LOCAL_BITS) - _TILE_OFFSET, (t & _LOCAL_MASK) - _TILE_OFFSET)
            if only is not None and key not in only:
                continue
            footprint.add(key)
            entry = self.tiles.get(key) if into is None else into.get(key)
            if entry is None:
                entry = {"sums": np.zeros((len(SUMS), T, T), np.float32)}
                if into is None:
                    self.tiles.put(key, entry)
                else:
                    into[key] = entry
            entry["sums"].reshape(len(SUMS), T * T)[:, keys[a:b] & _LOCAL_MASK] += sums[:, a:b]

    def _node_cells(self, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(keys (K, 2), sums (K, 11)) of node n in its own frame, folding in pending sweeps."""
        entry = self.nodes.get(n)
        parts = self._pending.pop(n, [])
        if not parts:  # folded already: its keys are unique (re-folding a finished node for every rebuild that
            # reads it, twice, cost frame loop CPU every frame after each closure)
            return None if entry is None else (entry["keys"], entry["sums"])
        keys, sums = _cell_sums(np.vstack([k for k, _ in parts]), np.vstack([s for _, s in parts]))
        if entry is not None:
            keys, sums = _merge_cells(entry["keys"], entry["sums"], keys, sums)
        self.nodes.put(n, {"keys": keys, "sums": sums})
        return keys, sums

    def _cells_to_world(self, keys: np.ndarray, T_world_node: np.ndarray) -> np.ndarray:
        xy = (keys + 0.5) * (self._cfg.resolution_m / 2)
        return xy @ T_world_node[:2, :2].T + T_world_node[:2, 3]

    def mosaic(self, T_world_center: np.ndarray, size_px: int, res_m: float, out: np.ndarray | None = None) -> Mosaic:
        """The map's part of a heading-up crop: the sums under it copied out of the tiles, and the map from
        crop pixels into them. `Mosaic.layers` finishes the crop and may run on another thread.

        Crop pixel (col c, row r) sits at p = p_e + R(psi - pi/2) (x, y) with x = res (c + 1/2 - N/2),
        y = res (N/2 - r - 1/2) (docs/method.md §1); one affine map takes it to world cell indices.

        Args:
            out: flat float32 storage to copy into when it is large enough (else a new array); the
                mosaic is valid until it is reused.
        """
        return self.mosaics([T_world_center], size_px, res_m, out)[0]

    def mosaics(self, centres: Sequence[np.ndarray], size_px: int, res_m: float,
                out: np.ndarray | None = None) -> list[Mosaic]:
        """`mosaic` for several crops at once, from one copy of the cells under all of them (their `storage`
        is shared). A frame's sample crops (one opening, one finishing 10 m back) overlap mostly: copied
        apart, the copies were a large share of the realtime frame loop."""
        cell = self._cfg.resolution_m
        maps = []  # per crop: (2, 3) crop pixel -> world cell (i, j) as (j, i), before the mosaic's offset
        corners = []
        for T in centres:
            R = T[:2, :2] @ np.array([[0.0, 1.0], [-1.0, 0.0]])  # heading-up -> world
            # world xy of a crop pixel: A @ (c, r) + b
            A = R @ np.diag([res_m, -res_m])
            b = R @ (res_m * np.array([0.5 - size_px / 2, size_px / 2 - 0.5])) + T[:2, 3]
            corners.append(np.array([[0, 0], [size_px - 1, 0], [0, size_px - 1], [size_px - 1, size_px - 1]]) @ A.T + b)
            # OpenCV's source image has x = column = j - j0 and y = row = i - i0, pixel centres on integers
            maps.append(np.c_[np.vstack([A[1], A[0]]) / cell, np.array([b[1], b[0]]) / cell - 0.5])
        every = np.vstack(corners)
        lo = np.floor(every.min(0) / cell).astype(np.int64) - 1  # world cell (i, j) of the mosaic origin
        hi = np.floor(every.max(0) / cell).astype(np.int64) + 2
        sums = self._copy_sums(lo, hi, out)
        shift = np.array([0.0, 0.0, -lo[1], 0.0, 0.0, -lo[0]]).reshape(2, 3)
        return [Mosaic(sums, M + shift, size_px, self._cfg) for M in maps]

    def _copy_sums(self, lo: np.ndarray, hi: np.ndarray, out: np.ndarray | None) -> np.ndarray:
        """(11, hi_i - lo_i, hi_j - lo_j) sums of the world cells [lo, hi), zeros where unmapped.

        Written into `out` when it is large enough: a fresh 15 MB mosaic a crop, zeroed and then mostly
        overwritten, cost as much as the warps. Each cell is written once.
        """
        T = self._cfg.tile_px
        shape = (len(SUMS), int(hi[0] - lo[0]), int(hi[1] - lo[1]))
        n = int(np.prod(shape))
        sums = (out[:n] if out is not None and out.size >= n else np.empty(n, np.float32)).reshape(shape)
        for ti in range(lo[0] // T, (hi[0] - 1) // T + 1):
            for tj in range(lo[1] // T, (hi[1] - 1) // T + 1):
                entry = self.tiles.get((ti, tj)) if (ti, tj) in self.tiles else None
                i0, i1 = max(lo[0], ti * T), min(hi[0], (ti + 1) * T)
                j0, j1 = max(lo[1], tj * T), min(hi[1], (tj + 1) * T)
                cells = sums[:, i0 - lo[0]:i1 - lo[0], j0 - lo[1]:j1 - lo[1]]
                if entry is None:
                    cells.fill(0.0)
                else:
                    cells[...] = entry["sums"][:, i0 - ti * T:i1 - ti * T, j0 - tj * T:j1 - tj * T]
        return sums


@dataclass(frozen=True, slots=True)
class Mosaic:
    """The map cells under a crop, copied out of the tiles, and what it takes to finish the crop."""

    sums: np.ndarray  # (11, ni, nj) float32 `SUMS` of world cells; rows follow world x cells, columns y
    M: np.ndarray  # (2, 3) crop pixel (col, row) -> mosaic (col, row), for cv2's WARP_INVERSE_MAP
    size_px: int
    cfg: BevConfig  # the layers' constants

    @property
    def storage(self) -> np.ndarray:
        """The flat float32 array holding `sums` (the `out` given to `BevMap.mosaic`, or a new one)."""
        return self.sums.base if self.sums.base is not None else self.sums

    def layers(self, static: bool = True) -> BevCrop:
        """The crop: the sums resampled (nearest) and turned into the layers; reads nothing of the map.

        `static=False` leaves the static-vehicle layer out (a sample's present crop never stores it).
        """
        n = self.size_px
        s = np.empty((len(SUMS) if static else len(SUMS) - 1, n, n), np.float32)
        for ch, dst in zip(self.sums, s, strict=False):  # n_static is the last of SUMS
            cv2.warpAffine(ch, self.M, (n, n), dst=dst, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return self._channels(s)

    def _channels(self, s: np.ndarray) -> BevCrop:
        """The layers from the sums, straight to k/255: cv2's saturating round replaces numpy's clip, rint and
        cast, and no float layer is kept, much faster than deriving floats first (two 512 px crops a frame)."""
        cfg = self.cfg
        maps = np.empty((len(LAYERS), *s.shape[1:]), np.uint8)
        n_road, n_cam, n, n_ground = s[0], s[1], s[6], s[7]
        road1 = n_road + 1.0
        maps[0] = cv2.convertScaleAbs(road1 / (n_cam + 2.0), alpha=255.0)  # r
        maps[1] = self._sigmoid_u8(s[2] / road1)  # eps of i_bar
        per_labelled = 1.0 / np.maximum(n_cam, 1.0)
        for c in range(3):
            maps[2 + c] = cv2.convertScaleAbs(s[3 + c] * per_labelled)  # mean colour, already 0..255
        ground1 = n_ground + 1.0
        maps[5] = cv2.convertScaleAbs(ground1 / (n + 2.0), alpha=255.0)  # ground
        maps[6] = self._sigmoid_u8(s[8] / ground1)  # intensity of i_g
        height = s[9] / np.maximum(n, 1.0)
        np.maximum(height, 0.0, out=height)  # convertScaleAbs takes |x|: below the ground reads 0; above 1 saturates
        maps[7] = cv2.convertScaleAbs(height, alpha=255.0 / cfg.max_height_m)  # height
        empty = np.exp(n * (-1.0 / cfg.density_scale))
        maps[8] = cv2.convertScaleAbs(1.0 - empty, alpha=255.0)  # density
        static = None
        if len(s) == len(SUMS):
            n_static = s[10]
            static = cv2.convertScaleAbs(n_static / np.maximum(n_static + n, 1.0), alpha=255.0)
        return BevCrop(maps, n, static)

    def _sigmoid_u8(self, x: np.ndarray) -> np.ndarray:
        """sigmoid(a (x - b)) as k/255, computed in place in x (a, b: the intensity calibration)."""
        x -= self.cfg.intensity_midpoint
        x *= -self.cfg.intensity_slope
        np.exp(x, out=x)
        x += 1.0
        return cv2.convertScaleAbs(1.0 / x, alpha=255.0)


@dataclass(slots=True)
class _NodePart:
    """The cells of one node that fall in a rebuild's tiles, rendered a chunk at a time."""

    node: int
    xy: np.ndarray  # (K, 2) world xy of the cells
    sums: np.ndarray  # (K, 11) their sums
    done: int = 0  # cells rendered so far
    touched: set = field(default_factory=set)  # tiles they landed in


@dataclass(slots=True)
class _Rebuild:
    """A batch of stale tiles being re-rendered (`BevMap.rebuild`)."""

    tiles: set[tuple[int, int]]
    lo: np.ndarray  # (2,) m, world box of the tiles
    hi: np.ndarray
    nodes: list[int]  # finished nodes still to render into the scratch tiles
    frozen: set[int]  # the nodes that were finished when the batch started
    scratch: dict[tuple[int, int], dict[str, np.ndarray]] = field(default_factory=dict)
    current: _NodePart | None = None


_REBUILD_CHUNK = 40_000  # cells per step of a rebuild: small, so the frame budget holds

_OFFSET = 1 << 28  # cells of up to ±2.7e8 px; (2 * _OFFSET) << 32 stays below 2**63
# pending sweeps of a node folded into its raster this often: a robot standing at a light for a minute
# left 600 sweeps to fold when it drove on, a stall that cost realtime frames
_FOLD_SWEEPS = 10


def _cell_sums(cells: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum (N, C) values per unique (N, 2) integer cell; returns ((K, 2) cells, (K, C) sums)."""
    if not len(cells):
        return np.zeros((0, 2), np.int64), np.zeros((0, vals.shape[1]), np.float32)
    keys, inv = np.unique(_flat(cells), return_inverse=True)
    sums = np.stack([np.bincount(inv, weights=v, minlength=len(keys)) for v in vals.T], 1)
    cells_out = np.stack([(keys >> 32) - _OFFSET, (keys & 0xFFFFFFFF) - _OFFSET], 1)
    return cells_out, sums.astype(np.float32)


def _tile_cell_sums(cells: np.ndarray, tile_px: int, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum (N, C) values per unique (N, 2) integer cell; returns ((K,) keys sorted tile first, (C, K) sums).

    A key is (tile i, tile j, cell within the tile) in 20 bits each, so a tile's cells are one slice of the
    sorted keys: finding each tile's cells by a second unique and a mask per tile cost time every sweep.
    """
    ti, li = np.divmod(cells[:, 0], tile_px)
    tj, lj = np.divmod(cells[:, 1], tile_px)
    flat = ((ti + _TILE_OFFSET) << _LOCAL_BITS | (tj + _TILE_OFFSET)) << _LOCAL_BITS | (li * tile_px + lj)
    keys, inv = np.unique(flat, return_inverse=True)
    sums = np.stack([np.bincount(inv, weights=v, minlength=len(keys)) for v in vals.T]).astype(np.float32)
    return keys, sums


def _flat(cells: np.ndarray) -> np.ndarray:
    """One int64 key per (N, 2) cell, ordered as the cells: a 1-D unique is several times faster."""
    return (cells[:, 0] + _OFFSET) << 32 | (cells[:, 1] + _OFFSET)


def _merge_cells(a_keys: np.ndarray, a_sums: np.ndarray, b_keys: np.ndarray,
                 b_sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_cell_sums` of two cell sets it returned, without sorting them again: b's cells found in a are
    added, the rest inserted in order. Folding sweeps into a large node raster re-sorted it
    whole, several times slower than this merge."""
    fa, fb = _flat(a_keys), _flat(b_keys)
    pos = np.searchsorted(fa, fb)
    hit = pos < len(fa)
    hit[hit] = fa[pos[hit]] == fb[hit]
    new = np.flatnonzero(~hit)
    at = pos[new] + np.arange(len(new))  # where b's new cells land among the merged ones
    from_a = np.ones(len(fa) + len(new), bool)
    from_a[at] = False
    a_at = np.flatnonzero(from_a)
    keys = np.empty((len(from_a), 2), np.int64)
    sums = np.empty((len(from_a), a_sums.shape[1]), np.float32)
    keys[a_at], keys[at] = a_keys, b_keys[new]
    sums[a_at], sums[at] = a_sums, b_sums[new]
    sums[a_at[pos[hit]]] += b_sums[hit]
    return keys, sums
