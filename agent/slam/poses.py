"""Small SE(3)/SE(2) helpers for poses named after the frames they map."""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def yaw_of(T: np.ndarray) -> float:
    """Heading of a (4, 4) pose: rotation of its x axis about world z, CCW from +x, rad."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def planar_pose(x: float, y: float, yaw_rad: float, z: float = 0.0) -> np.ndarray:
    """(4, 4) float64 pose at (x, y, z) rotated by `yaw_rad` about z."""
    T = np.eye(4)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) of the relative pose between two (4, 4) poses."""
    D = np.linalg.inv(T_a) @ T_b
    angle = np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return float(np.linalg.norm(D[:3, 3])), float(angle)
