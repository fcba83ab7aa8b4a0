"""Pose graph and loop closure: a drifting loop is corrected; false candidates are rejected."""

import os
import signal
import time

import numpy as np
import pytest
from map_closures.voxel_map import VoxelMap

from agent.slam.loop_closure import LoopCloser, LoopClosureConfig, LoopResult, verify
from agent.slam.odometry import OdometryStep
from agent.slam.pose_graph import PoseGraph, PoseGraphConfig
from agent.slam.poses import planar_pose
from tests.synthetic_town import MOUNT_HEIGHT, Town, cast, make_town

SQUARE_M = 100.0
STEP_M = 2.0


def square_loop() -> list[np.ndarray]:
    """Ground-truth base poses every 2 m around a 100 m square, back to the start."""
    poses, per_side = [], int(SQUARE_M / STEP_M)
    for side in range(4):
        yaw = side * np.pi / 2
        x0, y0 = [(0, 0), (SQUARE_M, 0), (SQUARE_M, SQUARE_M), (0, SQUARE_M)][side]
        for i in range(per_side):
            poses.append(planar_pose(x0 + np.cos(yaw) * i * STEP_M, y0 + np.sin(yaw) * i * STEP_M, yaw))
    poses.append(planar_pose(0.0, 0.0, 2 * np.pi))
    return poses


def drifting_odometry(truth: list[np.ndarray], yaw_bias_rad: float) -> list[np.ndarray]:
    """Dead reckoning with a constant yaw error per step."""
    out = [truth[0]]
    for a, b in zip(truth[:-1], truth[1:], strict=True):
        out.append(out[-1] @ np.linalg.inv(a) @ b @ planar_pose(0, 0, yaw_bias_rad))
    return out


def steps(poses: list[np.ndarray]) -> list[OdometryStep]:
    pts = np.zeros((1, 3))
    return [OdometryStep(stamp_ns=i * 10**8, T_odom_base=T, points_base=pts) for i, T in enumerate(poses)]


def ate(graph: PoseGraph, truth: list[np.ndarray]) -> float:
    est = graph.world_poses()[:, :2, 3]
    gt = np.stack(truth)[:, :2, 3]
    return float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))))


def test_drifting_loop_is_corrected_by_one_closure() -> None:
    truth = square_loop()
    graph = PoseGraph(PoseGraphConfig(node_spacing_m=20.0), closer=None)
    for s in steps(drifting_odometry(truth, yaw_bias_rad=0.001)):
        graph.add(s)
    before = ate(graph, truth)
    last = graph.num_nodes - 1
    first = next(i for i, a in enumerate(graph.anchors) if a.node_id == last)
    T_ref_query = np.linalg.inv(truth[0]) @ truth[first]
    moved = graph.close_loops([LoopResult(0, last, T_ref_query, 20, 0.9, True, "")])
    after = ate(graph, truth)
    assert graph.num_nodes == 20 and len(graph.accepted) == 1
    assert before > 2.0 and after < 0.15 * before
    assert last in moved and 0 not in moved


def test_wrong_closure_is_gated_and_counted() -> None:
    truth = square_loop()
    graph = PoseGraph(PoseGraphConfig(node_spacing_m=20.0), closer=None)
    for s in steps(drifting_odometry(truth, yaw_bias_rad=0.001)):
        graph.add(s)
    wrong = planar_pose(40.0, 0.0, 0.5)  # claims the end lies 40 m from where the loop closes
    assert graph.close_loops([LoopResult(0, graph.num_nodes - 1, wrong, 20, 0.9, True, "")]) == {}
    assert graph.rejected == 1 and graph.accepted == []


