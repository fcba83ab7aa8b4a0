"""The simulated lidar's ray caster against scenes whose returns are known exactly (docs/libraries.md §10)."""

import numpy as np
import pytest
import shapely
from scipy.spatial.transform import Rotation, Slerp

from agent.sources.sim.config import LidarConfig
from agent.sources.sim.raycast import (
    Hits,
    Lidar,
    WallIndex,
    Walls,
    box_walls,
    polygon_walls,
    polyline_walls,
)

H = 1.9  # sensor height above the road (m)
EXACT = {"range_noise_m": 0.0, "dropout_rate": 0.0, "min_range_m": 0.0}


class FlatGround:
    """A level ground at one height and material (a road, or a raised sidewalk)."""

    def __init__(self, height_m: float = 0.0, material: int = 9) -> None:
        self.height_m, self.material = height_m, material

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(len(xy), self.material, np.uint8), np.full(len(xy), self.height_m, np.float32)


def pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0, z: float = H) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = x, y, z
    return T


def cast(walls: Walls, ground=None, T0=None, T1=None, seed: int = 0, **cfg) -> tuple[Hits, LidarConfig]:
    config = LidarConfig(**{**EXACT, **cfg})
    T0 = pose() if T0 is None else T0
    hits = Lidar(config).cast(
        T0, T0 if T1 is None else T1, walls, ground or FlatGround(), np.random.default_rng(seed)
    )
    return hits, config


def beam_angles(config: LidarConfig, hits: Hits) -> tuple[np.ndarray, np.ndarray]:
    """Each hit's nominal azimuth and elevation (rad) from its firing time and ring."""
    column = np.rint(hits.point_time_s * config.rate_hz * config.azimuth_steps)
    azimuth = -np.pi + 2 * np.pi * column / config.azimuth_steps
    elevation = np.deg2rad(np.linspace(config.elevation_min_deg, config.elevation_max_deg, config.beams))
    return azimuth, elevation[hits.ring]


def forward(hits: Hits, config: LidarConfig) -> Hits:
    """The hits of the column that looks straight ahead (+x), indexed by ring (NaN range where none)."""
    j = np.rint(hits.point_time_s * config.rate_hz * config.azimuth_steps) == config.azimuth_steps // 2
    return Hits(*(getattr(hits, f)[j] for f in Hits.__slots__))


def open_wall(x: float, z_max: float, owner: int, z_min: float = 0.0, half_width: float = 50.0) -> Walls:
    return polyline_walls([np.array([[x, -half_width], [x, half_width]])], z_min, z_max, 1, owner)


