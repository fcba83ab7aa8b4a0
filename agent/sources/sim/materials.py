"""Surface materials of the simulated town: lidar reflectivity, colour, and whether it is road.

Reflectivities are the 0..1 intensity a return gets at normal incidence; paint is several times
brighter than asphalt, which is what makes lane markings visible in the intensity channel
(docs/method.md §2). Colours are the camera's view (sRGB 0..255).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Material:
    """One surface type."""

    name: str
    reflectivity: float  # lidar intensity at normal incidence, 0..1
    rgb: tuple[int, int, int]
    road: bool  # drivable surface (what the segmenter should call road)


MATERIALS: tuple[Material, ...] = (
    Material("terrain", 0.14, (92, 118, 64), False),
    Material("asphalt", 0.07, (64, 64, 66), True),
    Material("paint_white", 0.80, (236, 236, 230), True),
    Material("paint_yellow", 0.70, (232, 190, 46), True),
    Material("sidewalk", 0.22, (172, 168, 160), False),
    Material("curb", 0.30, (196, 194, 188), False),
    Material("brick", 0.28, (150, 78, 60), False),
    Material("plaster", 0.35, (214, 200, 170), False),
    Material("glass_facade", 0.12, (120, 140, 160), False),
    Material("pole_metal", 0.45, (120, 122, 126), False),
    Material("bark", 0.10, (92, 62, 40), False),
    Material("foliage", 0.16, (52, 112, 46), False),
    Material("car_white", 0.55, (228, 228, 226), False),
    Material("car_black", 0.12, (30, 30, 34), False),
    Material("car_red", 0.35, (168, 30, 36), False),
    Material("car_blue", 0.30, (40, 70, 150), False),
    Material("car_silver", 0.45, (170, 172, 176), False),
)

ID = {m.name: i for i, m in enumerate(MATERIALS)}
REFLECTIVITY = np.array([m.reflectivity for m in MATERIALS], np.float32)
RGB = np.array([m.rgb for m in MATERIALS], np.float32)
IS_ROAD = np.array([m.road for m in MATERIALS], bool)
BUILDINGS = np.array([ID["brick"], ID["plaster"], ID["glass_facade"]], np.uint8)
VEHICLES = np.array([ID[n] for n in ("car_white", "car_black", "car_red", "car_blue", "car_silver")], np.uint8)
