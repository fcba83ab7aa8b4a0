"""The DSLP input exactly as stored samples give it: uint8 k/255 layers, fill values where nothing was seen.

The learner trains on stored samples (learner/labels.py) and the agent infers on live crops; both
go through `stored_bev`, so the network sees at run time what it was trained on (docs/method.md §2).
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from agent.perception.bev.map import BevCrop
from replay.schema import LAYERS, from_unit_u8

log = logging.getLogger(__name__)

_DARK = 1 / (1 + math.exp(3.6))  # sigmoid(-ab) = 0.027: eps and intensity of a cell without road or ground returns
# each of LAYERS in a cell without points (docs/method.md §2): r and ground 0.5, the intensities 0.027, the rest 0
UNOBSERVED = np.array([0.5, _DARK, 0.0, 0.0, 0.0, 0.5, _DARK, 0.0, 0.0], dtype=np.float32)
CAMERA = slice(0, 5)  # r, eps, R, G, B: what only a camera gives (fill values on a lidar-only robot)
ROAD, EPS, GROUND, INTENSITY = (LAYERS.index(k) for k in ("r", "eps", "ground", "intensity"))
_HALF_U8 = 128  # the byte nearest 0.5
_UNSEEN_TOL = 1e-3  # |r - 0.5| below this: the camera did not see the cell (a byte step is 1/255)


def stored_bev(maps: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """A sample's uint8 BEV layers (9, N, N) as float32 in [0, 1], exactly the fill values where nothing was seen.

    k/255 cannot hold 0.5, the value of an unobserved road cell (docs/method.md §2), so the fill is re-applied
    where the count is 0, and byte 128 of r and ground reads as 0.5: a cell the lidar saw and the camera did not
    has r = 1/2, which must not read as road (r > 0.5).
    """
    bev = from_unit_u8(maps)
    for k in (ROAD, GROUND):
        bev[k][maps[k] == _HALF_U8] = 0.5
    bev[:, counts == 0] = UNOBSERVED[:, None]
    return bev


def road_evidence(bev: np.ndarray) -> np.ndarray:
    """(N, N) how much each cell of a (9, N, N) input looks like road: the camera's r where it saw the cell, else
    the lidar's ground share (0.5 where neither saw it). F = {evidence >= 0.5} and D = {observed, evidence > 0.5}
    (docs/method.md §2, §6, §9): on r alone, a lidar-only or camera-dropped input had no drivable cell and
    every cell feasible. The camera did not see a cell whose r is 0.5 to well within a byte's step (resampling
    the fill may leave it a float's rounding away).
    """
    return np.where(np.abs(bev[ROAD] - 0.5) < _UNSEEN_TOL, bev[GROUND], bev[ROAD])


def live_bev(crop: BevCrop, factor: int = 1) -> np.ndarray:
    """A live heading-up crop (9, N, N) as the learner sees its samples: quantised like storage, filled, then resampled.

    `crop` is taken at the stored resolution (`factor` x finer than the net's grid, 2 for the fast
    profile) and sampled like the learner's unaugmented crop of a stored canvas: bilinearly at the
    net's cell centres, so at factor 2 each cell is the mean of its four filled cells. Sampling the
    world cells at the coarse grid instead (one of four) costs a model trained at 0.4 m/px most of
    its graph F1.
    """
    bev = stored_bev(crop.maps, crop.count)
    if factor == 1:
        return bev
    n = bev.shape[-1] // factor
    src = (factor * np.arange(n) + (factor - 1) / 2).astype(np.float32)  # net cell centre on the fine grid
    map_col, map_row = np.meshgrid(src, src)
    return np.stack([cv2.remap(ch, map_col, map_row, cv2.INTER_LINEAR) for ch in bev])
