"""Cameras + a road segmenter, as what they add to each lidar point: a colour and P(road).

Real pipelines project lidar points into images and read a segmentation there (docs/method.md
§2). We model the result: the true surface colour with shading and noise, and a road probability
that is wrong more often far away and near road edges. Points outside the rig's field of view (or
too far) carry no colour (0) and no road value (NaN); so does every point of a robot without a camera
(`enabled = false`).
"""

from __future__ import annotations

import numpy as np

from agent.sources.sim import materials as mat
from agent.sources.sim.config import CameraConfig


class CameraModel:
    """Per-point colour and segmenter output for one sweep."""

    def __init__(self, cfg: CameraConfig) -> None:
        self._cfg = cfg

    def observe(self, points_lidar: np.ndarray, material: np.ndarray, cos_incidence: np.ndarray,
                road_edge_m: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Colour (N, 3) uint8 and P(road) (N,) float32 (NaN where unseen) for lidar-frame points.

        Args:
            points_lidar: (N, 3) lidar frame (x forward).
            material: (N,) material ids of the surfaces hit.
            cos_incidence: (N,) shading term.
            road_edge_m: (N,) distance of ground hits to the nearest road edge (inf for walls).
        """
        cfg = self._cfg
        n = len(points_lidar)
        range_m = np.linalg.norm(points_lidar[:, :2], axis=1)
        azimuth = np.arctan2(points_lidar[:, 1], points_lidar[:, 0])
        seen = (np.abs(azimuth) <= np.radians(cfg.fov_deg) / 2 + 1e-9) & (range_m <= cfg.max_range_m)
        shade = 0.65 + 0.35 * np.clip(cos_incidence, 0, 1)
        colour = mat.RGB[material] * shade[:, None] + rng.normal(0, cfg.colour_noise, (n, 3))
        rgb = np.where(seen[:, None], np.clip(colour, 0, 255), 0).astype(np.uint8)
        p_err = cfg.error_rate_near + (cfg.error_rate_far - cfg.error_rate_near) * np.clip(
            range_m / cfg.max_range_m, 0, 1)
        p_err = np.where(road_edge_m < cfg.border_width_m, np.maximum(p_err, cfg.border_error_rate), p_err)
        is_road = mat.IS_ROAD[material]
        says_road = is_road ^ (rng.random(n) < p_err)
        confidence = rng.uniform(0.6, 0.98, n)  # a calibrated-looking softmax score for the chosen class
        prob = np.where(says_road, confidence, 1 - confidence)
        road_prob = np.where(seen, prob, np.nan).astype(np.float32)
        if not cfg.enabled:  # after the draws, so the rest of the frame is the same with and without a camera
            return np.zeros_like(rgb), np.full(n, np.nan, np.float32)
        return rgb, road_prob
