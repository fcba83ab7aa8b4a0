"""Scene types of a sample's ground-truth lanes, for per-type evaluation.

The rule reads only the GT lane geometry inside the evaluation frame:
- A *crossing* is a GT lane piece's end on the frame border (within `BORDER_M`), with its inward
  heading: the lane's heading where it enters, reversed where it leaves.
- *Arms* are runs of crossings in order along the border perimeter: a new arm starts where the
  next crossing lies more than `ARM_GAP_M` further along the border (a road's lanes are 3.2 m
  apart, about 6 m along the border where they leave it at 60 deg; sim roads may miss a lane
  between the directions) or, on another side of the frame, its inward heading differs by more
  than `ARM_ANGLE_DEG` (two roads at a corner). Junction lanes that cross the border at odd
  angles where a junction lies on it stay in their road's arm. The perimeter is cyclic, so the
  run that wraps past its start is one arm.
- 2 arms: `curve` when the two inward headings are more than `CURVE_DEG` from opposite, else
  `straight`; 3 arms: `t_junction`; 4 arms: `four_way`; anything else (no lane, a dead end,
  five or more arms) is `other`.
- `multi_lane`: some arm has two or more crossings in the same direction (in or out).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

log = logging.getLogger(__name__)

BORDER_M = 0.5  # a piece end this close to the frame border crosses it
ARM_GAP_M = 8.0  # crossings further apart along the border belong to different arms
ARM_ANGLE_DEG = 45.0  # around a corner, one arm's inward headings agree within this
CURVE_DEG = 20.0  # heading change through a two-arm crop that makes it a curve
KINDS = ("straight", "curve", "t_junction", "four_way", "other")


@dataclass(frozen=True, slots=True)
class Scene:
    """The type of one crop's GT lanes."""

    kind: str  # one of KINDS
    arms: int
    multi_lane: bool


@dataclass(frozen=True, slots=True)
class _Crossing:
    s_m: float  # position along the perimeter, counter-clockwise from the bottom-left corner
    inward_rad: float  # heading pointing into the frame
    entering: bool


def classify(gt_xy_m: Sequence[np.ndarray], extent_m: float) -> Scene:
    """The scene type of GT centrelines (K, 2) sample-frame metres, in driving direction, in a frame of `extent_m`."""
    h = extent_m / 2
    crossings = sorted(_crossings(gt_xy_m, h), key=lambda c: c.s_m)
    arms = _arms(crossings, 4 * extent_m)
    multi = any(
        sum(c.entering for c in arm) >= 2 or sum(not c.entering for c in arm) >= 2 for arm in arms
    )
    kind = {3: "t_junction", 4: "four_way"}.get(len(arms), "other")
    if len(arms) == 2:
        a, b = (_mean_heading([c.inward_rad for c in arm]) for arm in arms)
        kind = "curve" if _angle_between(a, b + np.pi) > np.radians(CURVE_DEG) else "straight"
    return Scene(kind, len(arms), multi)


def _crossings(gt_xy_m: Sequence[np.ndarray], h: float) -> list[_Crossing]:
    """The border crossings of the lane pieces inside the frame [-h, h]^2."""
    frame = shapely.box(-h, -h, h, h)
    out = []
    for poly in gt_xy_m:
        line = shapely.LineString(np.asarray(poly, np.float64))
        for piece in shapely.get_parts(shapely.intersection(line, frame)):
            xy = shapely.get_coordinates(piece)
            if piece.geom_type != "LineString" or len(xy) < 2:
                continue
            for end, step, entering in ((xy[0], xy[1] - xy[0], True), (xy[-1], xy[-2] - xy[-1], False)):
                if h - np.abs(end).max() <= BORDER_M:  # on the border: the inward step points into the frame
                    out.append(_Crossing(_perimeter_m(end, h), float(np.arctan2(step[1], step[0])), entering))
    return out


def _perimeter_m(xy: np.ndarray, h: float) -> float:
    """Counter-clockwise arc length along the border of [-h, h]^2 from (-h, -h) to the point nearest `xy`."""
    x, y = np.clip(xy, -h, h)
    side = int(np.argmin([y + h, h - x, h - y, x + h]))  # bottom, right, top, left
    along = (x + h, y + h, h - x, h - y)[side]
    return side * 2 * h + float(along)


def _apart(a: _Crossing, b: _Crossing, perimeter_m: float) -> bool:
    """Consecutive crossings of different arms (module docstring)."""
    if (b.s_m - a.s_m) % perimeter_m > ARM_GAP_M:
        return True
    other_side = int(a.s_m // (perimeter_m / 4)) != int(b.s_m // (perimeter_m / 4))
    return other_side and _angle_between(a.inward_rad, b.inward_rad) > np.radians(ARM_ANGLE_DEG)


def _arms(crossings: list[_Crossing], perimeter_m: float) -> list[list[_Crossing]]:
    """Runs of crossings that belong together (module docstring), on the cyclic perimeter."""
    if not crossings:
        return []
    n = len(crossings)
    breaks = [k for k in range(n) if n == 1 or _apart(crossings[k], crossings[(k + 1) % n], perimeter_m)]
    if not breaks:  # one arm all the way round
        return [crossings]
    start = breaks[-1] + 1  # the run that wraps past the perimeter's start is one arm
    ordered = crossings[start:] + crossings[:start]
    cuts = [(k - start) % n + 1 for k in breaks]
    return [ordered[a:b] for a, b in zip([0, *cuts[:-1]], cuts, strict=True)]


def _mean_heading(angles_rad: list[float]) -> float:
    return float(np.arctan2(np.mean(np.sin(angles_rad)), np.mean(np.cos(angles_rad))))


def _angle_between(a: float, b: float) -> float:
    """Unsigned difference of two headings, rad in [0, pi]."""
    return float(abs(np.angle(np.exp(1j * (a - b)))))
