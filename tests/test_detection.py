"""Lidar-only vehicle boxes on synthetic point clouds whose boxes are known exactly."""

import math

import numpy as np
import pytest

from agent.config import AgentSection
from agent.mapping import Mapping
from agent.perception.detection import AutoBoxes, DetectionConfig, LidarDetector, StaticMap, make_detector
from replay.schema import Detection, Frame, SimTruth, Sweep
from tests.synthetic_town import T_BASE_LIDAR, cast, make_town, straight
from tests.test_odometry import ListSink, relative_to_first

MOUNT = np.eye(4)
MOUNT[2, 3] = 1.9


def ground(extent_m: float = 40.0, step_m: float = 0.5, z: float = 0.0) -> np.ndarray:
    """A flat grid of ground returns (base frame)."""
    g = np.arange(-extent_m, extent_m + 1e-9, step_m)
    x, y = np.meshgrid(g, g)
    return np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]


def box_surface(centre_xy, size, yaw_rad: float, z0: float = 0.0, step_m: float = 0.1) -> np.ndarray:
    """Points on the four sides and the top of a box standing on z0, sides sampled corner to corner."""
    length, width, height = size
    out = []
    for z in np.arange(z0 + 0.4, z0 + height + 1e-9, 0.2):
        for u in np.linspace(-length / 2, length / 2, int(length / step_m) + 1):
            out += [(u, -width / 2, z), (u, width / 2, z)]
        for v in np.linspace(-width / 2, width / 2, int(width / step_m) + 1):
            out += [(-length / 2, v, z), (length / 2, v, z)]
    u, v = np.meshgrid(np.linspace(-length / 2, length / 2, 10), np.linspace(-width / 2, width / 2, 5))
    out += [(a, b, z0 + height) for a, b in zip(u.ravel(), v.ravel(), strict=True)]
    local = np.array(out)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    xy = local[:, :2] @ np.array([[c, s], [-s, c]]) + centre_xy
    return np.c_[xy, local[:, 2]]


def detect(points: np.ndarray, T_world_base: np.ndarray | None = None, detector: LidarDetector | None = None):
    detector = detector or LidarDetector(DetectionConfig())
    return detector.detect(points, np.eye(4) if T_world_base is None else T_world_base)


def test_a_car_gets_its_exact_box() -> None:
    (d,) = detect(np.vstack([ground(), box_surface((10.0, 5.0), (4.5, 1.8, 1.5), math.radians(30))]))
    np.testing.assert_allclose(d.center_m, [10.0, 5.0, 0.75], atol=1e-3)
    np.testing.assert_allclose(d.size_m, [4.5, 1.8, 1.5], atol=1e-3)
    assert d.yaw_rad == pytest.approx(math.radians(30), abs=1e-3) and d.label == "car" and d.score > 0.9


@pytest.mark.parametrize("yaw_deg", [0.0, 89.0, 120.0, -45.0])
def test_yaw_is_the_long_side_modulo_half_a_turn(yaw_deg: float) -> None:
    (d,) = detect(np.vstack([ground(), box_surface((-12.0, 3.0), (4.6, 2.0, 1.6), math.radians(yaw_deg))]))
    expected = (math.radians(yaw_deg) + math.pi / 2) % math.pi - math.pi / 2
    assert d.yaw_rad == pytest.approx(expected, abs=1e-3)
    np.testing.assert_allclose(d.size_m[:2], [4.6, 2.0], atol=1e-3)


