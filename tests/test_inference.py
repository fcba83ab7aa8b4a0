"""Online inference: the input the learner sees, newest-frame scheduling, start weights, hot-swap over real zenoh."""

import threading
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
import zenoh

from agent.lanes.config import LaneGraphConfig, LaneMapConfig, LanesSection
from agent.lanes.raster import Grid
from agent.live.config import InferenceConfig
from agent.live.inference import Inference, Job, LiveModel, inference_device, live_model, make_live_model, predict
from agent.live.lane_worker import LocalLanes
from agent.models.dslp import DslpNet, ModelArgs
from agent.perception.bev.input import live_bev
from agent.perception.bev.map import BevCrop
from agent.weights.check import Arrival
from agent.weights.watch import WeightsWatcher
from core.bus import zenoh_config
from core.config import BusConfig
from core.errors import ConfigError, WeightsError
from learner.config import AugmentConfig, LabelConfig
from learner.labels import LabelMaker
from learner.publisher import WeightsPublisher
from learner.weights import WeightsDir
from replay.schema import Sample, saturating_u8, to_unit_u8
from tests.support import private_bus_toml

GRID_PX = 64
CFG = InferenceConfig(grid_px=GRID_PX, lane_map_update_s=0.01)
SMALL = ModelArgs(encoder="1x8,1x8,1x16", decoder="1x8,1x8,1x8", features=8, grid_px=GRID_PX,
                  resolution_m=CFG.resolution_m)


def small_net(seed: int) -> DslpNet:
    torch.manual_seed(seed)
    return DslpNet(SMALL).eval()


def make_inference(model: LiveModel, results: list) -> Inference:
    lanes = LocalLanes(LanesSection(graph=LaneGraphConfig(control_points=50), map=LaneMapConfig(tile_m=6.4)),
                       Grid(GRID_PX, CFG.resolution_m), CFG.lane_map_max_refits)
    return Inference(CFG, lanes, model, results.append, threading.Event())


def job(seq: int) -> Job:
    rng = np.random.default_rng(seq)
    bev = rng.random((9, GRID_PX, GRID_PX)).astype(np.float32)
    return Job(seq, seq * 100_000_000, np.eye(4), bev, time.monotonic())


def offer_to(inference: Inference):
    """The watcher's offer, as agent/live/loop.py wires it."""
    return lambda net, manifest, arrival: inference.offer_weights(live_model(net, manifest), arrival)


