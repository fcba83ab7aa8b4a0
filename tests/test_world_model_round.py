"""The world model in the learner's rounds (learner/world_model/round.py): it trains on pairs from a real
LMDB store, saves its own wm-v line beside the DSLP one, and DSLP batches come from its completions."""

import numpy as np
import pytest
import torch

from agent.lanes.raster import Grid
from agent.models.world_model.net import WorldModelArgs, WorldModelNet
from core.errors import ConfigError, WeightsError
from learner.config import LabelConfig, LearnerConfig, OptimConfig, WorldModelTrainConfig
from learner.dataset import validation_examples
from learner.weights import WeightsDir
from learner.world_model.round import WorldModelRounds
from learner.world_model.synthetic import synthetic_sample
from replay.config import ReplayConfig
from replay.store import Encoded, ReplayReader, ReplayWriter

torch.set_num_threads(1)
GRID = Grid(size_px=128, resolution_m=0.4)  # the fast profile: the world model works at 32 px of 1.6 m


def store(tmp_path):
    rng = np.random.default_rng(0)
    writer = ReplayWriter(tmp_path / "replay", ReplayConfig(initial_map_mib=16, min_free_disk_mib=0))
    writer.append([Encoded.of(synthetic_sample(rng, GRID, seq=i)) for i in range(4)])
    writer.close()
    return tmp_path / "replay", [("synthetic", i) for i in range(4)]


def test_a_round_trains_saves_and_completes(tmp_path) -> None:
    path, keys = store(tmp_path)
    cfg = LearnerConfig(labels=LabelConfig(size_px=128, resolution_m=0.4), optim=OptimConfig(batch_size=2),
                        world_model=WorldModelTrainConfig(enabled=True, batch_size=2, tries=2, warmup_steps=0))
    rounds = WorldModelRounds(cfg, path, tmp_path / "weights")
    assert rounds.learner.model.args.scale == 4  # 1.6 m cells on the 0.4 m crop
    m1 = rounds.train(keys, steps=2, seed=0)
    assert (m1.kind, m1.version, m1.step) == ("world_model", 1, 2) and rounds.learner.global_step == 2
    assert WeightsDir(tmp_path / "weights").versions() == []  # the DSLP line is untouched
    batch = next(rounds.dslp_batches(keys, seed=0))
    assert batch.bev.shape == (2, 9, 128, 128)
    assert torch.equal(batch.drivable, batch.bev[:, 0] > 0)  # D = {r_hat > 0} (docs/method.md §6)
    reader = ReplayReader(path)
    val = rounds.validation_examples(reader, keys)  # the gate sees x_hat, as DSLP trains on it
    assert len(val) == 4 and all(np.array_equal(e.drivable, e.bev[0] > 0) for e in val)
    assert all(np.array_equal(e.bev, f.bev) for e, f in zip(val, rounds.validation_examples(reader, keys), strict=True))
    plain = validation_examples(reader, keys, cfg)
    reader.close()
    assert not all(np.array_equal(e.bev, f.bev) for e, f in zip(val, plain, strict=True))  # completions, not x
    again = WorldModelRounds(cfg, path, tmp_path / "weights")  # a restarted learner resumes the line
    assert again.live.version == 1 and again.learner.global_step == 2
    assert again.train(keys, steps=1, seed=1).parent == 1


def test_a_line_for_another_grid_is_not_resumed(tmp_path) -> None:
    path, _ = store(tmp_path)
    WeightsDir(tmp_path / "weights", kind="world_model").save(WorldModelNet(WorldModelArgs()), parent=None, step=5)
    cfg = LearnerConfig(labels=LabelConfig(size_px=128, resolution_m=0.4),
                        world_model=WorldModelTrainConfig(enabled=True))
    with pytest.raises(WeightsError, match="wm-v1 cannot resume on this grid: the world model reduces by 8, i.e. 3.2"):
        WorldModelRounds(cfg, path, tmp_path / "weights")  # scale-8 weights (0.2 m crops) on the fast profile
    with pytest.raises(ConfigError, match="1.6 m cells"):
        WorldModelRounds(LearnerConfig(labels=LabelConfig(size_px=128, resolution_m=0.3)), path, tmp_path / "w2")
