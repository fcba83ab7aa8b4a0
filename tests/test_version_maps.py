"""Lane-map scores per model version: each version's own map against ground truth in the area it covered."""

import json
import os
import signal

import numpy as np
import pytest
import shapely

from agent.eval.version_maps import NullVersionMaps, crop_square, make_version_maps
from agent.lanes.config import LanesSection
from agent.lanes.graph import LaneGraph
from agent.live.inference import InferenceResult, Job
from tests.test_lanes_map import GRID, ROAD, field_at, pose

N = GRID.size_px


def result(version: str, x: float, lane_field: bool) -> InferenceResult:
    """An inference at (x, 3) driving east: the GT field of ROAD, or a field that sees no lane."""
    T = pose(x, 3.0, 0.0)
    slp, dp, _ = field_at(T)
    if not lane_field:
        slp = np.zeros_like(slp)
    bev = np.ones((9, N, N), np.float32)  # road observed everywhere
    return InferenceResult(Job(0, 0, T, bev, 0.0), slp, dp, LaneGraph(GRID, (), (), ()), [], None, version, {})


def gt_file(tmp_path):
    path = tmp_path / "lanes.geojson"
    feature = {"type": "Feature", "geometry": {"type": "LineString", "coordinates": ROAD.tolist()},
               "properties": {"id": 0, "successors": []}}
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))
    return path


def test_each_version_is_scored_on_its_own_fields_in_order(tmp_path) -> None:
    maps = make_version_maps(LanesSection(), GRID, gt_file(tmp_path))
    maps.add(result("", 0.0, lane_field=False))  # the untrained net sees nothing
    maps.add(result("", 10.0, lane_field=False))
    maps.add(result("v1", 20.0, lane_field=True))  # v1 sees the road exactly
    entries = maps.close()
    assert [(e["version"], e["inferences"]) for e in entries] == [("untrained", 2), ("v1", 1)]
    untrained, v1 = entries
    assert untrained["lanes"] == 0 and untrained["geo_precision"] is None and untrained["geo_recall"] == 0.0
    # one crop's field: the fitted lane stops a few metres short of the crop's edges (0.88 recall since the
    # support check on entries and exits), so the bounds say "this version's map was scored", not fit quality
    assert v1["gt_lanes"] == 1 and v1["geo_precision"] > 0.95 and v1["geo_recall"] > 0.8
    assert v1["topo_f1"] > 0.85 and v1["area_m2"] == round(GRID.extent_m**2, 1)  # one crop's square
    assert untrained["area_m2"] == round(GRID.extent_m * (GRID.extent_m + 10.0), 1)  # two crops 10 m apart


def test_crop_square_turns_with_the_pose() -> None:
    square = crop_square(pose(5.0, 0.0, np.radians(30)), 10.0)
    assert square.area == pytest.approx(100.0)
    assert square.contains(shapely.Point(5.0, 0.0)) and not square.contains(shapely.Point(5.0, 7.5))


def test_without_ground_truth_nothing_is_scored(tmp_path) -> None:
    maps = make_version_maps(LanesSection(), GRID, tmp_path / "missing.geojson")
    assert isinstance(maps, NullVersionMaps) and maps.close() == []


def test_the_live_lane_map_is_scored_for_the_status(tmp_path, monkeypatch) -> None:
    import dataclasses
    import time

    from agent.eval import version_maps
    from agent.lanes.lane_map import MapLane

    monkeypatch.setattr(version_maps, "LIVE_SCORE_S", 0.0)
    maps = make_version_maps(LanesSection(), GRID, gt_file(tmp_path))
    lane = MapLane(id=1, xy_m=np.array([[-30.0, 3.0], [30.0, 3.0]]), successors=(), nll_per_m=0.5,
                   model_version="v1")  # on the GT road, across the crop
    live = result("v1", 0.0, lane_field=True)
    maps.add(dataclasses.replace(live, lane_map=(lane,)))
    deadline = time.monotonic() + 60
    while (score := maps.latest()) is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert score is not None and score[0] == "the live map" and score[1] > 0.9  # the lane lies on the GT road
    maps.close()


def test_a_scorer_killed_with_maps_to_score_is_restarted_and_scores_them_all(tmp_path) -> None:
    maps = make_version_maps(LanesSection(), GRID, gt_file(tmp_path))
    maps.add(result("", 0.0, lane_field=False))
    maps.add(result("v1", 20.0, lane_field=True))  # the untrained map goes to the scorer
    os.kill(maps._scorer.pid, signal.SIGKILL)
    maps.add(result("v2", 20.0, lane_field=True))  # so does v1's, to the dead one
    entries = maps.close()
    assert [e["version"] for e in entries] == ["untrained", "v1", "v2"] and maps.restarts == 1
    assert entries[2]["geo_precision"] > 0.95  # scored by the new scorer like any other