def wait_for(cond, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def canvas_sample(rng: np.random.Generator, canvas: int = 512) -> tuple[np.ndarray, np.ndarray, Sample]:
    """Random BEV layers and counts on a stored canvas, and the sample that stores them."""
    channels = rng.random((9, canvas, canvas)).astype(np.float32)
    count = rng.integers(0, 3, (canvas, canvas)).astype(np.float32)
    sample = Sample(robot_id="r1", seq=0, stamp_ns=0, region="0_0", resolution_m=0.2, T_world_sample=np.eye(4),
                    present=to_unit_u8(channels), full=to_unit_u8(channels), present_count=saturating_u8(count),
                    full_count=saturating_u8(count), static_vehicles=np.zeros((canvas, canvas), np.uint8),
                    trajectories=())
    return channels, count, sample


def test_live_input_is_what_the_learner_trains_on() -> None:
    rng = np.random.default_rng(0)
    channels, count, sample = canvas_sample(rng)
    labels = LabelConfig(size_px=256, resolution_m=0.2)
    expected = LabelMaker(labels, AugmentConfig(), train=False).make(sample, rng).bev
    c = np.s_[128:384, 128:384]
    live = live_bev(BevCrop(to_unit_u8(channels[:, c[0], c[1]]), count[c], np.zeros((256, 256), np.uint8)))
    np.testing.assert_array_equal(live, expected)


def test_a_fast_profile_live_crop_is_the_learners_unaugmented_crop() -> None:
    rng = np.random.default_rng(1)
    channels, count, sample = canvas_sample(rng)
    labels = LabelConfig(size_px=128, resolution_m=0.4)
    expected = LabelMaker(labels, AugmentConfig(), train=False).make(sample, rng).bev
    c = np.s_[128:384, 128:384]  # the live crop is taken at 0.2 m/px, twice the net's side
    live = live_bev(BevCrop(to_unit_u8(channels[:, c[0], c[1]]), count[c], np.zeros((256, 256), np.uint8)),
                    factor=2)
    assert live.shape == (9, 128, 128)
    np.testing.assert_allclose(live, expected, atol=1e-6)


def test_the_newest_frame_is_always_inferred_and_overwritten_ones_are_counted() -> None:
    results: list = []
    inference = make_inference(LiveModel(small_net(0), "", None), results)
    for seq in range(6):
        inference.offer(job(seq))
    wait_for(lambda: inference.done + inference.skipped == 6)
    inference.close()
    seqs = [r.job.seq for r in results]
    assert seqs[-1] == 5 and seqs == sorted(set(seqs)) and len(seqs) == 6 - inference.skipped
    r = results[-1]
    assert r.slp.shape == (GRID_PX, GRID_PX) and r.dp.shape == (36, GRID_PX, GRID_PX)
    np.testing.assert_allclose(r.dp.sum(0), 1.0, rtol=1e-5)
    assert r.model_version == "" and inference.live[0]["version"] == "untrained"


def test_a_loop_closure_moves_the_live_lane_map_with_its_node() -> None:
    results: list = []
    inference = make_inference(LiveModel(small_net(0), "", None), results)
    j = job(0)
    inference.offer(Job(j.seq, j.stamp_ns, j.T_world_base, j.bev, j.offered_s, anchor=3, T_world_anchor=np.eye(4)))
    wait_for(lambda: inference.done == 1)
    tiles = inference._lanes._map.maps[0].field.tiles  # one segment: no pose jump
    assert tiles and all(t.anchor == 3 for t in tiles.values())
    shift = np.eye(4)
    shift[0, 3] = 6.4  # the pose graph moved node 3 one tile east
    before = {(i + 1, k) for i, k in tiles}
    inference.reanchor({3: shift, 7: np.eye(4)})  # a node no tile hangs from changes nothing
    far = np.eye(4)
    far[1, 3] = 100.0  # the next frame, far away: its evidence takes none of the moved tiles
    j = job(1)
    inference.offer(Job(j.seq, j.stamp_ns, far, j.bev, j.offered_s))  # the move is applied before this inference
    wait_for(lambda: inference.done == 2)
    inference.close()
    tiles = inference._lanes._map.maps[0].field.tiles  # one segment: no pose jump
    moved = {key for key, t in tiles.items() if t.anchor == 3}
    assert moved == before and all(np.allclose(tiles[k].T_world_anchor, shift) for k in moved)


def test_start_weights_from_a_directory_take_its_newest_version(tmp_path) -> None:
    weights = WeightsDir(tmp_path / "weights")
    weights.save(small_net(1), parent=None, step=1)
    weights.save(small_net(2), parent=1, step=2)
    model = make_live_model(tmp_path / "weights", None)
    assert model.version == "v2" and model.manifest.sha256 == weights.manifest(2).sha256
    assert make_live_model(tmp_path / "weights" / "v000001.safetensors", None).version == "v1"
    assert make_live_model(None, None).version == ""
    with pytest.raises(WeightsError, match="no vNNNNNN.json"):
        make_live_model(tmp_path, None)


def test_the_net_infers_on_the_configured_device(tmp_path) -> None:
    device = inference_device(CFG)
    model = live_model(small_net(1), WeightsDir(tmp_path).save(small_net(1), parent=None, step=1), device)
    slp, dp = predict(model.net, np.random.default_rng(0).random((9, GRID_PX, GRID_PX), dtype=np.float32))
    assert next(model.net.parameters()).device == device and slp.shape == (GRID_PX, GRID_PX)
    assert isinstance(dp, np.ndarray) and np.allclose(dp.sum(axis=0), 1.0, atol=1e-5)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_inference_on_cuda_without_a_gpu_fails_at_start_with_the_fix() -> None:
    with pytest.raises(ConfigError, match=r'device = "cuda", but torch .* no CUDA GPU .* use cpu here'):
        inference_device(InferenceConfig(device="cuda"))


@pytest.mark.timeout(120)
def test_an_announced_version_goes_live_between_inferences_and_a_bad_one_is_refused(tmp_path) -> None:
    endpoint = private_bus_toml().split('"')[1]
    bus = BusConfig(hub_endpoint=endpoint)
    weights = WeightsDir(tmp_path / "weights")
    good = weights.save(small_net(1), parent=None, step=1)
    with zenoh.open(zenoh_config(bus, listen=[endpoint], connect=[])) as learner_s, \
            zenoh.open(zenoh_config(bus, listen=[], connect=[endpoint])) as agent_s:
        publisher = WeightsPublisher(learner_s, weights)
        results: list = []
        inference = make_inference(LiveModel(small_net(0), "", None), results)
        watcher = WeightsWatcher(agent_s, offer_to(inference), current=0, hmac_key=None, timeout_s=5.0)
        publisher.announce(good)
        inference.offer(job(0))
        wait_for(lambda: inference.model.version == "v1")
        inference.offer(job(1))
        wait_for(lambda: any(r.job.seq == 1 for r in results))
        assert results[-1].model_version == "v1"
        # v2's file is changed after its manifest was written: refused, v1 stays
        bad = weights.save(small_net(2), parent=1, step=2)
        path = tmp_path / "weights" / "v000002.safetensors"
        blob = bytearray(path.read_bytes())
        blob[-10] ^= 0xFF
        path.write_bytes(bytes(blob))
        publisher.announce(bad)
        wait_for(lambda: len(watcher.refused) == 1)
        inference.offer(job(2))
        wait_for(lambda: any(r.job.seq == 2 for r in results))
        watcher.close()
        inference.close()
        publisher.close()
    assert "corrupt or was changed" in watcher.refused[0]["error"]
    assert results[-1].model_version == "v1"
    assert [e["version"] for e in inference.live] == ["untrained", "v1"]
    v1 = inference.live[1]
    assert v1["source"] == "bus" and set(v1["phases_s"]) == {"transit", "queued", "fetch", "check", "load", "probe",
                                                             "swap"}
    assert 0 <= v1["announce_to_live_s"] < 30 and v1["first_inference_s"] >= 0
    assert v1["announce_to_live_s"] == pytest.approx(sum(v1["phases_s"].values()), abs=2e-3)


@pytest.mark.timeout(120)
def test_a_local_learner_directory_is_read_directly_and_a_foreign_file_is_fetched(tmp_path) -> None:
    endpoint = private_bus_toml().split('"')[1]
    bus = BusConfig(hub_endpoint=endpoint)
    weights = WeightsDir(tmp_path / "weights")
    v1 = weights.save(small_net(1), parent=None, step=1)
    stale = WeightsDir(tmp_path / "stale")  # another learner's v000001 in a directory the agent also reads
    stale.save(small_net(7), parent=None, step=1)
    with zenoh.open(zenoh_config(bus, listen=[endpoint], connect=[])) as learner_s, \
            zenoh.open(zenoh_config(bus, listen=[], connect=[endpoint])) as agent_s:
        publisher = WeightsPublisher(learner_s, weights)
        inference = make_inference(LiveModel(small_net(0), "", None), [])
        local = WeightsWatcher(agent_s, offer_to(inference), current=0, hmac_key=None, timeout_s=5.0,
                               local_dirs=[tmp_path / "missing", tmp_path / "weights"])
        publisher.announce(v1)
        wait_for(lambda: inference.model.version == "v1")
        local.close()
        other = make_inference(LiveModel(small_net(0), "", None), [])
        foreign = WeightsWatcher(agent_s, offer_to(other), current=0, hmac_key=None, timeout_s=5.0,
                                 local_dirs=[tmp_path / "stale"])
        wait_for(lambda: other.model.version == "v1")  # the cached announcement; the stale file does not match
        foreign.close()
        inference.close()
        other.close()
        publisher.close()
    assert inference.live[1]["source"] == "file" and other.live[1]["source"] == "bus"
    assert other.live[1]["sha256"] == v1.sha256


@pytest.mark.timeout(120)
def test_a_new_version_loads_into_a_spare_net_never_into_the_live_one(tmp_path) -> None:
    endpoint = private_bus_toml().split('"')[1]
    bus = BusConfig(hub_endpoint=endpoint)
    weights = WeightsDir(tmp_path / "weights")
    v1 = weights.save(small_net(1), parent=None, step=1)
    with zenoh.open(zenoh_config(bus, listen=[endpoint], connect=[])) as learner_s, \
            zenoh.open(zenoh_config(bus, listen=[], connect=[endpoint])) as agent_s:
        publisher = WeightsPublisher(learner_s, weights)
        start = LiveModel(small_net(0), "", None)
        inference = make_inference(start, [])
        watcher = WeightsWatcher(agent_s, offer_to(inference), current=0, hmac_key=None, timeout_s=5.0,
                                 local_dirs=[tmp_path / "weights"], model_args=SMALL.to_dict())
        publisher.announce(v1)
        wait_for(lambda: inference.model.version == "v1")
        first = inference.model
        publisher.announce(weights.save(small_net(2), parent=1, step=2))
        wait_for(lambda: inference.model.version == "v2")
        watcher.close()
        inference.close()
        publisher.close()
    # an inference that started on v1 may still run on it: v2 went into another net, v1's weights are untouched
    assert inference.model.net is not first.net and first.net is not start.net
    assert all(torch.equal(first.net.state_dict()[k], t) for k, t in small_net(1).state_dict().items())


def test_weights_for_another_grid_are_refused(tmp_path) -> None:
    weights = WeightsDir(tmp_path / "weights")
    torch.manual_seed(3)
    other = weights.save(DslpNet(replace(SMALL, grid_px=256, resolution_m=0.2)).eval(), parent=None, step=1)
    model = make_live_model(tmp_path / "weights", None)
    with pytest.raises(WeightsError, match="trained on a 256 px, 0.2 m/px grid"):
        make_inference(model, [])
    results: list = []
    inference = make_inference(LiveModel(small_net(0), "", None), results)
    inference.offer_weights(model, Arrival(time.monotonic(), "file", {}))  # refused: the untrained net stays
    inference.offer(job(0))
    wait_for(lambda: inference.done == 1)
    inference.close()
    assert other.version == 1 and results[-1].model_version == "" and len(inference.live) == 1
