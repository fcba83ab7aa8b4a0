"""A synthetic sensor for tests: a town of boxes on a ground plane, swept by a 32-beam lidar.

The only fake in the SLAM tests is the sensor ("fakes only at true boundaries", docs/architecture.md, Conventions):
poses are known, so odometry, closures and the BEV can be checked exactly against them. Roads are the bands
|x - k*ROAD_SPACING| < ROAD_HALF_WIDTH (and the same in y); a 0.3 m bright marking runs along each
road centre line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from replay.schema import Detection, Frame, SimTruth, Sweep

ROAD_SPACING = 100.0
ROAD_HALF_WIDTH = 5.0
MOUNT_HEIGHT = 1.9
ASPHALT, MARKING, SIDEWALK, WALL = 0.08, 0.6, 0.25, 0.35
T_BASE_LIDAR = np.eye(4)
T_BASE_LIDAR[2, 3] = MOUNT_HEIGHT


@dataclass(frozen=True)
class Town:
    """Axis-aligned boxes (K, 5): xmin, xmax, ymin, ymax, height (m), world frame."""

    boxes: np.ndarray


def make_town(seed: int = 0, extent_m: float = 300.0) -> Town:
    """Buildings of random size in every block between the roads, never on a road."""
    rng = np.random.default_rng(seed)
    boxes = []
    edges = np.arange(-extent_m, extent_m, ROAD_SPACING)
    for bx in edges:
        for by in edges:
            x0, y0 = bx + ROAD_HALF_WIDTH + 2.0, by + ROAD_HALF_WIDTH + 2.0
            x1, y1 = bx + ROAD_SPACING - ROAD_HALF_WIDTH - 2.0, by + ROAD_SPACING - ROAD_HALF_WIDTH - 2.0
            for _ in range(14):
                w, d = rng.uniform(6, 22, size=2)
                cx, cy = rng.uniform(x0 + w / 2, x1 - w / 2), rng.uniform(y0 + d / 2, y1 - d / 2)
                # keep buildings near the block edge, as along streets
                if min(cx - x0, x1 - cx, cy - y0, y1 - cy) > 20.0:
                    continue
                boxes.append((cx - w / 2, cx + w / 2, cy - d / 2, cy + d / 2, rng.uniform(4, 20)))
            for _ in range(6):  # poles
                px, py = rng.uniform(x0, x1), rng.choice([y0 - 1.0, y1 + 1.0])
                boxes.append((px - 0.15, px + 0.15, py - 0.15, py + 0.15, 6.0))
    return Town(np.asarray(boxes, np.float64))


def on_road(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True where (x, y) lies on a road band."""
    dx = np.abs((x + ROAD_SPACING / 2) % ROAD_SPACING - ROAD_SPACING / 2)
    dy = np.abs((y + ROAD_SPACING / 2) % ROAD_SPACING - ROAD_SPACING / 2)
    return (dx < ROAD_HALF_WIDTH) | (dy < ROAD_HALF_WIDTH)


