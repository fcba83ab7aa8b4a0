"""Vehicle boxes from the lidar alone, for sources that send no detections (docs/architecture.md, stage 4).

One sweep, deskewed and in the base frame, in four steps: the ground is a height grid (each cell's
lowest return, then the lowest over a window wider than a car, so a car's roof never counts as ground:
agent/perception/ground.py, shared with the BEV map);
points between `clearance_m` and `max_height_m` above it are obstacles; obstacle cells that lie in the
static map (world cells where a return ever stood higher than any vehicle: facades, trees, poles) are
dropped; the rest are clustered as connected cells of a bird's-eye occupancy grid (scipy.ndimage.label),
each cluster gets the minimum-area oriented rectangle (cv2.minAreaRect) and is kept when its size
passes the vehicle test. `make_detector` chooses, once, between these boxes and the source's own.
"""

from __future__ import annotations

import logging
import math
from typing import Literal, Protocol

import cv2
import numpy as np
from pydantic import Field, model_validator
from scipy import ndimage

from agent.perception.ground import GroundGrid, estimate_ground
from core.config import Section
from replay.schema import Detection, Frame

log = logging.getLogger(__name__)

EIGHT = np.ones((3, 3), bool)  # 8-connected cells
EVICT_EVERY = 50  # frames between static-map evictions


class DetectionConfig(Section):
    """`[agent.detection]`: where the tracker's boxes come from, and the lidar detector's settings."""

    source: Literal["sensor", "lidar", "auto"] = "auto"  # auto: the source's boxes once it sent any, else lidar
    max_range_m: float = Field(80.0, gt=0)
    min_range_m: float = Field(2.5, ge=0)  # the robot's own body
    ground_cell_m: float = Field(1.0, gt=0)
    ground_window_m: float = Field(7.0, gt=0)  # wider than a car, so some ground beside it is in every window
    max_ground_slope: float = Field(0.1, gt=0)  # the ground rises at most this much per metre from the robot
    clearance_m: float = Field(0.3, gt=0)  # above the ground: an obstacle
    max_height_m: float = Field(4.0, gt=0)  # above: not a vehicle; the cell goes into the static map
    cell_m: float = Field(0.3, gt=0)  # clustering grid
    join_cells: int = Field(1, ge=0)  # cells dilated before labelling: gaps up to 2 x join_cells x cell_m join
    static_cell_m: float = Field(0.5, gt=0)
    min_points: int = Field(8, ge=1)  # a cluster's returns within far_m ...
    min_points_far: int = Field(4, ge=1)  # ... and beyond, where a car gets only a few
    far_m: float = Field(40.0, gt=0)
    length_m: tuple[float, float] = (1.5, 13.0)  # a partly seen car up to a bus
    max_width_m: float = Field(3.2, gt=0)
    height_m: tuple[float, float] = (0.5, 4.0)  # at 30-40 m a car's highest return is often 0.6-0.9 m up
    thin_width_m: float = Field(0.8, gt=0)  # a box narrower than this is a car seen side-on only up to ...
    thin_max_length_m: float = Field(6.0, gt=0)  # ... this long; longer thin boxes are fences and walls
    car_max_height_m: float = Field(2.6, gt=0)  # a box shorter than 6 m is a car or van: no taller ...
    wide_face_m: float = Field(2.2, gt=0)  # ... unless this wide (a truck's or bus's rear seen alone)
    prior_size_m: tuple[float, float] = (4.5, 1.8)  # a box seen in part grows to this length, width away from us
    end_face_max_m: float = Field(2.5, gt=0)  # a thin box this short is a car's front or rear: it grows behind it

    @model_validator(mode="after")
    def _ranges(self) -> DetectionConfig:
        if self.ground_window_m < self.ground_cell_m:
            raise ValueError("[agent.detection] ground_window_m must be at least ground_cell_m")
        if not (self.length_m[0] < self.length_m[1] and self.height_m[0] < self.height_m[1]):
            raise ValueError("[agent.detection] length_m and height_m are (min, max) with min < max")
        if self.max_height_m < self.height_m[1]:
            raise ValueError("[agent.detection] max_height_m must be at least height_m's max: taller vehicles "
                             "would go into the static map")
        return self


def frame_ground(cfg: DetectionConfig, points_base: np.ndarray) -> GroundGrid:
    """The ground grid of one sweep ((N, 3) deskewed, base frame) with the detector's ground settings."""
    return estimate_ground(points_base, reach_m=cfg.max_range_m, min_range_m=cfg.min_range_m,
                           cell_m=cfg.ground_cell_m, window_m=cfg.ground_window_m, max_slope=cfg.max_ground_slope)


