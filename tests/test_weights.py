"""Weights versions: atomic safetensors + manifest, and verification that refuses anything altered."""

import hashlib
import json
import re
from dataclasses import replace

import pytest
import torch

from agent.models.dslp import DslpNet, ModelArgs
from agent.weights.check import NETS, verify
from agent.weights.manifest import KINDS, Manifest, sign
from core.errors import WeightsError
from learner.weights import WeightsDir, weights_bytes
from replay.schema import LAYERS

torch.set_num_threads(1)
SMALL = ModelArgs(encoder="1x8,1x8,1x16", decoder="1x8,1x8,1x8", features=8)


def trained_like(args: ModelArgs = SMALL, seed: int = 0) -> DslpNet:
    """A net with non-default parameters and BatchNorm statistics."""
    torch.manual_seed(seed)
    net = DslpNet(args)
    net.train()(torch.randn(2, args.in_channels, 8, 8))  # moves the running statistics
    return net.eval()


def test_round_trip_and_versions(tmp_path) -> None:
    store = WeightsDir(tmp_path / "weights")
    net = trained_like()
    m1 = store.save(net, parent=None, step=100, data_range={"samples": 5}, metrics={"nll_dp": 1.5})
    m2 = store.save(trained_like(seed=1), parent=m1.version, step=200)
    assert (m1.version, m1.parent, m2.version, m2.parent) == (1, None, 2, 1)
    assert store.versions() == [1, 2] and store.latest() == m2
    loaded, manifest = store.load(1)
    assert manifest == m1 and manifest.metrics == {"nll_dp": 1.5} and manifest.model_args == SMALL.to_dict()
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    x = torch.randn(1, 9, 8, 8)
    with torch.inference_mode():
        assert torch.equal(loaded(x).dp, net(x).dp)
    assert not loaded.training
    assert sorted(p.name for p in (tmp_path / "weights").iterdir()) == [
        "v000001.json", "v000001.safetensors", "v000002.json", "v000002.safetensors"
    ]  # no temp files left


def test_default_model_round_trips(tmp_path) -> None:
    store = WeightsDir(tmp_path)
    store.save(DslpNet(), parent=None, step=0)
    loaded, manifest = store.load()
    assert ModelArgs.from_dict(manifest.model_args) == ModelArgs()


def test_corrupt_file_is_refused(tmp_path) -> None:
    store = WeightsDir(tmp_path)
    store.save(trained_like(), parent=None, step=1)
    path = tmp_path / "v000001.safetensors"
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    path.write_bytes(bytes(blob))
    with pytest.raises(WeightsError, match="does not match the manifest"):
        store.load(1)


def test_tampered_bytes_with_a_matching_hash_are_refused(tmp_path) -> None:
    store = WeightsDir(tmp_path)
    manifest = store.save(trained_like(), parent=None, step=1)
    truncated = store.read_bytes(1)[:-16]
    forged = replace(manifest, sha256=hashlib.sha256(truncated).hexdigest(), size_bytes=len(truncated))
    with pytest.raises(WeightsError, match="not a readable safetensors file"):
        verify(truncated, forged)


def test_shapes_must_fit_the_model_args(tmp_path) -> None:
    store = WeightsDir(tmp_path)
    manifest = store.save(trained_like(), parent=None, step=1)
    other = replace(manifest, model_args=replace(SMALL, features=16).to_dict())
    with pytest.raises(WeightsError, match="do not fit their model args"):
        verify(store.read_bytes(1), other)
    with pytest.raises(WeightsError, match="do not build a DSLP net"):
        verify(store.read_bytes(1), replace(manifest, model_args={"encoder": 3, "inputs": list(LAYERS)}))


def test_weights_of_other_input_layers_are_refused_with_both_lists_and_the_fix(tmp_path) -> None:
    store = WeightsDir(tmp_path)
    five = replace(SMALL, in_channels=5, inputs=LAYERS[:5])  # the camera's layers alone
    manifest = store.save(trained_like(five), parent=None, step=1)
    agent = re.escape(str(list(LAYERS)))
    with pytest.raises(WeightsError, match=rf"read the BEV layers \['r', 'eps', 'R', 'G', 'B'\], this agent's BEV has "
                                           rf"{agent}: train or pretrain them on samples of this dslp version"):
        verify(store.read_bytes(1), manifest)
    # weights from before the lidar layers: five channels and no input list
    old = replace(manifest, model_args={k: v for k, v in manifest.model_args.items() if k != "inputs"})
    with pytest.raises(WeightsError, match=rf"name no input layers \(5 channels: r, eps, R, G, B, from before the "
                                           rf"lidar layers\), this agent's BEV has {agent}: train or pretrain"):
        verify(store.read_bytes(1), old)


def test_non_finite_weights_fail_the_probe(tmp_path) -> None:
    net = trained_like()
    with torch.no_grad():
        net.slp_head.bias.fill_(float("nan"))
    store = WeightsDir(tmp_path)
    store.save(net, parent=None, step=1)
    with pytest.raises(WeightsError, match="non-finite"):
        store.load(1)


def test_hmac_signature(tmp_path) -> None:
    key = b"fleet secret"
    signed = WeightsDir(tmp_path / "a", hmac_key=key)
    manifest = signed.save(trained_like(), parent=None, step=1, metrics={"nll_dp": 2.0})
    assert manifest.signature == sign(manifest, key)
    signed.load(1)
    blob = signed.read_bytes(1)
    with pytest.raises(WeightsError, match="HMAC"):
        verify(blob, replace(manifest, metrics={"nll_dp": 0.1}), hmac_key=key)  # edited manifest
    with pytest.raises(WeightsError, match="HMAC"):
        verify(blob, manifest, hmac_key=b"other key")
    plain = WeightsDir(tmp_path / "b")
    unsigned = plain.save(trained_like(), parent=None, step=1)
    with pytest.raises(WeightsError, match="HMAC"):
        verify(plain.read_bytes(1), unsigned, hmac_key=key)
    assert weights_bytes(trained_like()) == plain.read_bytes(1)  # the bytes are deterministic


def test_malformed_manifest_and_empty_dir(tmp_path) -> None:
    store = WeightsDir(tmp_path)
    with pytest.raises(WeightsError, match="no weights"):
        store.load()
    store.save(trained_like(), parent=None, step=1)
    data = json.loads((tmp_path / "v000001.json").read_text())
    (tmp_path / "v000001.json").write_text(json.dumps({**data, "extra": 1}))
    with pytest.raises(WeightsError, match="manifest is not valid"):
        store.load(1)
    (tmp_path / "v000001.json").write_text("{")
    with pytest.raises(WeightsError, match="manifest is not valid"):
        store.latest()
    assert Manifest.from_json(json.dumps(data)).version == 1


def test_every_version_line_has_a_network() -> None:
    assert set(NETS) == set(KINDS)
