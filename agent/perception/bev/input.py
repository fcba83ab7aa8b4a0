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
from replay.schema import from_unit_u8

log = logging.getLogger(__name__)

# r, eps, R, G, B of a cell without points: r = 0.5, eps = sigmoid(-3.6) = 0.027, no colour (docs/method.md §2)
UNOBSERVED = np.array([0.5, 1 / (1 + math.exp(3.6)), 0.0, 0.0, 0.0], dtype=np.float32)


def stored_bev(maps: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """A sample's uint8 BEV layers (5, N, N) as float32 in [0, 1], exactly the fill values where nothing was seen.

    k/255 cannot hold 0.5, the value of an unobserved road cell (docs/method.md §2), so the fill is re-applied.
    """
    bev = from_unit_u8(maps)
    bev[:, counts == 0] = UNOBSERVED[:, None]
    return bev


def live_bev(crop: BevCrop, factor: int = 1) -> np.ndarray:
    """A live heading-up crop as the learner sees its samples: quantised like storage, filled, then resampled.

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