def sweeps(town, T_world_node: np.ndarray, xs: list[float], seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(points_base, T_node_base) of static sweeps at (x, node y)."""
    out = []
    for i, x in enumerate(xs):
        T = planar_pose(x, T_world_node[1, 3], 0.0)
        sweep, _ = cast(town, lambda t, T=T: T, 0.0, seed=seed + i)
        out.append((sweep.points + [0, 0, MOUNT_HEIGHT], np.linalg.inv(T_world_node) @ T))
    return out


def local_map(town, T_world_node: np.ndarray, xs: list[float], seed: int = 0) -> np.ndarray:
    """A node-frame local map, built as the detection process builds it from the sweeps."""
    vmap = VoxelMap(0.5, 100.0)
    for points, T_node_base in sweeps(town, T_world_node, xs, seed):
        vmap.integrate_frame(points, T_node_base)
    return vmap.point_cloud()


@pytest.fixture(scope="module")
def town():
    return make_town(seed=3)


def test_true_candidate_verified_false_candidate_rejected(town) -> None:
    cfg = LoopClosureConfig()
    T_a, T_b = planar_pose(10.0, 0.0, 0.0), planar_pose(11.5, 0.0, 0.0)
    ref = local_map(town, T_a, [10.0, 14.0, 18.0])
    query = local_map(town, T_b, [11.5, 15.5], seed=7)
    T_true = np.linalg.inv(T_a) @ T_b
    T, overlap, reason = verify(cfg, ref, query, planar_pose(1.0, 0.3, 0.02))
    assert reason == "" and overlap > 0.6
    assert np.linalg.norm(T[:2, 3] - T_true[:2, 3]) < 0.2
    far = local_map(town, planar_pose(250.0, 0.0, 0.0), [250.0, 254.0])  # another street
    _, overlap_far, reason_far = verify(cfg, ref, far, np.eye(4))
    assert reason_far != "" and overlap_far < cfg.min_overlap


def test_false_candidate_along_a_corridor_is_rejected() -> None:
    # two unbroken facades: ray-cast maps of one street overlap at any shift along it (as in Helsinki)
    corridor = Town(np.array([[-150.0, 150.0, 7.0, 20.0, 12.0], [-150.0, 150.0, -20.0, -7.0, 12.0]]))
    cfg = LoopClosureConfig()
    ref = local_map(corridor, planar_pose(0.0, 0.0, 0.0), [0.0, 4.0, 8.0])
    query = local_map(corridor, planar_pose(20.0, 0.0, 0.0), [20.0, 24.0], seed=5)
    T, overlap, reason = verify(cfg, ref, query, planar_pose(15.0, 0.3, 0.01))  # 5 m short, as drifted odometry
    assert abs(T[0, 3] - 20.0) > 2.0  # ICP cannot find the true shift ...
    assert overlap >= cfg.min_overlap  # ... and the overlap test alone would accept it
    assert reason.startswith("degenerate")


@pytest.mark.parametrize("built_from", ["maps", "sweeps"])
def test_detector_process_finds_a_revisit(town, built_from) -> None:
    closer = LoopCloser(LoopClosureConfig(), local_map_range_m=100.0)
    try:
        for i, x in enumerate((0.0, 20.0, 40.0, 60.0, 80.0, 1.0)):  # the last map revisits the first
            xs = [x + 2.0 * k for k in range(5)]
            if built_from == "maps":
                closer.submit(i, local_map(town, planar_pose(x, 0.0, 0.0), xs, seed=i))
            else:  # as the pose graph does: each sweep to the process, which builds the map
                for points, T_node_base in sweeps(town, planar_pose(x, 0.0, 0.0), xs, seed=i):
                    closer.add_frame(i, points, T_node_base)
                closer.submit(i)
        results = closer.drain(timeout_s=60.0)
    finally:
        closer.close()
    found = [r for r in results if r.accepted]
    assert [(r.ref_id, r.query_id) for r in found] == [(0, 5)]
    assert abs(found[0].T_ref_query[0, 3] - 1.0) < 0.3


def test_nearby_older_nodes_are_proposed_with_planar_guesses() -> None:
    class Recorder:
        def __init__(self) -> None:
            self.guesses: dict[int, dict[int, np.ndarray]] = {}

        def add_frame(self, map_id: int, points_base: np.ndarray, T_node_base: np.ndarray) -> None:
            pass

        def submit(self, map_id: int, points: np.ndarray | None, guesses: dict) -> None:
            self.guesses[map_id] = guesses

        def poll(self) -> list:
            return []

        def drain(self, timeout_s: float) -> list:
            return []

    truth = square_loop()
    rec = Recorder()
    graph = PoseGraph(PoseGraphConfig(node_spacing_m=20.0), closer=rec)
    for s in steps(truth):
        graph.add(s)
    graph.finish(timeout_s=1.0)
    # only the last two nodes (380 m and 400 m along, 20 m and 0 m from the start) have older nodes
    # within 25 m and at least 100 m of travel back; the two nearest are proposed
    assert sorted(rec.guesses) == list(range(21)) and all(not rec.guesses[k] for k in range(19))
    assert set(rec.guesses[20]) == {0, 1}
    ((ref, T),) = rec.guesses[19].items()
    assert ref == 0
    np.testing.assert_allclose(T, np.linalg.inv(graph.T_world_node(0)) @ graph.T_world_node(19), atol=1e-6)


def test_a_dead_detection_process_is_restarted_and_finds_revisits_among_the_maps_after_it(town) -> None:
    closer = LoopCloser(LoopClosureConfig(), local_map_range_m=100.0)
    try:
        for points, T_node_base in sweeps(town, planar_pose(0.0, 0.0, 0.0), [0.0, 2.0], seed=9):
            closer.add_frame(0, points, T_node_base)
        os.kill(closer._worker.pid, signal.SIGKILL)
        while closer._worker.is_alive():
            time.sleep(0.01)
        for points, T_node_base in sweeps(town, planar_pose(0.0, 0.0, 0.0), [4.0, 6.0], seed=11):
            closer.add_frame(0, points, T_node_base)  # a new process; map 0's first sweeps died with the old one
        closer.submit(0)  # so it is never submitted
        assert closer.restarts == 1 and closer.pending == 0
        for i, x in enumerate((0.0, 20.0, 40.0, 60.0, 80.0, 1.0), start=1):  # the last map revisits the first
            for points, T_node_base in sweeps(town, planar_pose(x, 0.0, 0.0), [x + 2.0 * k for k in range(5)], seed=i):
                closer.add_frame(i, points, T_node_base)
            closer.submit(i)
        results = closer.drain(timeout_s=60.0)
    finally:
        closer.close()
    assert closer.pending == 0 and closer.restarts == 1
    assert [(r.ref_id, r.query_id) for r in results if r.accepted] == [(1, 6)]
