"""The status, metrics line and summary records: through JSON and back with the keys readers use."""

import json

from agent.records import (
    Lag,
    LearnerOutcome,
    LearnerState,
    LiveSummary,
    MappingSummary,
    MetricsLine,
    ReplayOutcome,
    ReplayState,
    RunSummary,
    StageTiming,
    Status,
    TruthScores,
)
from agent.sources.base import SourceCounts
from agent.sources.sim.process import SimSummary

# the keys a simulated run wrote before the records (tests/, tools/ and the README read them)
SUMMARY_KEYS = [
    "source", "world", "world_key", "seed", "pace", "frames", "dropped_frames", "dropped_frames_at_handover",
    "ego_loop_m", "gt_lanes", "buildings", "sim_time_s", "wall_time_s", "rss_mib", "points_per_sweep_median",
    "timings", "stopped_by", "error", "frames_skipped", "distance_m", "pose_graph_nodes", "loop_closures_accepted",
    "loop_closures_rejected", "samples", "samples_rejected", "tracks", "stage_median_ms", "ate_alignment",
    "ate_rmse_m", "ate_rmse_odom_m", "loop_closures_false", "tracked_path_coverage", "identity_switches",
    "gt_path_positions", "tracked_path_coverage_slam_poses", "identity_switches_slam_poses", "start_weights",
    "model_version", "versions_live", "versions_refused", "world_model_version", "world_model_versions_live",
    "world_model_versions_refused", "inferences", "inference_offered", "frames_skipped_by_inference",
    "inference_lag_s", "lane_map_by_version", "learner", "samples_unacked", "samples_dropped",
    # added with pose continuity and the simulated ego's safety driver
    "driving", "pose_jumps", "segments", "loop_closures_refused_across_jumps", "jumps", "ate_rmse_segments_m",
    "worker_restarts",  # added with the restart of dead worker children
    "replay_client_errors",  # added with the soak's full spool disk
]  # fmt: skip
STATUS_KEYS = [
    "robot_id", "wall_s", "frames", "frame_hz", "inferences", "inference_hz", "inference_lag_s",
    "frames_skipped_by_inference", "samples", "loop_closures", "distance_m", "model_version", "start_weights",
    "versions_live", "versions_refused", "source", "world_model_version", "world_model_versions_live", "learner",
    "replay", "worker_restarts",
]  # fmt: skip
VERSION = {"version": "untrained", "sha256": "", "live_unix_s": 1.5, "source": "start", "phases_s": {}}
LEARNER = LearnerState("up", 1, 4242, None)


def _through_json(record) -> dict:
    return json.loads(json.dumps(record.to_json()))


def _summary(**parts) -> RunSummary:
    source = SimSummary("sim", 151, 2, "grid", "grid-53", 1, "lockstep", 1, 1628.3, 2792, 1341)
    truth = TruthScores("SE(3) Umeyama, no scale", 0.06, 0.063, 0, 0.94, 0.0, 69.0, 0.94, 0.0)
    mapping = MappingSummary(150, 0, 89.4, 5, 0, 0, 53, 0, 25, {"odometry": 10.2}, truth)
    live = LiveSummary("untrained (random init, seed 0)", "untrained", (VERSION,), (), None, (), (), 4, 30, 26,
                       Lag(4.2, 7.5), ({"version": "untrained", "inferences": 4, "geo_f1": 0.1},))
    fields = {"source": source, "sim_time_s": 15.0, "wall_time_s": 17.0, "rss_mib": 703.0,
              "points_per_sweep_median": 30015, "timings": {"lidar": StageTiming(30.5, 49.4)},
              "stopped_by": "duration", "error": None, "mapping": mapping, "live": live,
              "learner": LearnerOutcome(LEARNER, "/run/learner/learner.log"), "replay": ReplayOutcome(0, 0, 0)}
    return RunSummary(**(fields | parts))


def test_the_summary_goes_through_json_with_the_keys_of_before() -> None:
    summary = _summary()
    back = _through_json(summary)
    assert sorted(back) == sorted(SUMMARY_KEYS)
    assert back["frames"] == summary.frames == 150  # the registered frames replace the source's
    assert back["timings"] == {"lidar": {"median_ms": 30.5, "p95_ms": 49.4}}
    assert back["inference_lag_s"] == {"median": 4.2, "p95": 7.5} and back["versions_live"] == [VERSION]
    assert back["learner"] == {"state": "up", "learners": 1, "child_pid": 4242, "child_exit_code": None,
                               "log": "/run/learner/learner.log"}
    assert back["ate_rmse_m"] == 0.06 and back["stage_median_ms"] == {"odometry": 10.2}


def test_a_stage_whose_close_failed_leaves_its_entries_out() -> None:
    summary = _summary(mapping=None, live=None, stopped_by="error", error="closing the live loop failed: OSError")
    back = _through_json(summary)
    assert back["frames"] == summary.frames == 151 and "distance_m" not in back and "model_version" not in back
    assert back["stopped_by"] == "error" and back["samples_unacked"] == 0


def test_the_mapping_part_without_ground_truth_has_no_scores() -> None:
    mapping = MappingSummary(10, 1, 5.0, 1, 0, 0, 0, 0, 0, {}, None)
    assert "ate_rmse_m" not in _through_json(mapping) and _through_json(mapping)["frames_skipped"] == 1


def test_the_status_goes_through_json_with_the_keys_of_before() -> None:
    counts = SourceCounts(142, 0, 29891, {"malformed": 3})
    status = Status("r1", 8.2, 142, 17.2, 1, 0.12, None, 26, 53, 0, 89.2, "untrained", "untrained", (VERSION,), 0,
                    counts, None, (), LEARNER, ReplayState(True, 0, 53, 0, None))
    back = _through_json(status)
    assert list(back) == STATUS_KEYS
    assert back["source"] == {"frames": 142, "dropped": 0, "points": 29891, "malformed": 3}
    assert back["learner"] == {"state": "up", "learners": 1, "child_pid": 4242, "child_exit_code": None}
    assert back["replay"] == {"daemon_up": True, "pending": 0, "acked": 53, "resent": 0, "child_pid": None}
    assert back["inference_lag_s"] is None and back["versions_live"] == [VERSION]


def test_a_metrics_line_has_the_counters_and_a_key_per_stage() -> None:
    line = MetricsLine(1.262, 1.9, SourceCounts(19, 0, 29564), 1201.0, {"lidar": 35.3, "loop_cpu": 13.8})
    assert _through_json(line) == {"wall_s": 1.262, "sim_s": 1.9, "frames": 19, "dropped": 0, "points": 29564,
                                   "rss_mib": 1201.0, "lidar_ms": 35.3, "loop_cpu_ms": 13.8}