def test_room_ranges_per_azimuth() -> None:
    room = box_walls([[0.0, 0.0]], 10.0, 10.0, 0.0, 0.0, 10.0, 3, 5)
    hits, config = cast(room)
    assert len(hits.range_m) == config.beams * config.azimuth_steps  # the room closes every ray
    az, el = beam_angles(config, hits)
    c, s = np.abs(np.cos(az)), np.abs(np.sin(az))
    with np.errstate(divide="ignore"):
        t_wall = np.minimum(5.0 / c, 5.0 / s)
        t_ground = np.where(el < 0, H / np.tan(-el), np.inf)
    expected = np.minimum(t_wall, t_ground) / np.cos(el)
    range_lidar = np.linalg.norm(hits.points_lidar, axis=1)
    np.testing.assert_allclose(range_lidar, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(hits.range_m, expected, rtol=0, atol=1e-5)
    direction = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    np.testing.assert_allclose(hits.points_lidar / range_lidar[:, None], direction, atol=1e-9)
    wall = t_wall < t_ground
    assert np.all(hits.owner[wall] == 5) and np.all(hits.material[wall] == 3)
    assert np.all(hits.owner[~wall] == -1) and np.all(hits.material[~wall] == 9)
    # walls have horizontal normals along x or y, the ground a vertical one
    cos_wall = np.maximum(c, s) * np.cos(el)
    np.testing.assert_allclose(hits.cos_incidence[wall], cos_wall[wall], atol=1e-6)
    np.testing.assert_allclose(hits.cos_incidence[~wall], np.abs(np.sin(el[~wall])), atol=1e-6)


@pytest.mark.parametrize("height_m", [0.0, 0.15])
def test_ground_hits_at_h_over_tan(height_m: float) -> None:
    hits, config = cast(Walls.concat([]), FlatGround(height_m, material=4))
    height_m = float(np.float32(height_m))  # the ground reports float32 heights
    az, el = beam_angles(config, hits)
    assert np.all(el < 0) and np.all(hits.material == 4) and np.all(hits.owner == -1)
    t = np.hypot(hits.world_xyz[:, 0], hits.world_xyz[:, 1])
    np.testing.assert_allclose(t, (H - height_m) / np.tan(-el), rtol=1e-12)
    np.testing.assert_allclose(hits.world_xyz[:, 2], height_m, atol=1e-12)
    np.testing.assert_allclose(np.arctan2(hits.world_xyz[:, 1], hits.world_xyz[:, 0]), az, atol=1e-9)
    # every downward beam within range returns in every column; upward ones see sky
    elevation = np.deg2rad(np.linspace(config.elevation_min_deg, config.elevation_max_deg, config.beams))
    in_range = (elevation < 0) & (
        (H - height_m) / np.sin(-np.minimum(elevation, -1e-9)) <= config.max_range_m
    )
    assert len(t) == in_range.sum() * config.azimuth_steps


def test_low_wall_passes_under_the_ray() -> None:
    hits, config = cast(open_wall(10.0, z_max=1.0, owner=1))
    ahead = forward(hits, config)
    _, el = beam_angles(config, ahead)
    z_at_wall = H + 10.0 * np.tan(el)
    on_wall = (z_at_wall >= 0) & (z_at_wall <= 1.0)
    assert np.all(ahead.owner[on_wall] == 1)
    np.testing.assert_allclose(ahead.world_xyz[on_wall, 0], 10.0, atol=1e-9)
    # higher rays pass over it and reach the ground behind it; rays aimed under it hit the ground first
    assert np.all(ahead.owner[~on_wall] == -1)
    np.testing.assert_allclose(ahead.world_xyz[~on_wall, 0], H / np.tan(-el[~on_wall]), rtol=1e-12)
    assert np.all(ahead.world_xyz[z_at_wall > 1.0, 0] > 10.0)
    assert on_wall.sum() >= 3 and (z_at_wall > 1.0).sum() >= 3


def test_canopy_is_hit_only_at_its_height() -> None:
    canopy = box_walls([[16.0, 0.0]], 12.0, 4.0, 0.0, 2.5, 6.0, 2, 8)  # x in [10, 22], z in [2.5, 6]
    hits, config = cast(canopy, elevation_min_deg=-10.0, elevation_max_deg=20.0, beams=121)
    ahead = forward(hits, config)
    _, el = beam_angles(config, ahead)
    z10, z22 = H + 10.0 * np.tan(el), H + 22.0 * np.tan(el)
    front = (z10 >= 2.5) & (z10 <= 6.0)
    underside = (z10 < 2.5) & (z22 >= 2.5)  # rising rays that pass under the front edge
    tree = ahead.owner == 8
    np.testing.assert_array_equal(tree, front | underside)
    np.testing.assert_allclose(ahead.world_xyz[front, 0], 10.0, atol=1e-9)
    np.testing.assert_allclose(ahead.world_xyz[underside, 2], 2.5, atol=1e-9)
    np.testing.assert_allclose(ahead.cos_incidence[underside], np.sin(el[underside]), atol=1e-6)
    all_tree = hits.world_xyz[hits.owner == 8]
    assert np.all((all_tree[:, 2] >= 2.5 - 1e-9) & (all_tree[:, 2] <= 6.0 + 1e-9))
    assert np.all(ahead.owner[el < 0] == -1)  # descending rays pass under it to the ground
    assert front.sum() >= 3 and underside.sum() >= 3


def test_car_roof_seen_from_above() -> None:
    car = box_walls([[7.25, 0.0]], 4.5, 1.8, 0.0, 0.0, 1.5, 6, 7)  # x in [5, 9.5], top at 1.5 m
    hits, config = cast(car, elevation_min_deg=-20.0, elevation_max_deg=0.0, beams=41)
    ahead = forward(hits, config)
    _, el = beam_angles(config, ahead)
    z5, z95 = H + 5.0 * np.tan(el), H + 9.5 * np.tan(el)
    front = (z5 >= 0) & (z5 <= 1.5)
    roof = (z5 > 1.5) & (z95 <= 1.5)
    np.testing.assert_array_equal(ahead.owner == 7, front | roof)
    np.testing.assert_allclose(ahead.world_xyz[front, 0], 5.0, atol=1e-9)
    np.testing.assert_allclose(ahead.world_xyz[roof, 2], 1.5, atol=1e-9)
    np.testing.assert_allclose(ahead.world_xyz[roof, 0], (H - 1.5) / np.tan(-el[roof]), rtol=1e-12)
    np.testing.assert_allclose(ahead.cos_incidence[roof], np.sin(-el[roof]), atol=1e-6)
    assert np.all(ahead.material[roof] == 6)
    assert not np.any(np.isclose(hits.world_xyz[hits.owner == 7, 0], 9.5))  # never the far face
    assert front.sum() >= 3 and roof.sum() >= 3


def test_nearer_wall_occludes() -> None:
    walls = Walls.concat([open_wall(20.0, z_max=10.0, owner=2), open_wall(10.0, z_max=3.0, owner=1)])
    hits, config = cast(walls)
    ahead = forward(hits, config)
    _, el = beam_angles(config, ahead)
    z10, z20 = H + 10.0 * np.tan(el), H + 20.0 * np.tan(el)
    near = (z10 >= 0) & (z10 <= 3.0)
    far = (z10 > 3.0) & (z20 <= 10.0)
    np.testing.assert_array_equal(ahead.owner == 1, near)
    np.testing.assert_array_equal(ahead.owner == 2, far)
    np.testing.assert_allclose(ahead.world_xyz[far, 0], 20.0, atol=1e-9)
    assert near.sum() >= 3 and far.sum() >= 3


def test_min_and_max_range() -> None:
    tiny = box_walls([[0.0, 0.0]], 1.0, 1.0, 0.0, 0.0, 10.0, 1, 1)
    assert len(cast(tiny, min_range_m=1.5)[0].range_m) == 0  # the nearest return hides the rest
    far = box_walls([[0.0, 0.0]], 300.0, 300.0, 0.0, 0.0, 100.0, 1, 1)
    hits, config = cast(far)
    assert np.all(hits.owner == -1) and hits.range_m.max() <= config.max_range_m


def test_dropouts_and_noise_statistics() -> None:
    room = box_walls([[0.0, 0.0]], 10.0, 10.0, 0.0, 0.0, 10.0, 3, 5)
    hits, config = cast(room, seed=3, dropout_rate=0.2, range_noise_m=0.05)
    rays = config.beams * config.azimuth_steps
    kept = len(hits.range_m) / rays
    assert abs(kept - 0.8) < 4 * np.sqrt(0.16 / rays)
    true = np.linalg.norm(hits.world_xyz - [0.0, 0.0, H], axis=1)
    error = hits.range_m - true
    assert abs(error.mean()) < 4 * 0.05 / np.sqrt(len(error))
    assert abs(error.std() / 0.05 - 1) < 0.03
    np.testing.assert_allclose(np.linalg.norm(hits.points_lidar, axis=1), hits.range_m, rtol=1e-6)


def test_same_seed_same_hits() -> None:
    scene = Walls.concat(
        [box_walls([[8.0, 3.0], [-6.0, -2.0]], 4.5, 1.8, 0.3, 0.0, 1.5, 6, [1, 2]), open_wall(30, 8, 3)]
    )
    args = dict(T0=pose(0, 0, 0.1), T1=pose(1, 0.2, 0.2), dropout_rate=0.1, range_noise_m=0.03)
    a, b = cast(scene, seed=5, **args)[0], cast(scene, seed=5, **args)[0]
    for field in Hits.__slots__:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    c = cast(scene, seed=6, **args)[0]
    assert len(c.range_m) != len(a.range_m) or not np.array_equal(c.range_m, a.range_m)


def test_motion_distortion_moving_forward() -> None:
    wall = open_wall(20.0, z_max=10.0, owner=1, half_width=500.0)
    hits, config = cast(wall, T0=pose(0.0), T1=pose(1.0))  # 10 m/s over the 0.1 s sweep
    on_wall = hits.owner == 1
    p, t = hits.points_lidar[on_wall], hits.point_time_s[on_wall]
    # each point is in the lidar frame at its firing time, when the sensor stood at x = 10 m/s * t
    np.testing.assert_allclose(p[:, 0], 20.0 - 10.0 * t, atol=1e-9)
    # the wall fills most of the forward half, fired from 0.025 to 0.075 s: ~0.5 m of distortion
    assert np.ptp(t) > 0.04
    np.testing.assert_allclose(np.ptp(p[:, 0]), 10.0 * np.ptp(t), atol=1e-9)


def test_points_follow_the_interpolated_pose() -> None:
    room = box_walls([[0.0, 0.0]], 10.0, 12.0, 0.0, 0.0, 10.0, 3, 5)
    T0, T1 = pose(0.0, 0.0, 0.0), pose(0.5, 0.2, 0.3)
    hits, config = cast(room, T0=T0, T1=T1)
    s = hits.point_time_s * config.rate_hz
    rot = Slerp([0, 1], Rotation.from_matrix([T0[:3, :3], T1[:3, :3]]))(s)
    origin = T0[:3, 3] + s[:, None] * (T1[:3, 3] - T0[:3, 3])
    np.testing.assert_allclose(rot.apply(hits.points_lidar) + origin, hits.world_xyz, atol=1e-9)
    x, y, z = hits.world_xyz.T
    on_surface = np.isclose(np.abs(x), 5) | np.isclose(np.abs(y), 6) | np.isclose(z, 0)
    assert np.all(on_surface)


def reference_ranges(
    config: LidarConfig, T0: np.ndarray, T1: np.ndarray, walls: Walls, prisms: list
) -> np.ndarray:
    """(A, B) brute-force range per ray: every wall face from both sides, every prism's roof and underside
    ((ring, z_min, z_max) each), and the road, for the 3D ray of each beam at its firing pose."""
    a, b = config.azimuth_steps, config.beams
    s = np.arange(a) / a
    rot = Slerp([0, 1], Rotation.from_matrix([T0[:3, :3], T1[:3, :3]]))(s)
    origin = T0[:3, 3] + s[:, None] * (T1[:3, 3] - T0[:3, 3])
    az = -np.pi + 2 * np.pi * s
    el = np.deg2rad(np.linspace(config.elevation_min_deg, config.elevation_max_deg, b))
    d = np.stack(
        np.broadcast_arrays(np.cos(el) * np.cos(az)[:, None], np.cos(el) * np.sin(az)[:, None], np.sin(el)),
        -1,
    )
    d = np.einsum("aij,abj->abi", rot.as_matrix(), d)  # (A, B, 3) world
    o = origin[:, None, :]
    best = np.where(d[..., 2] < 0, -o[..., 2] / d[..., 2], np.inf)  # the road
    for p0, p1, z0, z1 in zip(walls.p0, walls.p1, walls.z_min, walls.z_max, strict=True):
        e = p1 - p0
        denom = d[..., 0] * e[1] - d[..., 1] * e[0]
        q = p0 - o[..., :2]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = (q[..., 0] * e[1] - q[..., 1] * e[0]) / denom
            u = (q[..., 0] * d[..., 1] - q[..., 1] * d[..., 0]) / denom
        z = o[..., 2] + r * d[..., 2]
        best = np.where((r > 0) & (u >= 0) & (u <= 1) & (z >= z0) & (z <= z1) & (r < best), r, best)
    for ring, z0, z1 in prisms:
        outline = shapely.Polygon(ring)
        for z_cap in (z0, z1):  # the underside and the roof
            with np.errstate(divide="ignore", invalid="ignore"):
                r = (z_cap - o[..., 2]) / d[..., 2]
            xy = o[..., :2] + r[..., None] * d[..., :2]
            inside = shapely.contains_xy(outline, xy[..., 0], xy[..., 1])
            best = np.where((r > 0) & inside & (r < best), r, best)
    return best


def random_scene(rng: np.random.Generator) -> tuple[Walls, list]:
    """Boxes and canopies, low and high L-shaped prisms, and open walls around the origin."""
    n = 40
    ang, dist = rng.uniform(-np.pi, np.pi, n), rng.uniform(4, 40, n)
    z0 = np.where(rng.random(n) < 0.3, rng.uniform(2.0, 3.0, n), 0.0).astype(np.float32)  # some canopies
    z1 = (z0 + rng.uniform(0.5, 6, n)).astype(np.float32)
    length, width, yaw = rng.uniform(0.3, 6, n), rng.uniform(0.3, 3, n), rng.uniform(-np.pi, np.pi, n)
    centers = np.column_stack([dist * np.cos(ang), dist * np.sin(ang)])
    boxes = box_walls(centers, length, width, yaw, z0, z1, 1, np.arange(n))
    prisms = [(boxes.p0[4 * i : 4 * i + 4], z0[i], z1[i]) for i in range(n)]
    l_shape = np.array([[0, 0], [6, 0], [6, 2], [2, 2], [2, 6], [0, 6]], float)
    rings, lz0, lz1 = [], [], []
    for i in range(10):
        c, s = np.cos(i), np.sin(i)
        rings.append((l_shape @ [[c, s], [-s, c]])[::-1] + rng.uniform(-16, 16, 2))  # clockwise
        lz0.append(np.float32(2.5 if i % 3 == 0 else 0.0))
        lz1.append(np.float32(lz0[-1] + rng.uniform(0.5, 1.5)))  # low ones lie under the sensor
    l_walls = polygon_walls(rings, np.array(lz0), np.array(lz1), 2, 100 + np.arange(10))
    prisms += [(ring, z_lo, z_hi) for ring, z_lo, z_hi in zip(rings, lz0, lz1, strict=True)]
    starts = rng.uniform(-30, 30, (10, 2))
    fences = polyline_walls(list(np.stack([starts, starts + rng.normal(0, 8, (10, 2))], 1)), 0.0, 1.0, 3, -1)
    return Walls.concat([boxes, l_walls, fences]), prisms


def test_matches_brute_force_on_a_random_scene_while_turning() -> None:
    scene, prisms = random_scene(np.random.default_rng(11))
    T0, T1 = pose(-1.5, 0.3, 0.2), pose(1.5, -0.3, 0.6)  # 30 m/s while turning 4 rad/s
    config = LidarConfig(**EXACT, beams=16, azimuth_steps=256, elevation_max_deg=25.0)
    hits = Lidar(config).cast(T0, T1, scene, FlatGround(), np.random.default_rng(0))
    expected = reference_ranges(config, T0, T1, scene, prisms)
    got = np.full(expected.shape, np.inf)
    column = np.rint(hits.point_time_s * config.rate_hz * config.azimuth_steps).astype(int)
    got[column, hits.ring] = np.linalg.norm(hits.points_lidar, axis=1)
    expected[expected > config.max_range_m] = np.inf
    assert np.isfinite(expected).sum() > 3000
    np.testing.assert_allclose(got, expected, rtol=1e-9)


def test_wall_index_near_equals_brute_force() -> None:
    rng = np.random.default_rng(2)
    n = 3000
    p0 = rng.uniform(-400, 400, (n, 2))
    p1 = p0 + rng.normal(0, 1, (n, 2)) * rng.choice([1.0, 10.0, 120.0], (n, 1))
    walls = polyline_walls(list(np.stack([p0, p1], axis=1)), 0.0, 1.0, 1, np.arange(n))
    index = WallIndex(walls, cell_m=32.0)
    for center in rng.uniform(-500, 500, (25, 2)):
        radius = rng.uniform(5, 150)
        e, q = p1 - p0, center - p0
        u = np.clip(np.einsum("ij,ij->i", q, e) / np.einsum("ij,ij->i", e, e), 0, 1)
        brute = np.flatnonzero(np.hypot(*(q - u[:, None] * e).T) <= radius)
        np.testing.assert_array_equal(np.sort(index.near(center, radius).owner), brute)
    assert len(WallIndex(Walls.concat([])).near(np.zeros(2), 80.0)) == 0


def test_wall_builders() -> None:
    boxes = box_walls(
        [[1.0, 2.0], [5.0, 5.0]], [4.0, 2.0], [2.0, 1.0], [0.0, 1.0], 0.0, [1.5, 2.0], 6, [3, 4]
    )
    assert len(boxes) == 8 and boxes.closed.all() and list(boxes.owner) == [3] * 4 + [4] * 4
    e0, e1 = boxes.p1 - boxes.p0, np.roll((boxes.p1 - boxes.p0).reshape(2, 4, 2), -1, axis=1).reshape(8, 2)
    assert np.all(e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0] > 0)  # every corner turns left: CCW
    np.testing.assert_allclose(boxes.p0[:4], [[3, 1], [3, 3], [-1, 3], [-1, 1]])
    clockwise = np.array([[0, 0], [0, 4], [4, 4], [4, 0], [0, 0]], float)
    ring = polygon_walls([clockwise], 0.0, 9.0, 2, 7)
    assert len(ring) == 4 and ring.closed.all()
    np.testing.assert_allclose(ring.p0, [[4, 0], [4, 4], [0, 4], [0, 0]])
    np.testing.assert_allclose(ring.p1, np.roll(ring.p0, -1, axis=0))
    curb = polyline_walls([np.array([[0, 0], [1, 0], [1, 0], [2, 1]])], 0.0, 0.15, 5, -1)
    assert len(curb) == 2 and not curb.closed.any() and curb.z_max.dtype == np.float32
    both = Walls.concat([boxes, curb])
    assert len(both) == 10 and both.take(np.array([8, 9])).material.tolist() == [5, 5]
    assert len(Walls.concat([])) == 0
