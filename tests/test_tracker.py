"""Tracker on scripted detections: crossing tracks keep identity, occlusions coast, parked is static."""

import numpy as np
from scipy.signal import savgol_filter

from agent.eval.slam import tracker_metrics
from agent.perception.tracker import Tracker, TrackerConfig
from agent.perception.trajectories import SMOOTH_WINDOW, WorldPath, _smooth, track_path
from replay.schema import Detection

DT_NS = 100_000_000


def det(x: float, y: float, yaw: float = 0.0) -> Detection:
    return Detection(center_m=np.array([x, y, 0.8]), size_m=np.array([4.5, 1.9, 1.6]), yaw_rad=yaw,
                     label="car", score=0.9)


def run(script) -> tuple[Tracker, list[np.ndarray]]:
    tracker, ids = Tracker(TrackerConfig()), []
    for k in range(60):
        step = tracker.update(k, k * DT_NS, tuple(script(k * 0.1)), np.eye(4), np.eye(4))
        ids.append(step.track_ids)
    return tracker, ids


def test_crossing_tracks_keep_identity_through_an_occlusion() -> None:
    def script(t: float):
        a = det(-20.0 + 10.0 * t, 0.6)  # eastbound
        b = det(20.0 - 10.0 * t, -0.6, np.pi)  # westbound, passes a at t = 2 s, 1.2 m apart
        c = det(1.5, -25.0 + 10.0 * t, np.pi / 2)  # northbound, crosses both lines
        occluded = 3.0 <= t < 3.5
        return [a, b] if occluded else [a, b, c]
    tracker, ids = run(script)
    first = ids[0]
    assert len(set(first.tolist())) == 3
    for frame_ids in ids:
        assert frame_ids[0] == first[0] and frame_ids[1] == first[1]
        if len(frame_ids) == 3:
            assert frame_ids[2] == first[2]
    assert tracker.births == 3
    assert all(t.moving for t in tracker.all_tracks())


def test_parked_car_is_static_and_a_false_alarm_never_confirms() -> None:
    def script(t: float):
        parked = det(5.0 + 0.05 * np.sin(7 * t), 8.0)
        return [parked, det(-30.0, 30.0)] if abs(t - 2.0) < 1e-6 else [parked]
    tracker, ids = run(script)
    tracks = tracker.all_tracks()
    assert len(tracks) == 1 and not tracks[0].moving
    assert tracker.births == 2


def test_track_path_is_smoothed_and_points_along_motion() -> None:
    rng = np.random.default_rng(0)

    def script(t: float):
        return [det(10.0 * t + rng.normal(0, 0.1), 3.0 + rng.normal(0, 0.1))]
    tracker, _ = run(script)
    (t,) = tracker.all_tracks()
    poses = np.tile(np.eye(4), (60, 1, 1))
    path = track_path(t.track_id, t.label, t.stamps_ns, t.frames, t.p_base.view(), poses)
    assert len(path.xy_m) == 60
    assert np.std(path.xy_m[:, 1] - 3.0) < 0.1
    assert np.all(np.abs(np.angle(np.exp(1j * path.heading_rad[3:-3]))) < 0.3)


def test_tracker_metrics_count_moving_vehicles_only_and_identity_switches() -> None:
    stamps = np.arange(10) * DT_NS
    ego = np.zeros((10, 2))
    # a moving GT car at x = k m and a parked one at (5, 5); one track covers frames 0-4, another 5-9
    gt_ids = [("car1", "parked7")] * 10
    gt_xy = [np.array([[k, 0.0, 0.0], [5.0, 5.0, 0.0]]) for k in range(10)]
    xy = np.c_[np.arange(10) + 0.3, np.zeros(10)]
    tracks = [WorldPath(1, "car", stamps[:5], xy[:5], np.zeros(5)),
              WorldPath(2, "car", stamps[5:8], xy[5:8], np.zeros(3))]
    m = tracker_metrics(tracks, stamps, ego, gt_ids, gt_xy)
    assert m == {"tracked_path_coverage": 0.8, "identity_switches": 1.0, "gt_path_positions": 10.0}


def test_smoothing_is_scipys_savitzky_golay_filter() -> None:
    rng = np.random.default_rng(1)
    for k in (SMOOTH_WINDOW, SMOOTH_WINDOW + 1, 40):
        xy = np.cumsum(rng.normal(size=(k, 2)), axis=0) + 500.0
        np.testing.assert_allclose(_smooth(xy), savgol_filter(xy, SMOOTH_WINDOW, 2, axis=0), atol=1e-9)
