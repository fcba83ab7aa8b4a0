"""Weights announcements parsed strictly, signature first, one lineage; a probe that refuses degenerate weights;
a watcher that outlives every bad announcement."""

import hashlib
import json
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
import zenoh
from test_inference import SMALL, offer_to, small_net
from test_weights_manifest import a_manifest
from zenoh.ext import CacheConfig, declare_advanced_publisher

from agent.models.dslp import network_input
from agent.weights.check import compare_with_live, probe, verify
from agent.weights.manifest import MODEL_ANNOUNCE, Manifest, sign
from agent.weights.watch import WeightsWatcher
from core.bus import zenoh_config
from core.config import BusConfig
from core.errors import WeightsError
from learner.publisher import WeightsPublisher
from learner.weights import WeightsDir, weights_bytes
from tests.support import private_bus_toml

pytestmark = pytest.mark.timeout(120)
torch.set_num_threads(1)
KEY = b"secret"


@pytest.mark.parametrize(("field", "value"), [
    ("version", None), ("version", "3"), ("version", True), ("version", 0), ("version", 2.0),
    ("parent", "2"), ("parent", 3), ("sha256", 5), ("sha256", "AB" * 32), ("size_bytes", -1), ("size_bytes", "10"),
    ("model_args", []), ("step", False), ("created_unix_s", "now"), ("created_unix_s", float("nan")),
    ("data_range", {"samples": "7"}), ("metrics", {"nll": "low"}), ("signature", None), ("format", "1"),
    ("kind", 3),
])
def test_an_ill_typed_field_is_a_weights_error(field, value) -> None:
    data = json.loads(a_manifest().to_json()) | {field: value}
    with pytest.raises(WeightsError, match="not valid"):
        Manifest.from_json(json.dumps(data))


def test_a_missing_field_or_a_non_object_is_refused() -> None:
    data = json.loads(a_manifest().to_json())
    del data["sha256"]
    for text in (json.dumps(data), "[1, 2]", "null", '"v1"'):
        with pytest.raises(WeightsError, match="not valid"):
            Manifest.from_json(text)


def test_the_signature_is_checked_before_any_field_is_trusted() -> None:
    m = a_manifest()
    signed = replace(m, signature=sign(m, KEY))
    assert Manifest.from_json(signed.to_json(), KEY) == signed
    forged = json.loads(signed.to_json()) | {"version": None}  # ill-typed and unsigned: the signature speaks first
    with pytest.raises(WeightsError, match="HMAC"):
        Manifest.from_json(json.dumps(forged), KEY)
    with pytest.raises(WeightsError, match="HMAC"):
        Manifest.from_json(a_manifest(version=99).to_json(), KEY)


def _degenerate(kind: str):
    net = small_net(1)
    with torch.no_grad():
        if kind == "zeros":
            for p in net.parameters():
                p.zero_()
        else:
            next(iter(net.parameters())).fill_(1e30)
    return net


@pytest.mark.parametrize("kind", ["zeros", "huge"])
def test_the_probe_refuses_degenerate_weights(tmp_path, kind) -> None:
    weights = WeightsDir(tmp_path)
    weights.save(_degenerate(kind), parent=None, step=1)
    with pytest.raises(WeightsError, match="degenerate" if kind == "zeros" else "reaches 1e"):
        weights.load(1)  # hash, shapes and strict load pass: only the probe sees them


def test_the_probe_runs_on_real_crops_and_passes_a_sound_net() -> None:
    net = small_net(1)
    m = a_manifest(kind="dslp", version=1, parent=None, model_args=SMALL.to_dict())
    crop = np.random.default_rng(0).random((9, 64, 64)).astype(np.float32)
    probe(net, m, [crop])
    probe(net, m)
    with pytest.raises(WeightsError, match="degenerate"):
        probe(_degenerate("zeros"), m, [crop])