class BoxSource(Protocol):
    """Verb: `boxes` of one frame, lidar frame at its stamp."""

    def boxes(self, frame: Frame, points_base: np.ndarray, T_world_base: np.ndarray,
              ground: GroundGrid | None = None) -> tuple[Detection, ...]:
        """The frame's vehicle boxes; points_base: (N, 3) its deskewed points in the base frame; `ground`:
        their `frame_ground` when the caller has it (else it is estimated here, if needed)."""


class SensorBoxes:
    """The boxes the source sent with the frame."""

    def boxes(self, frame: Frame, points_base: np.ndarray, T_world_base: np.ndarray,
              ground: GroundGrid | None = None) -> tuple[Detection, ...]:
        """The frame's own detections."""
        return frame.detections


class AutoBoxes:
    """The source's boxes once any frame carried some (it has a detector); lidar boxes until then."""

    def __init__(self, lidar: LidarDetector) -> None:
        self._lidar: LidarDetector | None = lidar

    def boxes(self, frame: Frame, points_base: np.ndarray, T_world_base: np.ndarray,
              ground: GroundGrid | None = None) -> tuple[Detection, ...]:
        """The frame's detections, or the lidar's while the source has sent none."""
        if frame.detections and self._lidar is not None:
            log.info("detections: the source sends its own from frame %d on; lidar detection off", frame.seq)
            self._lidar = None
        if self._lidar is None:
            return frame.detections
        return self._lidar.boxes(frame, points_base, T_world_base, ground)


def make_detector(cfg: DetectionConfig) -> BoxSource:
    """The box source `cfg.source` names."""
    if cfg.source == "sensor":
        return SensorBoxes()
    if cfg.source == "lidar":
        return LidarDetector(cfg)
    return AutoBoxes(LidarDetector(cfg))


class StaticMap:
    """World cells where a return ever stood above every vehicle; verbs `add`, `contains`, `evict`."""

    def __init__(self, cell_m: float) -> None:
        self._cell_m = cell_m
        self._keys = np.zeros(0, np.int64)  # sorted cell keys

    def __len__(self) -> int:
        return len(self._keys)

    def add(self, xy_world: np.ndarray) -> None:
        """Mark the cells of (K, 2) world points and their 8 neighbours."""
        keys = np.unique(_cell_keys(np.floor(xy_world / self._cell_m).astype(np.int64)))
        if not len(keys):
            return
        ring = np.array([(a << 32) + b for a in (-1, 0, 1) for b in (-1, 0, 1)], np.int64)  # neighbours' keys
        self._keys = np.union1d(self._keys, (keys[:, None] + ring[None]).ravel())

    def contains(self, xy_world: np.ndarray) -> np.ndarray:
        """(K,) bool: each world point lies in a static cell."""
        keys = _cell_keys(np.floor(xy_world / self._cell_m).astype(np.int64))
        at = np.minimum(np.searchsorted(self._keys, keys), max(len(self._keys) - 1, 0))
        return self._keys[at] == keys if len(self._keys) else np.zeros(len(keys), bool)

    def evict(self, xy_world: np.ndarray, radius_m: float) -> None:
        """Forget the cells farther than radius_m from the robot at xy_world."""
        i, j = self._keys >> 32, (self._keys & 0xFFFFFFFF) - (1 << 31)
        centre = (np.c_[i - (1 << 31), j] + 0.5) * self._cell_m
        self._keys = self._keys[np.hypot(*(centre - xy_world).T) <= radius_m]


def _cell_keys(ij: np.ndarray) -> np.ndarray:
    return ((ij[:, 0] + (1 << 31)) << 32) | (ij[:, 1] + (1 << 31))


