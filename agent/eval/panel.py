"""An evaluation panel row per sample: input, SLP, DP as a colour wheel, graph over ground truth.

Each tile is the (N, N) evaluation grid as an RGB uint8 image, heading up. The DP wheel shows at
every cell the hue of the DP's mean heading (east red, north yellow-green, west cyan, south
violet: hue = heading) with the brightness of the SLP times the DP's concentration (the length
of its mean resultant), so confident directions on lanes are bright and uncertain ones dark.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np

from agent.lanes.graph import LaneGraph
from agent.lanes.raster import TWO_PI, Grid, bin_centres, crop_polylines, integer_vertices

log = logging.getLogger(__name__)

GT_RGB = (90, 200, 90)
EDGE_RGB = (255, 80, 40)
NODE_RGB = (255, 255, 255)


def rgb_input(bev: np.ndarray) -> np.ndarray:
    """(N, N, 3) uint8: the BEV's colour channels (docs/method.md §2), road posterior where no colour was seen."""
    rgb = np.moveaxis(bev[2:5], 0, -1).astype(np.float32)
    grey = np.repeat(bev[0][..., None], 3, axis=-1)
    out = np.where(rgb.sum(-1, keepdims=True) > 0, rgb, grey)
    return (np.clip(out, 0, 1) * 255).astype(np.uint8)


def slp_image(slp: np.ndarray) -> np.ndarray:
    """(N, N, 3) uint8 heat map of SLP probabilities."""
    grey = (np.clip(slp, 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def dp_wheel(dp: np.ndarray, slp: np.ndarray) -> np.ndarray:
    """(N, N, 3) uint8: hue = DP mean heading, value = SLP x concentration of the DP."""
    c = bin_centres(dp.shape[0])
    x = np.tensordot(np.cos(c), dp, axes=1)
    y = np.tensordot(np.sin(c), dp, axes=1)
    hue = np.mod(np.arctan2(y, x), TWO_PI) / TWO_PI * 180  # opencv hue runs 0..180
    value = np.clip(np.hypot(x, y) * slp, 0, 1) * 255
    hsv = np.stack([hue, np.full_like(hue, 255), value], axis=-1).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def graph_over_gt(graph: LaneGraph, gt_xy_m: Sequence[np.ndarray], grid: Grid) -> np.ndarray:
    """(N, N, 3) uint8: GT centrelines (green) under the graph's edges (orange) and nodes (white)."""
    img = np.zeros((grid.size_px, grid.size_px, 3), np.uint8)
    for lines, colour, width in ((gt_xy_m, GT_RGB, 3), (graph.edge_polylines_m(), EDGE_RGB, 1)):
        pts = [integer_vertices(p, grid)[:, ::-1].reshape(-1, 1, 2) for p in crop_polylines(lines, grid)]
        if pts:
            cv2.polylines(img, [np.ascontiguousarray(p, np.int32) for p in pts], False, colour, width)
    for node in graph.nodes:
        r, c = np.rint(node.rc_px).astype(int)
        cv2.circle(img, (int(c), int(r)), 2, NODE_RGB, -1)
    return img


def panel_row(
    bev: np.ndarray, slp: np.ndarray, dp: np.ndarray, graph: LaneGraph, gt_xy_m: Sequence[np.ndarray], grid: Grid
) -> np.ndarray:
    """(N, 4 N + 3 gap, 3) uint8: input | SLP | DP wheel | graph over GT, with 2 px gaps."""
    tiles = [rgb_input(bev), slp_image(slp), dp_wheel(dp, slp), graph_over_gt(graph, gt_xy_m, grid)]
    gap = np.full((grid.size_px, 2, 3), 40, np.uint8)
    return np.concatenate([t for tile in tiles for t in (tile, gap)][:-1], axis=1)


def write_panel(rows: Sequence[np.ndarray], path) -> None:
    """Stack rows (2 px apart) and write them as a PNG."""
    gap = np.full((2, rows[0].shape[1], 3), 40, np.uint8)
    img = np.concatenate([t for row in rows for t in (row, gap)][:-1], axis=0)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write the panel PNG {path}")
