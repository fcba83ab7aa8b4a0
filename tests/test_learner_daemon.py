"""The learner daemon end to end: a real replay from a short sim drive, real zenoh, real weights files."""

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from core.bus import zenoh_config
from core.config import BusConfig
from core.errors import WeightsError
from learner.config import LearnerConfig, LearnerSettings
from learner.daemon import LearnerDaemon
from learner.weights import WeightsDir
from replay.config import ReplayConfig
from replay.schema import MODEL_ANNOUNCE
from replay.store import ReplayWriter
from tests.replay_support import ROOT
from tests.support import free_port, private_bus_toml

LEARNER = [sys.executable, "-m", "learner.cli"]
SMALL = """
[learner]
min_train_samples = 4
publish = "always"  # 2 steps on a handful of samples need not beat the live weights: these tests are about files
val_max_samples = 4
loader_workers = {workers}

[learner.optim]
batch_size = 2
"""


def _config(tmp_path, workers: int = 1) -> tuple:
    bus = private_bus_toml()
    path = tmp_path / "learner.toml"
    path.write_text(SMALL.format(workers=workers) + "\n" + bus)
    return path, bus.split('"')[1]


@pytest.mark.timeout(600)
def test_a_round_publishes_and_the_next_round_continues_from_it(learner_store, tmp_path) -> None:
    config, endpoint = _config(tmp_path)
    conf = zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])
    with zenoh.open(conf) as session:  # the test is the hub; the learner connects to it
        announcements = session.declare_subscriber(MODEL_ANNOUNCE)
        out = tmp_path / "learner"
        cmd = [*LEARNER, "--replay", str(learner_store), "--config", str(config), "--out", str(out),
               "--steps", "2", "--exit"]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
        assert proc.returncode == 0, proc.stderr[-3000:]
        deadline = time.monotonic() + 10
        while (smp := announcements.try_recv()) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert smp is not None, "no announcement on dslp/model/announce"
        announced = json.loads(smp.payload.to_string())
    weights = WeightsDir(out / "weights")
    first = weights.manifest(1)
    assert announced["version"] == 1 and announced["sha256"] == first.sha256 and first.parent is None
    assert first.step == 2 and {"loss", "nll_slp", "nll_dp", "dir_acc"} <= first.metrics.keys()
    weights.load(1)  # verifies hash, shapes, strict load, probe
    # a second run resumes from v1 (weights, step and optimiser state) and publishes v2 with parent 1
    cmd = [*LEARNER, "--replay", str(learner_store), "--config", str(config), "--out", str(out),
           "--steps", "2", "--exit", "--no-bus"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = weights.manifest(2)
    assert second.parent == 1 and second.step == 4
    rounds = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["published"] for r in rounds] == [1, 2] and rounds[1]["live_val"]["loss"] > 0
    # a tampered weights file is refused with a clear error, the manifest's version stays unloadable
    tampered = tmp_path / "tampered"
    shutil.copytree(out / "weights", tampered)
    blob = bytearray((tampered / "v000002.safetensors").read_bytes())
    blob[-10] ^= 0xFF
    (tampered / "v000002.safetensors").write_bytes(bytes(blob))
    with pytest.raises(WeightsError, match="corrupt or was changed"):
        WeightsDir(tampered).load(2)


@pytest.mark.timeout(600)
def test_two_cpu_ranks_train_with_ddp(learner_store, tmp_path) -> None:
    config, _ = _config(tmp_path, workers=0)
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
           str(free_port()), "-m", "learner.cli", "--replay", str(learner_store), "--config", str(config),
           "--out", str(out), "--steps", "2", "--exit", "--no-bus"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    manifest = WeightsDir(out / "weights").manifest(1)
    assert manifest.step == 2 and WeightsDir(out / "weights").versions() == [1]
    # both ranks end the round on the weights rank 0 published, BatchNorm statistics included
    digests = dict(re.findall(r"rank (\d) of 2: weights sha256 (\w+)", proc.stderr))
    assert digests == {"0": manifest.sha256, "1": manifest.sha256}, proc.stderr[-3000:]


def test_a_store_with_too_few_training_samples_waits_instead_of_ending_the_daemon(tmp_path) -> None:
    # robot r1's place at the origin is held out for validation and the one 1 km away trains (learner/split.py):
    # 9 new samples, but 1 to train on, under min_train_samples = 4 (the agent's learner child used to exit on this)
    ReplayWriter(tmp_path / "replay", ReplayConfig()).close()  # an empty store, as a fresh replay daemon has it
    cfg = LearnerConfig(min_train_samples=4, retrain_every_samples=1, poll_s=0.05)
    (tmp_path / "out").mkdir()
    daemon = LearnerDaemon(LearnerSettings(learner=cfg), tmp_path / "replay", tmp_path / "out", announce=False)
    write = ("from replay.store import Encoded, ReplayWriter; from replay.config import ReplayConfig; "
             "from tests.replay_support import make_sample; import sys, dataclasses, numpy as np; "
             "far = np.eye(4); far[0, 3] = 1000.0; w = ReplayWriter(sys.argv[1], ReplayConfig()); "
             "w.append([Encoded.of(dataclasses.replace(make_sample(seq=i), region='0_0' if i else '10_0', "
             "T_world_sample=np.eye(4) if i else far)) for i in range(9)]); w.close()")
    subprocess.run([sys.executable, "-c", write, str(tmp_path / "replay")], cwd=ROOT, check=True)  # another process
    stop = threading.Event()
    threading.Timer(1.0, stop.set).start()
    daemon.serve(stop)  # returns at the stop, having trained nothing
    daemon.close()
    assert daemon.weights.versions() == []


def test_a_fresh_learner_takes_a_short_first_round_then_full_ones(learner_store, tmp_path) -> None:
    cfg = LearnerConfig(min_train_samples=4, first_round_steps=1, steps_per_round=2, val_max_samples=2,
                        loader_workers=0, publish="always", gate_graph_samples=0, optim={"batch_size": 2})
    daemon = LearnerDaemon(LearnerSettings(learner=cfg), learner_store, tmp_path, announce=False)
    try:
        first, second = daemon.round(), daemon.round()
    finally:
        daemon.close()
    assert (first.steps, second.steps) == (1, 2)
    assert first.published.version == 1 and first.published.step == 1
    assert (second.published.version, second.published.step) == (2, 3)