def test_a_version_far_from_the_live_models_field_is_refused() -> None:
    def net(slp_bias: float):
        n = small_net(1)
        with torch.no_grad():
            n.slp_head.bias.add_(slp_bias)
        return n

    crop = np.random.default_rng(0).random((9, 64, 64)).astype(np.float32)
    with torch.inference_mode():  # a live model that sees road nearly everywhere
        live_slp = torch.sigmoid(net(8.0)(network_input(torch.from_numpy(crop)[None])).slp)[0, 0].numpy()
    m = a_manifest(kind="dslp", version=2, parent=1, model_args=SMALL.to_dict())
    compare_with_live(net(7.5), m, (crop, live_slp))  # a round's worth of change
    compare_with_live(net(-30.0), m, None)  # nothing trained is live: nothing to compare with
    with pytest.raises(WeightsError, match="differs from the live model's"):
        compare_with_live(net(-30.0), m, (crop, live_slp))  # road nowhere: no round of continual training


def test_the_watcher_outlives_bad_announcements_and_keeps_one_lineage(tmp_path) -> None:
    endpoint = private_bus_toml().split('"')[1]
    bus = BusConfig(hub_endpoint=endpoint)
    weights = WeightsDir(tmp_path / "weights")
    v1 = weights.save(small_net(1), parent=None, step=1)
    with zenoh.open(zenoh_config(bus, listen=[endpoint], connect=[])) as learner_s, \
            zenoh.open(zenoh_config(bus, listen=[], connect=[endpoint])) as agent_s:
        publisher = WeightsPublisher(learner_s, weights)
        live: list = []
        inference_like = type("Sink", (), {"offer_weights": lambda self, model, arrival: live.append(model)})()
        watcher = WeightsWatcher(agent_s, offer_to(inference_like), current=0, hmac_key=None, timeout_s=5.0,
                                 crops=lambda: [np.random.default_rng(1).random((9, 64, 64)).astype(np.float32)])
        rogue = declare_advanced_publisher(learner_s, MODEL_ANNOUNCE, cache=CacheConfig(max_samples=1))
        bad = [json.loads(v1.to_json()) | {"version": None}, json.loads(v1.to_json()) | {"metrics": [1]},
               json.loads(v1.to_json()) | {"model_args": {"encoder": 3}}, [1], "{",
               # weights from before the lidar layers: no input list
               json.loads(v1.to_json()) | {"model_args": {k: v for k, v in v1.model_args.items() if k != "inputs"}}]
        for item in bad:
            rogue.put(item if isinstance(item, str) else json.dumps(item))
            n = len(watcher.refused)
            deadline = time.monotonic() + 10
            while len(watcher.refused) == n and time.monotonic() < deadline:
                time.sleep(0.02)
        assert len(watcher.refused) == len(bad) and watcher._thread.is_alive()
        publisher.announce(v1)
        _wait(lambda: len(live) == 1)
        v2_fork = weights.save(small_net(2), parent=None, step=2)  # a fresh start: another lineage
        publisher.announce(v2_fork)
        _wait(lambda: any("lineage" in r["error"] for r in watcher.refused))
        v3 = weights.save(small_net(3), parent=1, step=3)
        publisher.announce(v3)
        _wait(lambda: len(live) == 2)
        watcher.close()
        rogue.undeclare()
        publisher.close()
    assert [m.version for m in live] == ["v1", "v3"]


def _wait(cond, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_a_signed_version_verifies_end_to_end() -> None:
    net = small_net(1)
    blob = weights_bytes(net)
    m = a_manifest(kind="dslp", version=1, parent=None, model_args=SMALL.to_dict(), size_bytes=len(blob),
                   sha256=hashlib.sha256(blob).hexdigest())
    signed = replace(m, signature=sign(m, KEY))
    assert isinstance(verify(blob, Manifest.from_json(signed.to_json(), KEY), hmac_key=KEY), type(net))
