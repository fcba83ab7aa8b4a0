"""The live DSLP input (agent/live/completion.py): x or x_hat with their F and D, the world model's own
version line loaded and swapped between completions, and the live conditioning trajectories."""

import time

import numpy as np
import pytest
import torch

from agent.lanes.raster import Grid
from agent.live.completion import CompletedInput, PartialInput, load_world_model, make_dslp_input, trajectory_cells
from agent.live.config import WorldModelConfig
from agent.models.dslp import DslpNet
from agent.models.world_model.net import ROAD_ONE, WorldModelArgs, WorldModelNet
from agent.perception.bev.input import road_evidence
from agent.perception.trajectories import WorldPath
from agent.weights.check import Arrival
from core.errors import WeightsError
from learner.weights import WeightsDir

torch.set_num_threads(1)
TINY = WorldModelArgs(scale=2, widths=(8, 8, 8), latents=(1, 1, 1), z_channels=4, mixtures=3)
N = 16
GRID = Grid(size_px=N, resolution_m=0.8)  # TINY reduces by 2: 1.6 m cells


def tiny(seed: int) -> WorldModelNet:
    torch.manual_seed(seed)
    return WorldModelNet(TINY).eval()


def crop():
    rng = np.random.default_rng(0)
    bev = rng.random((9, N, N)).astype(np.float32)
    observed = np.zeros((N, N), bool)
    observed[N // 2 :] = True
    traj = np.zeros((N, N), bool)
    traj[2:14, 8] = True
    return bev, observed, traj


def test_partial_input_is_x_with_the_no_world_model_sets() -> None:
    bev, observed, traj = crop()
    inp = PartialInput().prepare(bev, observed, traj)
    assert inp.bev is bev and inp.tries == 0
    road = road_evidence(bev)  # the camera's r where it saw the cell, else the ground share (docs/method.md §2)
    assert np.array_equal(inp.feasible, road >= 0.5) and np.array_equal(inp.drivable, road > 0.5)


def test_completed_input_loads_its_own_line_and_swaps_between_completions(tmp_path) -> None:
    store = WeightsDir(tmp_path, kind="world_model")
    store.save(tiny(0), parent=None, step=1)
    WeightsDir(tmp_path).save(DslpNet(), parent=None, step=1)
    model, manifest = load_world_model(tmp_path)  # the newest wm-v file, not the DSLP v000001
    assert manifest.kind == "world_model" and manifest.version == 1
    live = make_dslp_input(WorldModelConfig(enabled=True, tries=3), tmp_path, None, GRID)
    assert isinstance(live, CompletedInput) and live.version == "wm-v1"
    bev, observed, traj = crop()
    torch.manual_seed(5)
    inp = live.prepare(bev, observed, traj)
    assert inp.bev.shape == (9, N, N) and 1 <= inp.tries <= 3
    assert np.array_equal(inp.feasible, inp.bev[0] >= ROAD_ONE) and np.array_equal(inp.drivable, inp.bev[0] > 0)
    assert np.all(inp.feasible[observed] == ((bev[0] > 0.5) | _dilated(traj))[observed])  # x kept where seen
    m2 = store.save(tiny(1), parent=1, step=2)
    live.offer(*store.load(m2.version), Arrival(time.monotonic(), "file", {"fetch": 0.0}))
    assert live.version == "wm-v2"  # live at once: the next completion runs on it, a running one keeps its own
    assert live.versions_live[-1]["first_inference_s"] is None
    torch.manual_seed(5)
    swapped = live.prepare(bev, observed, traj)
    assert not np.array_equal(swapped.bev, inp.bev)
    assert [e["version"] for e in live.versions_live] == ["wm-v1", "wm-v2"]
    assert live.versions_live[-1]["source"] == "file" and live.versions_live[-1]["first_inference_s"] >= 0


def _dilated(cells: np.ndarray) -> np.ndarray:
    padded = np.pad(cells, 1)
    return np.any([padded[1 + dr : N + 1 + dr, 1 + dc : N + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], 0)


def test_make_dslp_input_fails_at_the_edge() -> None:
    assert isinstance(make_dslp_input(WorldModelConfig(), None, None, GRID), PartialInput)
    with pytest.raises(WeightsError, match="needs --weights"):
        make_dslp_input(WorldModelConfig(enabled=True), None, None, GRID)
    bev, observed, _ = crop()
    with pytest.raises(ValueError, match="trajectory cells"):
        CompletedInput(tiny(0), None, 2, GRID).prepare(bev, observed, None)


def test_a_world_model_for_another_grid_is_refused_at_start_and_at_a_swap(tmp_path) -> None:
    store = WeightsDir(tmp_path, kind="world_model")
    store.save(tiny(0), parent=None, step=1)
    with pytest.raises(WeightsError, match=r"refused: the world model reduces by 2, i.e. 0.8 m cells"):
        make_dslp_input(WorldModelConfig(enabled=True), tmp_path, None, Grid(size_px=N, resolution_m=0.4))
    live = make_dslp_input(WorldModelConfig(enabled=True), tmp_path, None, GRID)
    other = WorldModelNet(WorldModelArgs(scale=4, widths=(8, 8), latents=(1, 1), z_channels=4, mixtures=3))
    m2 = store.save(other, parent=1, step=2)
    live.offer(*store.load(m2.version), Arrival(time.monotonic(), "file", {"fetch": 0.0}))
    assert live.version == "wm-v1" and [e["version"] for e in live.versions_live] == ["wm-v1"]  # kept its own


def test_trajectory_cells_keep_only_the_past_in_the_heading_up_crop() -> None:
    grid = Grid(size_px=64, resolution_m=0.5)
    stamps = np.arange(0, 21) * 10**9  # 1 s apart
    east = WorldPath(7, "car", stamps, np.stack([np.arange(-10.0, 11.0), np.full(21, 5.25)], 1), np.zeros(21))
    T_world_base = np.eye(4)  # heading east: east is up in the crop, north is left
    cells = trajectory_cells([east], T_world_base, stamp_ns=10 * 10**9, past_ns=5 * 10**9, grid=grid)
    rows, cols = np.nonzero(cells)
    # t in [5, 10] s only: world x from -5 to 0 m is 10 px below the centre row up to it; y = 5.25 m is col 21
    assert set(cols.tolist()) == {21}
    assert 31 <= rows.min() <= 32 and 41 <= rows.max() <= 42  # nothing ahead (the future), nothing before 5 s
