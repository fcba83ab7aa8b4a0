"""A pose that jumps splits the run: no loop closure, no sample and no trajectory metric spans the jump."""

from collections.abc import Iterator

import numpy as np

from agent.config import AgentSection
from agent.eval.slam import ate_rmse
from agent.mapping import Mapping
from agent.slam.continuity import ContinuityConfig, PoseLimits
from agent.slam.loop_closure import LoopResult
from agent.slam.poses import planar_pose
from replay.schema import Frame
from tests.synthetic_town import frames_along, make_town, straight
from tests.test_odometry import ListSink, relative_to_first

FRAMES, JUMP_AT, JUMP_M = 80, 40, 60.0


class JumpingSource:
    """Wraps a drive down the synthetic street and sets the car down JUMP_M further on at frame JUMP_AT,
    as SUMO's teleport did to the simulated ego; yields frames like any source."""

    def __init__(self) -> None:
        drive = straight(8.0)

        def pose_at(t: float) -> np.ndarray:
            return planar_pose(JUMP_M, 0.0, 0.0) @ drive(t) if t > JUMP_AT * 0.1 + 1e-9 else drive(t)

        self.frames = relative_to_first(frames_along(make_town(seed=4), pose_at, FRAMES))

    def __iter__(self) -> Iterator[Frame]:
        yield from self.frames


def test_limits_pass_driving_and_catch_a_jump() -> None:
    limits = PoseLimits(ContinuityConfig())
    drive = straight(8.0, yaw_rate=0.2)
    assert all(limits.check(int(i * 1e8), drive(i * 0.1)) is None for i in range(50))
    assert "moved" in limits.check(int(50 * 1e8), planar_pose(30.0, 0.0, 0.0) @ drive(5.0))


def test_a_pose_jump_splits_the_run(tmp_path) -> None:
    source = JumpingSource()
    cfg = AgentSection.model_validate({"pose_graph": {"loop_closure": {"enabled": False}}})
    sink = ListSink()
    mapping = Mapping(cfg, "r1", sink, tmp_path)
    for frame in source:
        mapping.step(frame)
    # a closure between the first node and the last one (across the jump) is refused
    first, last = 0, mapping.graph.num_nodes - 1
    across = LoopResult(first, last, np.eye(4), 100, 0.9, True, "")
    assert mapping.graph.close_loops([across]) == {}
    summary = mapping.finish()
    est, gt = mapping.graph.world_poses(), np.stack([f.truth.T_world_base for f in source.frames])

    jump_ns = source.frames[JUMP_AT].stamp_ns
    assert summary.pose_jumps >= 1 and summary.jumps[0]["stamp_ns"] == jump_ns
    assert summary.jumps[0]["what"] in ("odometry", "registration", "truth")
    assert summary.segments == summary.pose_jumps + 1
    assert summary.loop_closures_refused_across_jumps == 1 and summary.loop_closures_accepted == 0
    # metrics per segment: each side aligned on its own, so the 60 m jump is not charged to every frame
    # (after it, kiss-icp's new map of one sweep slides along the synthetic street: the second segment is poor)
    assert len(summary.truth.ate_rmse_segments_m) == summary.segments
    assert summary.truth.ate_rmse_segments_m[0] < 0.5
    assert summary.truth.ate_rmse_m < ate_rmse(est, gt) / 2
    # samples on both sides, none whose past or future reaches over the jump
    assert sink.samples
    horizon_s = 10.0 / 8.0 + 0.2  # [agent.samples] past and future horizons at 8 m/s
    assert all(abs(s.stamp_ns - jump_ns) * 1e-9 > horizon_s for s in sink.samples)
    for s in sink.samples:
        ego = next(t for t in s.trajectories if t.track_id == -1)
        assert np.max(np.linalg.norm(np.diff(ego.xy_m, axis=0), axis=1)) < 5.0
