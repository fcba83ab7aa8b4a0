"""The packaged prior: found, verified (a corrupt one refused), chosen by `--weights`, and a learner's first version."""

import hashlib
import logging
import time

import pytest
import torch
from typer.testing import CliRunner

import agent.weights.prior as prior
from agent.cli import app
from agent.learner_link import learner_command
from agent.live.inference import make_live_model
from agent.models.dslp import DslpNet, ModelArgs
from agent.weights.manifest import Manifest
from agent.weights.prior import load_prior, packaged_prior, weights_choice
from core.errors import WeightsError
from learner.init import start_from
from learner.weights import WeightsDir, write_atomic
from tools.pretrain.ship import WEIGHTS_NAME, half_bytes


def _write_prior(folder, model: DslpNet) -> None:
    """A prior as tools/pretrain ships one: fp16 safetensors and its version-1 manifest."""
    blob = half_bytes(model)
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(folder / WEIGHTS_NAME, blob)
    manifest = Manifest(version=1, parent=None, sha256=hashlib.sha256(blob).hexdigest(), size_bytes=len(blob),
                        model_args=model.args.to_dict(), step=300, created_unix_s=time.time(),
                        metrics={"heldout_score": 0.25})
    (folder / "dslp.json").write_text(manifest.to_json())


@pytest.fixture
def packaged(tmp_path, monkeypatch):
    """A prior in a temporary package folder, which the loader takes for the packaged one."""
    torch.manual_seed(1)
    model = DslpNet(ModelArgs(grid_px=128, resolution_m=0.4))
    folder = tmp_path / "prior"
    _write_prior(folder, model)
    monkeypatch.setattr(prior, "packaged_prior_dir", lambda: folder)
    return folder, model


@pytest.fixture
def none_packaged(tmp_path, monkeypatch):
    monkeypatch.setattr(prior, "packaged_prior_dir", lambda: tmp_path / "absent")


def test_the_packaged_prior_loads_verified_in_float32(packaged):
    folder, model = packaged
    net, manifest = load_prior()
    assert manifest.version == 1 and manifest.metrics["heldout_score"] == 0.25
    assert net.args == model.args  # the model args, whatever layers they name, come back unchanged
    weight = dict(net.named_parameters())["slp_head.weight"]
    assert weight.dtype == torch.float32
    assert torch.allclose(weight, dict(model.named_parameters())["slp_head.weight"], atol=1e-3)


def test_a_corrupt_packaged_prior_is_refused_with_the_fix(packaged):
    folder, _ = packaged
    blob = bytearray((folder / WEIGHTS_NAME).read_bytes())
    blob[-10] ^= 0xFF
    (folder / WEIGHTS_NAME).write_bytes(bytes(blob))
    with pytest.raises(WeightsError, match="packaged prior .* is refused .*sha256.*reinstall dslp"):
        load_prior()


def test_weights_choice_prior_untrained_or_path(packaged, tmp_path):
    folder, _ = packaged
    assert weights_choice(None) == folder / "dslp.json"  # the default when a prior is packaged
    assert weights_choice("prior") == folder / "dslp.json"
    assert weights_choice("untrained") is None
    assert weights_choice(str(tmp_path / "w")) == tmp_path / "w"


def test_without_a_packaged_prior_the_default_is_untrained_and_said_once(none_packaged, caplog):
    assert packaged_prior() is None
    with caplog.at_level(logging.INFO, logger="agent.weights.prior"):
        assert weights_choice(None) is None
    assert sum("no prior is packaged" in r.message for r in caplog.records) == 1
    with pytest.raises(WeightsError, match="--weights prior: no prior is packaged"):
        weights_choice("prior")


def test_agent_run_weights_prior_without_one_exits_with_the_fix(none_packaged):
    result = CliRunner().invoke(app, ["run", "--weights", "prior", "--no-learner", "--duration", "1s"])
    assert result.exit_code == 1
    assert "no prior is packaged" in result.output


def test_the_agent_starts_on_the_prior_even_with_a_weights_key(packaged):
    folder, _ = packaged
    model = make_live_model(weights_choice("prior"), hmac_key=b"k")  # package data is never signed
    assert model.version == "v1" and model.manifest.step == 300


def test_a_new_learner_starts_from_the_prior_as_its_first_version(packaged, tmp_path):
    weights = WeightsDir(tmp_path / "learner" / "weights")
    first = start_from("prior", weights)
    assert first.version == 1 and first.parent is None and first.step == 300
    net, _ = weights.load(1)
    want, _ = load_prior()
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), want.state_dict().values(), strict=True))
    assert start_from("prior", weights) is None  # a learner that has versions resumes from them
    assert weights.versions() == [1]


def test_a_new_learner_starts_from_a_weights_directory(tmp_path):
    source = WeightsDir(tmp_path / "a")
    source.save(DslpNet(ModelArgs(grid_px=128, resolution_m=0.4)), parent=None, step=7)
    first = start_from(str(source.path), WeightsDir(tmp_path / "b"))
    assert first.step == 7 and WeightsDir(tmp_path / "b").manifest(1).model_args == source.manifest(1).model_args


def test_the_learner_child_gets_the_agents_start_weights(tmp_path):
    cmd = learner_command(tmp_path / "replay", tmp_path / "learner", None, (), init=tmp_path / "prior.json")
    assert cmd[cmd.index("--init") + 1] == str(tmp_path / "prior.json")
    assert "--init" not in learner_command(tmp_path / "replay", tmp_path / "learner", None)