def test_a_bus_on_a_slope_and_two_cars_side_by_side() -> None:
    slope = ground()
    slope[:, 2] = 0.05 * slope[:, 0]  # 5 % up towards +x
    bus = box_surface((20.0, -6.0), (12.0, 2.5, 3.2), 0.0, z0=1.0)
    cars = [box_surface((0.0, y), (4.5, 1.8, 1.5), 0.0, z0=0.0) for y in (10.0, 13.0)]  # 1.2 m apart
    boxes = sorted(detect(np.vstack([slope, bus, *cars])), key=lambda d: d.center_m[1])
    assert [d.label for d in boxes] == ["bus", "car", "car"]
    np.testing.assert_allclose(boxes[0].center_m[:2], [20.0, -6.0], atol=1e-3)
    # the ground is the lowest return within 3.5 m (the 7 m window): x = 17 m, 0.85 m up the slope
    np.testing.assert_allclose(boxes[0].size_m, [12.0, 2.5, 4.2 - 0.85], atol=1e-3)
    assert boxes[0].center_m[2] == pytest.approx(0.85 + (4.2 - 0.85) / 2, abs=1e-3)
    np.testing.assert_allclose([b.center_m[1] for b in boxes[1:]], [10.0, 13.0], atol=1e-3)


def face(a_xy, b_xy, height: float = 1.5, step_m: float = 0.1) -> np.ndarray:
    """Points on a vertical face from a to b (what the lidar sees of one side)."""
    n = int(np.hypot(*np.subtract(b_xy, a_xy)) / step_m) + 1
    xy = np.linspace(a_xy, b_xy, n)
    return np.vstack([np.c_[xy, np.full(n, z)] for z in np.arange(0.4, height + 1e-9, 0.2)])


@pytest.mark.parametrize("seen", ["rear", "side", "both"])
def test_a_car_seen_in_part_is_completed_on_its_hidden_side(seen: str) -> None:
    # a 4.5 x 1.8 m car centred at (15, 5) heading +x: the sensor at the origin sees its rear and right side
    rear = face((12.75, 4.1), (12.75, 5.9))
    side = face((12.75, 4.1), (17.25, 4.1))
    parts = {"rear": [rear], "side": [side], "both": [rear, side]}[seen]
    (d,) = detect(np.vstack([ground(), *parts]))
    np.testing.assert_allclose(d.center_m[:2], [15.0, 5.0], atol=1e-3)
    np.testing.assert_allclose(d.size_m[:2], [4.5, 1.8], atol=1e-3)
    assert d.yaw_rad == pytest.approx(0.0, abs=1e-3)


def test_nothing_on_a_roof_is_a_car() -> None:
    building = box_surface((40.0, 0.0), (16.0, 16.0, 12.0), 0.0)
    roof = box_surface((40.0, 0.0), (16.0, 16.0, 0.01), 0.0, z0=12.0, step_m=0.5)  # the roof is seen, not behind it
    vent = box_surface((40.0, 0.0), (4.5, 1.8, 1.5), 0.0, z0=12.0)
    behind = ground()
    behind = behind[(np.abs(behind[:, 0] - 40.0) > 8.0) | (np.abs(behind[:, 1]) > 8.0)]
    assert detect(np.vstack([behind, building, roof, vent])) == []


def test_what_is_not_vehicle_sized_gives_no_box() -> None:
    person = box_surface((8.0, 0.0), (0.5, 0.5, 1.7), 0.0)
    fence = box_surface((0.0, -10.0), (15.0, 0.1, 1.2), 0.0)
    kerb = box_surface((0.0, 8.0), (6.0, 0.3, 0.2), 0.0)
    kiosk = box_surface((-15.0, -15.0), (3.0, 2.0, 3.0), 0.0)  # car-sized, but taller than a van
    assert detect(np.vstack([ground(), person, fence, kerb, kiosk])) == []
    truck_rear = face((20.0, -1.25), (20.0, 1.25), height=3.4)  # as tall, but as wide as a truck
    (d,) = detect(np.vstack([ground(), truck_rear]))
    assert d.size_m[1] == pytest.approx(2.5, abs=1e-3) and d.center_m[0] > 20.0