def on_marking(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True on the 0.3 m centre markings."""
    dx = np.abs((x + ROAD_SPACING / 2) % ROAD_SPACING - ROAD_SPACING / 2)
    dy = np.abs((y + ROAD_SPACING / 2) % ROAD_SPACING - ROAD_SPACING / 2)
    return (dx < 0.15) | (dy < 0.15)


def cast(town: Town, pose_at: Callable[[float], np.ndarray], t0_s: float, *, beams: int = 32,
         columns: int = 1024, period_s: float = 0.1, max_range_m: float = 80.0, seed: int = 0,
         vehicles: np.ndarray | None = None) -> tuple[Sweep, np.ndarray]:
    """One rolling-shutter sweep from t0_s to t0_s + period_s; returns it and the world point labels.

    `pose_at(t)` gives T_world_base; `vehicles` are extra boxes (K, 5) that move with nothing.
    Labels: 0 ground, 1 building, 2 vehicle.
    """
    rng = np.random.default_rng(seed)
    t_col = (np.arange(columns) + 1) / columns * period_s
    T_cols = np.stack([pose_at(t0_s + t) @ T_BASE_LIDAR for t in t_col])  # (C, 4, 4)
    c = T_cols[0, :2, 3]
    near = np.hypot(np.clip(c[0], town.boxes[:, 0], town.boxes[:, 1]) - c[0],
                    np.clip(c[1], town.boxes[:, 2], town.boxes[:, 3]) - c[1]) < max_range_m + 2.0
    boxes = town.boxes[near] if vehicles is None else np.vstack([town.boxes[near], vehicles])
    kind = np.r_[np.ones(near.sum()), np.full(0 if vehicles is None else len(vehicles), 2.0)]
    az = np.arange(columns) / columns * 2 * np.pi - np.pi
    d_lidar = np.stack([np.cos(az), np.sin(az)], 1)
    d_world = np.einsum("cij,cj->ci", T_cols[:, :2, :2], d_lidar)  # (C, 2)
    o = T_cols[:, :2, 3]
    t_enter, t_exit = _slabs(o, d_world, boxes)  # (C, B)
    elev = np.deg2rad(np.linspace(-25.0, 15.0, beams))
    tan_e = np.tan(elev)[:, None, None]
    z = MOUNT_HEIGHT + t_enter[None] * tan_e  # (E, C, B)
    hit = (z >= 0) & (z <= boxes[None, None, :, 4]) & (t_enter[None] < t_exit[None]) & (t_enter[None] > 0)
    wall = np.where(hit, t_enter[None], np.inf)
    which = np.argmin(wall, axis=2)
    r_wall = np.take_along_axis(wall, which[..., None], 2)[..., 0]
    r_ground = np.where(elev < 0, MOUNT_HEIGHT / np.maximum(-np.tan(elev), 1e-9), np.inf)
    r_ground = np.broadcast_to(r_ground[:, None], r_wall.shape)
    r_h = np.minimum(r_wall, r_ground)
    r_3d = r_h / np.cos(elev)[:, None]
    ok = r_3d < max_range_m
    e_idx, c_idx = np.nonzero(ok)
    rh = r_h[e_idx, c_idx]
    p_lidar = np.stack([rh * np.cos(az[c_idx]), rh * np.sin(az[c_idx]), rh * np.tan(elev[e_idx])], 1)
    p_lidar += rng.normal(0, 0.01, p_lidar.shape)
    p_world = np.einsum("nij,nj->ni", T_cols[c_idx, :3, :3], p_lidar) + T_cols[c_idx, :3, 3]
    is_ground = r_ground[e_idx, c_idx] <= r_wall[e_idx, c_idx]
    label = np.where(is_ground, 0, kind[which[e_idx, c_idx]]).astype(np.int64)
    road = is_ground & on_road(p_world[:, 0], p_world[:, 1])
    mark = road & on_marking(p_world[:, 0], p_world[:, 1])
    intensity = np.where(mark, MARKING, np.where(road, ASPHALT, np.where(is_ground, SIDEWALK, WALL)))
    rgb = np.where(road[:, None], 60, np.where(is_ground[:, None], 120, 170)).astype(np.uint8).repeat(3, 1)
    sweep = Sweep(
        stamp_ns=int(round((t0_s + period_s) * 1e9)), points=p_lidar.astype(np.float64),
        point_time_s=t_col[c_idx].astype(np.float64), intensity=intensity.astype(np.float32),
        ring=e_idx.astype(np.uint8), rgb=rgb, road_prob=road.astype(np.float32),
    )
    return sweep, label


def _slabs(o: np.ndarray, d: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distances of horizontal rays (C, 2) against boxes (B, 5)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        tx1 = (boxes[None, :, 0] - o[:, None, 0]) * inv[:, None, 0]
        tx2 = (boxes[None, :, 1] - o[:, None, 0]) * inv[:, None, 0]
        ty1 = (boxes[None, :, 2] - o[:, None, 1]) * inv[:, None, 1]
        ty2 = (boxes[None, :, 3] - o[:, None, 1]) * inv[:, None, 1]
    t_enter = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    t_exit = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    return np.nan_to_num(t_enter, nan=np.inf), np.nan_to_num(t_exit, nan=-np.inf)


def frames_along(town: Town, pose_at: Callable[[float], np.ndarray], n: int, *, columns: int = 1024,
                 detections: Callable[[int, np.ndarray], tuple[Detection, ...]] | None = None) -> list[Frame]:
    """n consecutive 10 Hz frames along `pose_at`, with ground truth."""
    frames = []
    for i in range(n):
        sweep, _ = cast(town, pose_at, i * 0.1, columns=columns, seed=i)
        T_wb = pose_at((i + 1) * 0.1)
        dets = detections(i, T_wb) if detections else ()
        truth = SimTruth(T_world_base=T_wb, vehicle_ids=(), vehicle_pose=np.zeros((0, 3)))
        frames.append(Frame(seq=i, stamp_ns=sweep.stamp_ns, sweep=sweep, detections=dets,
                            T_base_lidar=T_BASE_LIDAR.copy(), truth=truth))
    return frames


def straight(speed_mps: float = 8.0, y: float = 0.0, yaw_rate: float = 0.0) -> Callable[[float], np.ndarray]:
    """Pose function: start at the origin heading +x (an optional constant turn rate)."""
    def pose_at(t: float) -> np.ndarray:
        yaw = yaw_rate * t
        if abs(yaw_rate) < 1e-9:
            x, yy = speed_mps * t, y
        else:
            x = speed_mps / yaw_rate * np.sin(yaw)
            yy = y + speed_mps / yaw_rate * (1 - np.cos(yaw))
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:2, 3] = (x, yy)
        return T
    return pose_at


def block_loop(side_m: float = ROAD_SPACING, speed_mps: float = 8.0, turn_radius_m: float = 15.0,
               laps: float = 1.0) -> Callable[[float], np.ndarray]:
    """Pose function: laps around one block along the road centre lines, rounded corners, from (0, 0)
    heading +x; the first lap maps the loop, the rest revisits it."""
    corners = np.array([[0, 0], [side_m, 0], [side_m, side_m], [0, side_m]], float)
    pts = []
    for k in range(4):
        a, b, c = corners[k - 1], corners[k], corners[(k + 1) % 4]
        d_in, d_out = (b - a) / side_m, (c - b) / side_m
        centre = b - d_in * turn_radius_m + d_out * turn_radius_m
        ang0 = np.arctan2(*(b - d_out * 0 - d_in * turn_radius_m - centre)[::-1])
        for th in np.linspace(0, np.pi / 2, 40):
            pts.append(centre + turn_radius_m * np.array([np.cos(ang0 + th), np.sin(ang0 + th)]))
    pts = np.array(pts)
    start = np.argmin(np.hypot(pts[:, 0] - side_m / 2, pts[:, 1]))  # start mid-way along the first side
    pts = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.r_[0, np.cumsum(seg)]
    length = s[-1]
    s0 = s[start] if start < len(s) else 0.0

    def pose_at(t: float) -> np.ndarray:
        u = (s0 + speed_mps * t) % length
        x, y = np.interp(u, s, pts[:, 0]), np.interp(u, s, pts[:, 1])
        i = min(np.searchsorted(s, u, side="right") - 1, len(seg) - 1)
        dx, dy = pts[i + 1] - pts[i]
        T = np.eye(4)
        yaw = np.arctan2(dy, dx)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:2, 3] = (x, y)
        return T
    pose_at.length_m = length * laps  # type: ignore[attr-defined]
    return pose_at
