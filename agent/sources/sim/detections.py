"""A 3D box detector for vehicles in line of sight: noisy boxes, misses and false alarms, no ids.

Line of sight is decided by the lidar itself: a vehicle is detectable when at least `min_points`
returns of the sweep landed on it, so occlusion by buildings and other vehicles is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.sources.sim.config import DetectionConfig
from replay.schema import Detection


@dataclass(frozen=True, slots=True)
class Boxes:
    """Every vehicle that could be detected, world (network) frame."""

    owner: np.ndarray  # (K,) int32, the ray caster's owner id of the vehicle's walls
    center_xy: np.ndarray  # (K, 2) float64
    yaw_rad: np.ndarray  # (K,) float64
    size_m: np.ndarray  # (K, 3) float64 length, width, height
    label: tuple[str, ...]


class Detector:
    """Turns ground-truth boxes and the sweep's hit owners into detector output."""

    def __init__(self, cfg: DetectionConfig, mount_height_m: float) -> None:
        self._cfg = cfg
        self._ground_z = -mount_height_m  # the road surface in the lidar frame

    def detect(self, boxes: Boxes, hit_owner: np.ndarray, T_lidar_world: np.ndarray,
               rng: np.random.Generator) -> tuple[Detection, ...]:
        """Detections in the lidar frame at the end of the sweep."""
        cfg = self._cfg
        owners, counts = np.unique(hit_owner[hit_owner >= 0], return_counts=True)
        points = dict(zip(owners.tolist(), counts.tolist(), strict=True))
        n_pts = np.array([points.get(int(o), 0) for o in boxes.owner])
        z = boxes.size_m[:, 2] / 2
        c_world = np.c_[boxes.center_xy, z, np.ones(len(z))]
        c_lidar = (T_lidar_world @ c_world.T).T[:, :3] if len(z) else np.zeros((0, 3))
        range_m = np.linalg.norm(c_lidar[:, :2], axis=1)
        visible = (n_pts >= cfg.min_points) & (range_m <= cfg.range_m) & (rng.random(len(z)) >= cfg.miss_rate)
        yaw_offset = np.arctan2(T_lidar_world[1, 0], T_lidar_world[0, 0])
        out = []
        for k in np.flatnonzero(visible):
            sigma = cfg.position_noise_m + cfg.position_noise_per_m * range_m[k]
            centre = c_lidar[k] + rng.normal(0, sigma, 3) * np.array([1, 1, 0.3])
            size = np.maximum(boxes.size_m[k] + rng.normal(0, cfg.size_noise_m, 3), 0.3)
            yaw = _wrap(boxes.yaw_rad[k] + yaw_offset + rng.normal(0, np.radians(cfg.yaw_noise_deg)))
            score = float(np.clip(0.55 + 0.45 * (1 - np.exp(-n_pts[k] / 40)) + rng.normal(0, 0.05), 0.05, 1.0))
            out.append(Detection(centre, size, yaw, boxes.label[k], score))
        out += self._false_alarms(rng)
        return tuple(out)

    def _false_alarms(self, rng: np.random.Generator) -> list[Detection]:
        alarms = []
        for _ in range(rng.poisson(self._cfg.false_alarms_per_frame)):
            r, a = rng.uniform(5, self._cfg.range_m), rng.uniform(-np.pi, np.pi)
            centre = np.array([r * np.cos(a), r * np.sin(a), self._ground_z + 0.75])
            alarms.append(Detection(centre, np.array([4.4, 1.8, 1.5]), float(rng.uniform(-np.pi, np.pi)),
                                    "car", float(rng.uniform(0.1, 0.5))))
        return alarms


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)