class LidarDetector:
    """Verb: `boxes`: ground removal, static-map test, BEV clustering, oriented boxes, vehicle-size test."""

    def __init__(self, cfg: DetectionConfig) -> None:
        self._cfg = cfg
        self.static = StaticMap(cfg.static_cell_m)
        self._frames = 0

    def boxes(self, frame: Frame, points_base: np.ndarray, T_world_base: np.ndarray,
              ground: GroundGrid | None = None) -> tuple[Detection, ...]:
        """The vehicle boxes of one frame in its lidar frame."""
        T_lidar_base = np.linalg.inv(frame.T_base_lidar)
        return tuple(_moved(b, T_lidar_base) for b in self.detect(points_base, T_world_base, ground))

    def detect(self, points_base: np.ndarray, T_world_base: np.ndarray,
               ground: GroundGrid | None = None) -> list[Detection]:
        """Vehicle boxes in the base frame from (N, 3) deskewed base-frame points."""
        cfg = self._cfg
        r = np.hypot(points_base[:, 0], points_base[:, 1])
        p = points_base[(r >= cfg.min_range_m) & (r <= cfg.max_range_m)]
        ground = ground if ground is not None else frame_ground(cfg, points_base)
        h = p[:, 2] - ground.at(p[:, :2])
        p_world = p[:, :2] @ T_world_base[:2, :2].T + T_world_base[:2, 3]
        # static map: returns above every vehicle mark their world cells for good
        self.static.add(p_world[h >= cfg.max_height_m])
        self._frames += 1
        if self._frames % EVICT_EVERY == 0:
            self.static.evict(T_world_base[:2, 3], 2 * cfg.max_range_m)
        obstacle = (h > cfg.clearance_m) & (h < cfg.max_height_m)
        obstacle[obstacle] = ~self.static.contains(p_world[obstacle])
        return [box for pts in self._clusters(p[obstacle]) if (box := self._fit(pts, ground)) is not None]

    def _clusters(self, p: np.ndarray) -> list[np.ndarray]:
        """Obstacle points grouped by connected cells of the BEV occupancy grid (after `join_cells` dilation)."""
        cfg = self._cfg
        if not len(p):
            return []
        ij = np.floor(p[:, :2] / cfg.cell_m).astype(np.int64)
        lo = ij.min(axis=0) - cfg.join_cells
        ij -= lo
        occupied = np.zeros(tuple(ij.max(axis=0) + cfg.join_cells + 1), bool)
        occupied[ij[:, 0], ij[:, 1]] = True
        joined = ndimage.binary_dilation(occupied, EIGHT, iterations=cfg.join_cells) if cfg.join_cells else occupied
        labels, count = ndimage.label(joined, EIGHT)
        of_point = labels[ij[:, 0], ij[:, 1]]
        order = np.argsort(of_point, kind="stable")
        bounds = np.searchsorted(of_point[order], np.arange(1, count + 2))
        fewest = min(cfg.min_points, cfg.min_points_far)
        clusters = [p[order[a:b]] for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b - a >= fewest]
        return [c for c in clusters
                if len(c) >= (cfg.min_points if np.hypot(*c[:, :2].mean(axis=0)) < cfg.far_m else cfg.min_points_far)]

    def _fit(self, pts: np.ndarray, ground: GroundGrid) -> Detection | None:
        """The cluster's oriented box (base frame), or None when it fails the vehicle-size test."""
        cfg = self._cfg
        (cx, cy), (side_a, side_b), angle_deg = cv2.minAreaRect(pts[:, :2].astype(np.float32))
        yaw = math.radians(angle_deg) + (math.pi / 2 if side_b > side_a else 0.0)  # side_a lies along angle_deg
        length, width = max(side_a, side_b), min(side_a, side_b)
        bottom = float(ground.at(np.array([[cx, cy]]))[0])
        height = float(pts[:, 2].max()) - bottom
        sized = (cfg.length_m[0] <= length <= cfg.length_m[1] and width <= cfg.max_width_m
                 and cfg.height_m[0] <= height <= cfg.height_m[1])
        if not sized or (width < cfg.thin_width_m and length > cfg.thin_max_length_m):
            return None
        (cx, cy), yaw, length, width = self._completed(np.array([cx, cy]), yaw, length, width)
        if length < 6.0 and height > cfg.car_max_height_m and width < cfg.wide_face_m:
            return None  # car-sized but taller: a tree, a kiosk, a low wall's corner
        label = "car" if length < 6.0 else ("truck" if length < 9.0 else "bus")
        score = 0.5 + 0.5 * (1.0 - math.exp(-len(pts) / 40.0))
        yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2  # a box is symmetric: yaw in [-pi/2, pi/2)
        return Detection(np.array([cx, cy, bottom + height / 2]), np.array([length, width, height]), yaw, label,
                         score)

    def _completed(self, c: np.ndarray, yaw: float, length: float, width: float) -> tuple:
        """A box seen in part, grown to the prior car size on its hidden side (away from the sensor).

        The lidar sees a vehicle's near faces only: a front or rear alone is a short thin box whose centre
        lies half a car behind it, a side or an L a box short of the car's width.
        """
        prior_length, prior_width = self._cfg.prior_size_m
        if width < self._cfg.thin_width_m and length <= self._cfg.end_face_max_m:
            yaw, length, width = yaw + math.pi / 2, width, length  # the face is the car's width
        for axis_yaw, have, want in ((yaw, length, prior_length), (yaw + math.pi / 2, width, prior_width)):
            if have < want:
                u = np.array([math.cos(axis_yaw), math.sin(axis_yaw)])
                c = c + math.copysign(1.0, float(u @ c)) * u * (want - have) / 2
        return c, yaw, max(length, prior_length), max(width, prior_width)


def _moved(det: Detection, T_to_from: np.ndarray) -> Detection:
    """The box in another frame (yaw about z)."""
    c = T_to_from[:3, :3] @ det.center_m + T_to_from[:3, 3]
    yaw = det.yaw_rad + math.atan2(T_to_from[1, 0], T_to_from[0, 0])
    return Detection(c, det.size_m, (yaw + math.pi) % (2 * math.pi) - math.pi, det.label, det.score)
