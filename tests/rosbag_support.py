"""Test fixtures for ROS bags and messages; the writing itself is agent/sources/rosbag_writer.py."""

from __future__ import annotations

import numpy as np

from replay.schema import Detection


def car_ahead(i: int, T_world_base: np.ndarray) -> tuple[Detection, ...]:
    """A box 15 m ahead in the next lane (lidar frame), for `frames_along(detections=...)`."""
    return (Detection(np.array([15.0, -2.5, -1.1]), np.array([4.5, 1.9, 1.6]), 0.1 + 0.01 * i, "car", 0.9),)
