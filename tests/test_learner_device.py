"""The learner's device paths on the CPU: autocast and loss scaling, per-device config, rank shards, the CUDA check."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from agent.models.device import torch_device
from agent.models.dslp import DslpNet
from core.errors import ConfigError
from learner.config import LearnerConfig
from learner.distributed import Ranks
from learner.gate import validate
from learner.train import Learner
from tests.replay_support import ROOT
from tests.test_train import SMALL, SyntheticExample, batches

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_autocast_steps_keep_fp32_weights_and_a_finite_loss(precision) -> None:
    torch.manual_seed(0)
    learner = Learner(LearnerConfig(precision=precision), batches(), model=DslpNet(SMALL))
    before = [p.detach().clone() for p in learner.model.parameters()]
    stats = learner.run(12)
    # fp16: the scaler skips the first steps, whose scaled gradients overflow, until its scale fits
    assert all(np.isfinite(s.loss) for s in stats) and np.isfinite(stats[-1].grad_norm)
    assert stats[-1].loss < stats[0].loss
    assert all(p.dtype == torch.float32 for p in learner.model.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.model.parameters(), strict=True))


def test_a_gpu_takes_the_cuda_table_and_the_cpu_keeps_its_own() -> None:
    cfg = LearnerConfig.model_validate({"loader_workers": 0, "cuda": {"batch_size": 48, "loader_workers": 6}})
    gpu = cfg.on_device("cuda")
    assert (gpu.optim.batch_size, gpu.loader_workers, gpu.torch_threads) == (48, 6, 2)
    assert (gpu.precision, gpu.pin_memory) == ("bf16", True)
    assert gpu.optim.lr == cfg.optim.lr and gpu.labels == cfg.labels  # only the device's keys change
    assert cfg.on_device("cpu") is cfg and (cfg.precision, cfg.pin_memory) == ("fp32", False)


def test_validation_runs_where_the_net_is() -> None:
    rng = np.random.default_rng(0)
    examples = [SyntheticExample(rng, 10), SyntheticExample(rng, 20)]
    metrics = validate(DslpNet(SMALL).to(memory_format=torch.channels_last), examples, LearnerConfig())
    assert metrics["val_samples"] == 2 and np.isfinite(metrics["loss"])


def test_rank_shards_are_disjoint_complete_and_stable() -> None:
    keys = [(robot, seq) for robot in ("r1", "r2") for seq in range(50)]
    shards = [Ranks(rank, 2).shard(keys) for rank in range(2)]
    assert not set(shards[0]) & set(shards[1]) and sorted(shards[0] + shards[1]) == sorted(keys)
    assert all(len(s) >= 40 for s in shards)  # each robot's samples spread over both ranks
    # a rank that listed the store later, with more samples, keeps every key it had
    assert set(shards[1]) <= set(Ranks(1, 2).shard([*keys, ("r1", 50), ("r3", 0)]))
    assert Ranks().shard(keys) == keys
    # a rank none of whose keys is its own samples them all rather than stall its peers on an empty stream
    owner = 0 if Ranks(0, 2).shard([("r1", 0)]) else 1
    assert Ranks(1 - owner, 2).shards([], [("r1", 0)]) == ([], [("r1", 0)])


def test_an_unknown_device_is_refused() -> None:
    with pytest.raises(ConfigError, match="one of cpu, cuda"):
        torch_device("tpu", asked="--device tpu")
    assert torch_device("cpu", asked="--device cpu") == torch.device("cpu")


@NO_CUDA
def test_learner_on_cuda_without_a_gpu_exits_at_start_with_the_fix(tmp_path) -> None:
    cmd = [sys.executable, "-m", "learner.cli", "--replay", str(tmp_path / "replay"), "--out", str(tmp_path / "out"),
           "--device", "cuda", "--steps", "1", "--exit", "--no-bus"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 2, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("dslp-learner: config error: --device cuda, but torch") and "use cpu here" in last
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()
