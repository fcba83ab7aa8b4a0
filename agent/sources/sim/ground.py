"""The ground of the simulated town as a material raster, rendered lazily in tiles.

Implements the ray caster's `Ground` protocol: material and surface height for any world point.
Roads lie at 0 m; sidewalks and terrain stand at the curb height. Each tile also keeps the distance
to the nearest road edge, which is where the segmenter model gets confused (camera.py).
"""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np
import shapely
from shapely.strtree import STRtree

from agent.sources.sim import materials as mat
from agent.sources.sim.scene import GroundLayers, polygons

TILE_PX = 512
_SHIFT = 4  # cv2.fillPoly sub-pixel bits
_MAX_TILES = 48


class GroundRaster:
    """Material and road-edge distance of the ground, tile by tile (LRU cached)."""

    def __init__(self, layers: GroundLayers, resolution_m: float, curb_height_m: float) -> None:
        self._res = resolution_m
        self._tile_m = TILE_PX * resolution_m
        self._curb = np.float32(curb_height_m)
        flat = [polygons(layers.sidewalk_zone)] + [[p for g in parts for p in polygons(g)] for parts in
                                                   (layers.road_parts, layers.paint_white, layers.paint_yellow)]
        ids = (mat.ID["sidewalk"], mat.ID["asphalt"], mat.ID["paint_white"], mat.ID["paint_yellow"])
        self._layers = [(tuple(polys), material) for polys, material in zip(flat, ids, strict=True)]
        self._trees = [STRtree(list(polys)) if polys else None for polys, _ in self._layers]
        self._tiles: OrderedDict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) world points -> (material (N,) uint8, surface height (N,) float32 m)."""
        material, _ = self.lookup(xy)
        height = np.where(mat.IS_ROAD[material], np.float32(0), self._curb).astype(np.float32)
        return material, height

    def lookup(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) world points -> (material (N,) uint8, distance to the nearest road edge (N,) float32 m)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        material = np.empty(len(xy), np.uint8)
        edge_m = np.empty(len(xy), np.float32)
        if not len(xy):
            return material, edge_m
        # per column, contiguous: reductions over an (N, 2) array's axis 0 and its row gathers took most of
        # the lookup (the lidar asks for every ray's ground point)
        x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
        ti, tj = np.floor(x / self._tile_m).astype(np.int64), np.floor(y / self._tile_m).astype(np.int64)
        col = np.clip(((x - ti * self._tile_m) / self._res).astype(np.int64), 0, TILE_PX - 1)
        row = np.clip(TILE_PX - 1 - ((y - tj * self._tile_m) / self._res).astype(np.int64), 0, TILE_PX - 1)
        pixel = row * TILE_PX + col
        i0, j0 = int(ti.min()), int(tj.min())
        span_j = int(tj.max()) - j0 + 1
        key = (ti - i0) * span_j + (tj - j0)  # a sweep touches a handful of tiles
        for k in np.flatnonzero(np.bincount(key)):
            sel = np.flatnonzero(key == k)
            mats, dist = self._tile(i0 + int(k) // span_j, j0 + int(k) % span_j)
            at = pixel[sel]
            material[sel] = mats.ravel()[at]
            edge_m[sel] = dist.ravel()[at]
        return material, edge_m

    def tile(self, i: int, j: int) -> np.ndarray:
        """Material ids of tile (i, j), row 0 at the top (north), for previews and tests."""
        return self._tile(i, j)[0]

    def _tile(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        key = (i, j)
        if key in self._tiles:
            self._tiles.move_to_end(key)
            return self._tiles[key]
        tile = self._render(i, j)
        self._tiles[key] = tile
        if len(self._tiles) > _MAX_TILES:
            self._tiles.popitem(last=False)
        return tile

    def _render(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        x0, y0 = i * self._tile_m, j * self._tile_m
        box = shapely.box(x0, y0, x0 + self._tile_m, y0 + self._tile_m)
        img = np.full((TILE_PX, TILE_PX), mat.ID["terrain"], np.uint8)
        for (polys, material), tree in zip(self._layers, self._trees, strict=True):
            if tree is None:
                continue
            for k in tree.query(box):
                poly = polys[k]
                self._fill(img, poly.exterior.coords, material, x0, y0)
                for hole in poly.interiors:  # only the sidewalk zone has holes: the blocks inside
                    self._fill(img, hole.coords, mat.ID["terrain"], x0, y0)
        road = mat.IS_ROAD[img].astype(np.uint8)
        inside = cv2.distanceTransform(road, cv2.DIST_L2, 3)
        outside = cv2.distanceTransform(1 - road, cv2.DIST_L2, 3)
        edge_m = (np.maximum(inside, outside) * self._res).astype(np.float32)
        return img, edge_m

    def _fill(self, img: np.ndarray, coords, value: int, x0: float, y0: float) -> None:
        xy = np.asarray(coords)[:, :2]
        px = np.empty_like(xy)
        px[:, 0] = (xy[:, 0] - x0) / self._res
        px[:, 1] = TILE_PX - (xy[:, 1] - y0) / self._res
        pts = np.round((px - 0.5) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(img, [pts], int(value), lineType=cv2.LINE_8, shift=_SHIFT)