def test_a_facade_goes_into_the_static_map_and_stays_there() -> None:
    detector = LidarDetector(DetectionConfig())
    facade = box_surface((0.0, 15.0), (5.0, 2.0, 8.0), 0.0)  # car-sized footprint, too tall
    assert detect(np.vstack([ground(), facade]), detector=detector) == []
    assert len(detector.static) > 0
    low = facade[facade[:, 2] < 2.0]  # later only its lowest floor is seen: as tall as a van
    assert detect(np.vstack([ground(), low]), detector=detector) == []
    assert len(detect(np.vstack([ground(), low]))) == 1  # a detector without that memory boxes it
    # the map is in the world frame: the robot 10 m further on sees the same cells at another base xy
    T = np.eye(4)
    T[0, 3] = 10.0
    assert detect(np.vstack([ground(), low - [10.0, 0.0, 0.0]]), T, detector) == []


def test_static_map_cells_and_eviction() -> None:
    static = StaticMap(0.5)
    static.add(np.array([[10.2, -3.1]]))
    assert static.contains(np.array([[10.2, -3.1], [10.6, -3.4], [11.6, -3.1], [-10.2, 3.1]])).tolist() == [
        True, True, False, False]
    static.evict(np.array([100.0, 0.0]), 50.0)
    assert len(static) == 0 and not static.contains(np.array([[10.2, -3.1]])).any()


def frame(detections: tuple[Detection, ...]) -> Frame:
    n = 1
    sweep = Sweep(1, np.zeros((n, 3)), np.zeros(n), np.zeros(n, np.float32), np.zeros(n, np.uint8),
                  np.zeros((n, 3), np.uint8), np.zeros(n, np.float32))
    return Frame(0, 1, sweep, detections, MOUNT)


def test_boxes_come_out_in_the_lidar_frame_and_auto_prefers_the_sources_own() -> None:
    points = np.vstack([ground(), box_surface((10.0, 5.0), (4.5, 1.8, 1.5), 0.2)])
    (d,) = make_detector(DetectionConfig(source="lidar")).boxes(frame(()), points, np.eye(4))
    np.testing.assert_allclose(d.center_m, [10.0, 5.0, 0.75 - 1.9], atol=1e-3)
    own = (Detection(np.array([1.0, 2.0, -1.0]), np.array([4.0, 2.0, 1.5]), 0.0, "car", 0.9),)
    auto = make_detector(DetectionConfig(source="auto"))
    assert isinstance(auto, AutoBoxes) and len(auto.boxes(frame(()), points, np.eye(4))) == 1
    assert auto.boxes(frame(own), points, np.eye(4)) == own
    assert auto.boxes(frame(()), points, np.eye(4)) == ()  # the source has a detector: nothing seen is nothing
    assert make_detector(DetectionConfig(source="sensor")).boxes(frame(()), points, np.eye(4)) == ()


def test_min_must_be_below_max() -> None:
    with pytest.raises(ValueError, match="min < max"):
        DetectionConfig(length_m=(5.0, 2.0))


def test_lidar_boxes_feed_the_tracker_and_the_samples_as_the_simulators_do(tmp_path) -> None:
    town, pose_at = make_town(seed=4), straight(8.0)
    frames = []
    for i in range(40):  # a car 20 m ahead in the next lane at 10 m/s; the source sends no boxes
        x = 20.0 + 10.0 * (i + 1) * 0.1
        car = np.array([[x - 2.25, x + 2.25, -3.4, -1.6, 1.5]])
        sweep, _ = cast(town, pose_at, i * 0.1, vehicles=car, seed=i)
        T = pose_at((i + 1) * 0.1)
        frames.append(Frame(i, sweep.stamp_ns, sweep, (), T_BASE_LIDAR.copy(), SimTruth(T, (), np.zeros((0, 3)))))
    cfg = AgentSection.model_validate({"pose_graph": {"loop_closure": {"enabled": False}}})  # detection: auto
    sink = ListSink()
    mapping = Mapping(cfg, "r1", sink, tmp_path)
    for f in relative_to_first(frames):
        mapping.step(f)
    summary = mapping.finish()
    (track,) = mapping.tracker.all_tracks()
    assert track.moving and len(track.frames) >= 35 and track.label == "car"
    assert summary.samples == len(sink.samples) >= 5
    assert all(track.track_id in {t.track_id for t in s.trajectories} for s in sink.samples)
