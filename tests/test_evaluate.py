"""tools/evaluate.py end to end: a tiny real LMDB replay, GT GeoJSON, a fresh model saved as weights."""

import json

import cv2
import numpy as np
import pytest
import torch

from agent.eval import synthetic
from agent.eval.baselines import gt_field
from agent.eval.field_metrics import densify
from agent.eval.map_metrics import crop_lanes, lanes_within
from agent.eval.per_sample import SampleEvaluator, sample_truth
from agent.lanes.config import LaneGraphConfig
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.geojson import lanes_to_geojson
from agent.lanes.graph import Lanes
from agent.lanes.lane_map import MapLane
from agent.lanes.raster import Grid, T_world_grid, draw_polylines
from agent.models.dslp import DslpNet, ModelArgs
from agent.models.world_model.net import WorldModelArgs, WorldModelNet, grid_scale
from agent.slam.poses import planar_pose
from learner.config import LearnerConfig
from learner.split import split_keys
from learner.weights import WeightsDir
from replay.config import ReplayConfig
from replay.schema import LanePolyline, Sample, to_unit_u8
from replay.store import Encoded, ReplayReader, ReplayWriter
from tests.learner_support import sample_at
from tools import evaluate

GRID = Grid()
# a two-way road along world x, far longer than a frame (GT lanes must cross the frame border)
WORLD = Lanes((densify(np.array([[-200.0, -1.6], [200.0, -1.6]])), densify(np.array([[200.0, 1.6], [-200.0, 1.6]]))),
              ((), ()))  # fmt: skip
EGO_X_M = (-30.0, -18.0, -6.0, 6.0, 8.0)  # driving east; the last is within 10 m of the one before


def pose_east(x: float) -> np.ndarray:
    """T_world_sample (the ego pose, as samples carry it) of an ego heading east at (x, -1.6), the eastbound lane."""
    return planar_pose(x, -1.6, 0.0)


def make_sample(seq: int, T: np.ndarray, T_stored: np.ndarray | None = None) -> Sample:
    """A fully observed heading-up sample: road where the GT lanes run (3.2 m wide), colour grey there.

    `T_stored`: the pose the sample claims, where it differs from the one its crop was cut at.
    """
    inv = np.linalg.inv(T_world_grid(T))
    local = Lanes(tuple(p @ inv[:2, :2].T + inv[:2, 3] for p in WORLD.xy_m), WORLD.successors)
    half = GRID.extent_m / 2
    inside = crop_lanes(local, np.array([-half, -half]), np.array([half, half]))
    road = draw_polylines(local.xy_m, GRID, width_px=16)
    bev = np.zeros((9, GRID.size_px, GRID.size_px), np.float32)
    bev[0] = np.where(road, 0.9, 0.1)
    bev[1] = 0.027
    bev[2:] = np.where(road, 0.35, 0.6)
    count = np.full((GRID.size_px, GRID.size_px), 4, np.uint8)
    return Sample(
        robot_id="sim", seq=seq, stamp_ns=seq * 10**9, region="r0", resolution_m=GRID.resolution_m,
        T_world_sample=T if T_stored is None else T_stored, present=to_unit_u8(bev), full=to_unit_u8(bev),
        present_count=count, full_count=count,
        static_vehicles=np.zeros((GRID.size_px, GRID.size_px), np.uint8), trajectories=(),
        gt_lanes=tuple(LanePolyline(f"l{i}", p.astype(np.float32)) for i, p in enumerate(inside.xy_m)),
    )  # fmt: skip


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    writer = ReplayWriter(run / "replay", ReplayConfig(initial_map_mib=64))
    writer.append([Encoded.of(make_sample(i, pose_east(x))) for i, x in enumerate(EGO_X_M)])
    # another run's sample in the same store: its GT lanes are not where this run's world has them
    writer.append([Encoded.of(make_sample(len(EGO_X_M), pose_east(40.0), planar_pose(40.0, 18.4, 0.0)))])
    writer.close()
    world = [MapLane(i, p, WORLD.successors[i], 0.0, "") for i, p in enumerate(WORLD.xy_m)]
    (run / "gt").mkdir()
    (run / "gt" / "lanes.geojson").write_text(lanes_to_geojson(world))
    (run / "lane_map.geojson").write_text(lanes_to_geojson(world[:1]))  # the run mapped one lane only
    torch.manual_seed(0)
    WeightsDir(run / "weights").save(DslpNet(ModelArgs()), parent=None, step=0)  # fresh, untrained
    return run


def test_evaluate_writes_a_report_and_a_panel(run_dir) -> None:
    assert evaluate.main([str(run_dir), "--weights", str(run_dir / "weights"), "--panels", "2"]) == 0
    report = json.loads((run_dir / "evaluation.json").read_text())
    assert report["weights"]["version"] == 1
    # 8 m is < 10 m from 6 m; the foreign sample is skipped
    assert report["samples"] == {"stored": 6, "evaluated": 4, "without_gt": 0, "misplaced": 1}
    fields = report["fields"]
    assert set(fields) == {"model", "gt_field", "uninformed"}
    assert fields["gt_field"]["iou"]["mean"] >= 0.8 and fields["gt_field"]["f1"]["mean"] >= 0.85
    assert fields["uninformed"]["paths"]["mean"] == 0  # a uniform DP supports no heading: no graph
    for source in fields.values():
        assert source["nll_slp"]["samples"] == 4 and np.isfinite(source["nll_slp"]["mean"])
    assert len(report["per_sample"]) == 4 and set(report["per_sample"][0]["sources"]) == set(fields)
    assert report["per_sample"][0]["scene"] == {"kind": "straight", "arms": 2, "multi_lane": False}
    by_scene = report["by_scene"]  # every sample sees the same straight two-way road
    assert set(by_scene["ceiling_iou"]) == {"straight", "all"} and by_scene["ceiling_iou"]["straight"] == 1.0
    straight = by_scene["sources"]["gt_field"]["straight"]
    assert straight["iou"]["samples"] == 4 and straight["iou"]["mean"] == fields["gt_field"]["iou"]["mean"]
    m = report["map"]
    assert m["run_lane_map"]["geo_precision"] == pytest.approx(1.0)  # its lane is a GT lane
    assert m["run_lane_map"]["geo_recall"] == pytest.approx(0.5, abs=0.01)  # one of two
    assert m["offline_gt_field"]["geo_f1"] > 0.8 and m["offline_gt_field"]["apls"] > 0.8
    assert m["run_lane_map"]["apls_pred_to_gt"] == pytest.approx(1.0)  # its one lane's paths are all in the GT
    panel = cv2.imread(str(run_dir / "evaluation.png"))
    assert panel.shape == (2 * 256 + 2, 4 * 256 + 3 * 2, 3)  # 2 samples x (input, SLP, DP, graph)


