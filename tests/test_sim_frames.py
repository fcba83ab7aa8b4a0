"""Frames of the simulated robot: determinism, sensor contents, detections and ground truth."""


import numpy as np
import pytest

from agent.sources.sim.config import NetgenConfig, SimConfig, TrafficConfig
from agent.sources.sim.source import SimSource
from agent.sources.sim.traffic import drag_rear
from replay import codec
from replay.schema import Frame

CFG = SimConfig(world="grid", seed=5, pace="lockstep", netgen=NetgenConfig(grid_junctions=5),
                traffic=TrafficConfig(vehicles=40))


def _frames(tmp_path, n: int, cfg: SimConfig = CFG) -> list[Frame]:
    src = SimSource(cfg, tmp_path / "worlds", gt_dir=tmp_path / f"gt{cfg.seed}")
    try:
        return [src.next_frame() for _ in range(n)]
    finally:
        src.close()


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> list[Frame]:
    return _frames(tmp_path_factory.mktemp("sim"), 40)


def test_same_seed_same_frames(tmp_path, frames) -> None:
    again = _frames(tmp_path, 8)
    for a, b in zip(frames[:8], again, strict=True):
        assert codec.encode(a) == codec.encode(b)
    other = _frames(tmp_path, 3, CFG.model_copy(update={"seed": 6}))
    assert codec.encode(other[2]) != codec.encode(frames[2])


def test_sweeps_look_like_a_32_beam_lidar(frames) -> None:
    sweep = frames[-1].sweep
    assert 10_000 < len(sweep.ring) <= 32 * 1024
    assert set(np.unique(sweep.ring)) <= set(range(32))
    assert np.all(np.diff(sweep.point_time_s) >= 0) and 0 <= sweep.point_time_s.min()
    assert sweep.point_time_s.max() <= 0.1 + 1e-9
    r = np.linalg.norm(sweep.points, axis=1)
    assert r.min() >= 1.5 - 0.1 and r.max() <= 80.0 + 0.1
    assert 0 <= sweep.intensity.min() and sweep.intensity.max() <= 1
    codec.decode(codec.encode(frames[-1]), Frame)  # every field fits the schema


def test_camera_gives_colour_and_road_probability(frames) -> None:
    sweep = frames[-1].sweep
    seen = ~np.isnan(sweep.road_prob)
    assert 0.3 < seen.mean() < 1.0  # surround rig, but nothing beyond 60 m
    assert np.all(sweep.rgb[~seen] == 0)
    ground = sweep.points[:, 2] < -1.7  # returns from the road surface below the 1.9 m sensor
    assert np.nanmean(sweep.road_prob[ground & seen] > 0.5) > 0.6


def test_paint_is_brighter_than_asphalt(frames) -> None:
    sweep = frames[-1].sweep
    ground = sweep.points[:, 2] < -1.8
    intensity = sweep.intensity[ground]
    assert np.percentile(intensity, 99) > 3 * np.median(intensity)


def test_detections_are_boxes_near_true_vehicles(frames) -> None:
    matched, total = 0, 0
    for frame in frames[10:]:
        T_world_lidar = frame.truth.T_world_base @ frame.T_base_lidar
        truth_xy = frame.truth.vehicle_pose[:, :2]
        for det in frame.detections:
            total += 1
            p = T_world_lidar @ np.r_[det.center_m, 1.0]
            matched += np.min(np.linalg.norm(truth_xy - p[:2], axis=1)) < 1.5
            assert det.label in {"car", "truck", "bus", "motorcycle"} and 0 < det.score <= 1
    assert total > 20 and matched / total > 0.85


def test_ego_moves_on_the_ground_truth_poses(frames) -> None:
    xy = np.array([f.truth.T_world_base[:2, 3] for f in frames])
    np.testing.assert_allclose(frames[0].truth.T_world_base, np.eye(4), atol=1e-9)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert step.max() < 2.5 and xy[-1, 0] > 1.0  # drives forward (+x is the first heading)


def test_dragged_rear_turns_the_heading_gradually_through_a_kink() -> None:
    # the front bumper follows a path with a 90 deg corner, 0.5 m per step, as through a joined OSM
    # junction where SUMO's lane angle turns in one step
    path = np.r_[np.c_[np.arange(0.0, 10.0, 0.5), np.zeros(20)], np.c_[np.full(20, 10.0), np.arange(0.0, 10.0, 0.5)]]
    length = np.array([4.5])
    rear = path[:1] - [[4.5, 0.0]]
    yaws = []
    for front in path:
        rear = drag_rear(front[None], rear, length)
        body = front - rear[0]
        assert np.linalg.norm(body) == pytest.approx(4.5)  # rigid
        yaws.append(np.degrees(np.arctan2(body[1], body[0])))
    assert yaws[19] == pytest.approx(0.0)  # straight until the corner
    turn = np.diff(yaws)
    assert np.all(turn >= 0) and turn.max() < 7.0  # no step turns more than 7 deg (SUMO's angle: 90 at once)
    assert yaws[-1] > 75.0  # ... and 10 m on it heads nearly along the new street
    np.testing.assert_allclose(drag_rear(path[-1:], rear, length), rear, atol=1e-12)  # a standing car stays
