"""The world model's own version line on the bus: a learner's rounds announce each wm-v version on
`dslp/world_model/announce`, and a running agent's watcher hot-swaps it into the completion stage, listed in
its own `versions_live`, while the DSLP line's watcher sees nothing of it."""

import time

import pytest
import torch
import zenoh

from agent.lanes.raster import Grid
from agent.live.completion import CompletedInput, load_world_model
from agent.weights.watch import WeightsWatcher
from core.bus import zenoh_config
from core.config import BusConfig
from learner.config import LabelConfig, LearnerConfig, OptimConfig, WorldModelTrainConfig
from learner.world_model.round import WorldModelRounds
from tests.support import private_bus_toml
from tests.test_world_model_round import store

torch.set_num_threads(1)
CFG = LearnerConfig(labels=LabelConfig(size_px=128, resolution_m=0.4), optim=OptimConfig(batch_size=2),
                    world_model=WorldModelTrainConfig(enabled=True, batch_size=2, tries=2, warmup_steps=0))


def wait_for(cond, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


@pytest.mark.timeout(180)
def test_a_world_model_round_is_announced_and_hot_swapped_into_the_agent(tmp_path) -> None:
    path, keys = store(tmp_path)
    weights = tmp_path / "weights"
    WorldModelRounds(CFG, path, weights).train(keys, steps=1, seed=0)  # wm-v1, offline
    live = CompletedInput(*load_world_model(weights), tries=2, grid=Grid(size_px=128, resolution_m=0.4))
    endpoint = private_bus_toml().split('"')[1]
    bus = BusConfig(hub_endpoint=endpoint)
    dslp_offers: list = []
    with zenoh.open(zenoh_config(bus, listen=[endpoint], connect=[])) as learner_s, \
            zenoh.open(zenoh_config(bus, listen=[], connect=[endpoint])) as agent_s:
        watcher = WeightsWatcher(agent_s, live.offer, current=1, hmac_key=None, timeout_s=5.0,
                                 local_dirs=[weights], kind="world_model")
        dslp = WeightsWatcher(agent_s, lambda *a: dslp_offers.append(a), current=0, hmac_key=None, timeout_s=5.0,
                              local_dirs=[weights])
        rounds = WorldModelRounds(CFG, path, weights, session=learner_s)  # resumes wm-v1 and re-announces it
        m2 = rounds.train(keys, steps=1, seed=1)
        wait_for(lambda: live.version == "wm-v2")
        rounds.close()
        watcher.close()
        dslp.close()
    assert m2.version == 2 and live.manifest.sha256 == m2.sha256
    assert [e["version"] for e in live.versions_live] == ["wm-v1", "wm-v2"]
    assert live.versions_live[1]["source"] == "file" and not watcher.refused
    assert dslp_offers == [] and not dslp.refused