def test_without_weights_only_the_baselines_are_reported(run_dir, tmp_path) -> None:
    assert evaluate.main([str(run_dir), "--out", str(tmp_path), "--limit", "1"]) == 0
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["weights"] is None and set(report["fields"]) == {"gt_field", "uninformed"}
    assert report["samples"]["evaluated"] == 1


def test_a_fast_profile_model_sees_its_own_grid_and_is_scored_on_the_256_px_grid(run_dir, tmp_path) -> None:
    torch.manual_seed(0)
    weights = WeightsDir(tmp_path / "weights")
    weights.save(DslpNet(ModelArgs(grid_px=128, resolution_m=0.4)), parent=None, step=0)
    assert evaluate.main([str(run_dir), "--weights", str(tmp_path / "weights"), "--out", str(tmp_path),
                          "--panels", "1"]) == 0
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["grid"] == {"size_px": 256, "resolution_m": 0.2}
    assert report["fields"]["model"]["f1"]["samples"] == 4 and "offline_model" in report["map"]
    panel = cv2.imread(str(tmp_path / "evaluation.png"))
    assert panel.shape == (128, 4 * 128 + 3 * 2, 3)  # input, SLP, DP, graph on the model's 128 px grid


def test_a_world_model_completes_on_the_models_grid_and_one_for_other_cells_is_refused(run_dir, tmp_path,
                                                                                     capsys) -> None:
    torch.manual_seed(0)
    weights = WeightsDir(tmp_path / "weights")
    weights.save(DslpNet(ModelArgs(grid_px=128, resolution_m=0.4)), parent=None, step=0)
    world = WeightsDir(tmp_path / "weights", kind="world_model")
    world.save(WorldModelNet(WorldModelArgs()), parent=None, step=0)  # scale 8: 3.2 m cells on the 0.4 m crop
    world.save(WorldModelNet(WorldModelArgs(scale=grid_scale(0.4))), parent=1, step=0)
    args = [str(run_dir), "--weights", str(tmp_path / "weights" / "v000001.json"), "--out", str(tmp_path)]
    assert evaluate.main([*args, "--world-model", str(tmp_path / "weights" / "wm-v000001.json")]) == 1
    assert "--world-model refused: the world model reduces by 8, i.e. 3.2 m cells" in capsys.readouterr().err
    assert evaluate.main([*args, "--world-model", str(tmp_path / "weights" / "wm-v000002.json")]) == 0
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["fields"]["model_wm"]["f1"]["samples"] == 4


def test_a_missing_replay_is_one_line_and_exit_code_1(tmp_path, capsys) -> None:
    assert evaluate.main([str(tmp_path)]) == 1
    assert "no replay store" in capsys.readouterr().err


def test_sample_scores_of_the_gt_lanes_themselves() -> None:
    lanes = synthetic.straight()
    f = gt_field(lanes, GRID)
    truth = sample_truth(lanes.xy_m, f.feasible, GRID)
    scores, graph = SampleEvaluator(LaneGraphFitter(LaneGraphConfig(), GRID)).score(f, truth)
    assert scores.paths == 2 and scores.iou > 0.95 and scores.f1 > 0.95
    assert scores.dir_acc == 1.0  # the GT field's DP is the GT target itself on labelled cells


def test_lanes_within_an_area_keep_their_order_and_successors() -> None:
    import shapely

    lanes = Lanes((np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[10.0, 0.0], [10.0, 10.0]])), ((1,), ()))
    area = shapely.box(-1, -1, 11, 5).difference(shapely.box(3, -1, 5, 1))  # cuts lane 0 in two
    got = lanes_within(lanes, area)
    assert len(got.xy_m) == 3
    np.testing.assert_allclose(got.xy_m[0][[0, -1]], [[0, 0], [3, 0]])
    np.testing.assert_allclose(got.xy_m[1][[0, -1]], [[5, 0], [10, 0]])
    np.testing.assert_allclose(got.xy_m[2][[0, -1]], [[10, 0], [10, 5]])
    assert got.successors == ((1,), (2,), ())


def test_held_out_scores_only_the_samples_the_learner_holds_out(tmp_path) -> None:
    writer = ReplayWriter(tmp_path / "replay", ReplayConfig())
    writer.append([Encoded.of(sample_at("a", i, "run0", 10.0 * i)) for i in range(50)])
    writer.close()
    reader = ReplayReader(tmp_path / "replay")
    held = split_keys(reader, LearnerConfig(val_region_share=0.2)).held_out
    scored = evaluate.spaced_samples(reader, 0.0, 1000, 0.2)
    reader.close()
    assert held and sorted((s.robot_id, s.seq) for s in scored) == sorted(held)
