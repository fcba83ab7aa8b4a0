"""Checking a weights version before it goes live: hash, signature, shapes, strict load, probe.

The probe refuses weights that load and make no sense: a parameter that is not finite or of a magnitude
no training reaches (a layer of 1e30), and outputs on real crops of the live map (random crops before the
map has any) that are not finite, out of range, or degenerate (the same everywhere: all-zero weights).
A DSLP version is then compared with the live trained model on the newest crop: a field that moved more
than any round of continual training moves it is refused (`compare_with_live`).

The agent verifies every version it is offered here and `learner/weights.py` builds on the same
`verify`, so the two sides can never disagree (docs/architecture.md, "Weights"). The manifest
record, its hash and signature live in agent/weights/manifest.py, which imports no torch; this
module adds the networks of each version line (`NETS`, keyed like the manifest's `KINDS`).
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from torch import nn

from agent.models.dslp import DslpNet, ModelArgs, network_input
from agent.models.world_model.net import WorldModelArgs, WorldModelNet, complete_batch
from agent.weights.manifest import KINDS, Manifest, check_bytes
from core.errors import WeightsError
from replay.schema import LAYERS

log = logging.getLogger(__name__)


MAX_PARAMETER = 1e4  # |parameter| above this is no trained network's: refused
MAX_LOGIT = 1e4  # |output logit| above this saturates every probability: refused
_FLAT = 1e-6  # output std over the crop below this: the network ignores its input (degenerate)
_PROBE_SEED = 0  # the random crops probed before the live map has any
MAX_SLP_CHANGE = 0.5  # mean |SLP - live SLP| on the newest crop above this: no round of continual training, refused


def _build_dslp(args: dict[str, Any]) -> DslpNet:
    fix = (f"this agent's BEV has {list(LAYERS)}: train or pretrain them on samples of this dslp version "
           "(docs/method.md §2)")
    if "inputs" not in args:
        raise WeightsError(f"these DSLP weights name no input layers ({args.get('in_channels')} channels: r, eps, "
                           f"R, G, B, from before the lidar layers), {fix}")
    model_args = ModelArgs.from_dict(args)
    if model_args.inputs != LAYERS:
        raise WeightsError(f"these DSLP weights read the BEV layers {list(model_args.inputs)}, {fix}")
    return DslpNet(model_args)


def _probe_dslp(model: DslpNet, crops: list[np.ndarray]) -> str | None:
    side = model.args.multiple_px * max(1, 64 // model.args.multiple_px)
    bev = (torch.from_numpy(np.stack(crops[-1:])).float() if crops  # the newest: a probe costs one inference
           else torch.rand(2, len(LAYERS), side, side, generator=torch.Generator().manual_seed(_PROBE_SEED)))
    out = model(network_input(bev))
    for name, logits in (("SLP", out.slp), ("DP", out.dp)):
        if not torch.isfinite(logits).all():
            return f"{name} outputs are non-finite"
        if logits.abs().max() > MAX_LOGIT:
            return f"{name} logits reach {float(logits.abs().max()):.3g}, over {MAX_LOGIT:g}"
    if float(out.slp.flatten(1).std(dim=1).max()) < _FLAT and float(out.dp.flatten(2).std(dim=2).max()) < _FLAT:
        return "outputs are the same in every cell: degenerate weights"
    return None


def _build_world_model(args: dict[str, Any]) -> WorldModelNet:
    if args.get("map_channels") != len(LAYERS):
        raise WeightsError(f"this world model models {args.get('map_channels')} BEV layers, this agent's BEV has "
                           f"{len(LAYERS)} ({list(LAYERS)}): train it on samples of this dslp version")
    return WorldModelNet(WorldModelArgs.from_dict(args))


def _probe_world_model(model: WorldModelNet, _crops: list[np.ndarray]) -> str | None:
    side = model.args.multiple_px
    cells = torch.zeros(1, side, side, dtype=torch.bool)
    x_hat, _, _ = complete_batch(model, torch.full((1, model.args.map_channels, side, side), 0.5), cells, cells,
                                 tries=1)
    return None if bool(torch.isfinite(x_hat).all()) else "completions are not finite"


@dataclass(frozen=True, slots=True)
class Net:
    """The network of one version line: its type and how to build and probe one."""

    net: type[nn.Module]
    build: Callable[[dict[str, Any]], nn.Module]
    probe: Callable[[Any, list[np.ndarray]], str | None]  # what is wrong with a probe inference on crops, or None
    live_layout: torch.memory_format  # how the agent lays the live network out (a strict load keeps a spare's)


NETS = {  # the keys of the manifest's KINDS
    "dslp": Net(DslpNet, _build_dslp, _probe_dslp, torch.channels_last),  # agent/live/inference.py `live_model`
    "world_model": Net(WorldModelNet, _build_world_model, _probe_world_model, torch.contiguous_format),
}


@dataclass(frozen=True, slots=True)
class Arrival:
    """How a verified version reached the agent: when, from where, and the seconds of each step."""

    received_s: float  # time.monotonic() when the announcement arrived
    source: str  # "file" (the learner's directory is local) or "bus" (the weights queryable)
    phases_s: dict[str, float]  # transit (learner's put -> callback, wall clocks), queued, fetch, check, load, probe


def live_entry(version: str, manifest: Manifest | None, arrival: Arrival | None) -> dict:
    """One `versions_live` entry of status and summary.json; `arrival` None for the start weights.

    `announce_to_live_s` runs from the learner's put (when the announcement says when) to the swap,
    the sum of `phases_s`; "swap" is what is left after the probe. `first_inference_s`, from the put
    too, is filled in when the first inference on the version starts.
    """
    entry = {"version": version or "untrained", "sha256": manifest.sha256 if manifest else "",
             "live_unix_s": round(time.time(), 3), "announce_to_live_s": 0.0, "source": "start",
             "phases_s": {}, "first_inference_s": None}
    if arrival is not None:
        since_s = time.monotonic() - arrival.received_s
        transit_s = arrival.phases_s.get("transit", 0.0)
        swap_s = since_s - sum(v for k, v in arrival.phases_s.items() if k != "transit")
        entry |= {"announce_to_live_s": round(transit_s + since_s, 3), "source": arrival.source,
                  "phases_s": arrival.phases_s | {"swap": round(swap_s, 4)}}
    return entry


def verify(blob: bytes, manifest: Manifest, *, hmac_key: bytes | None = None) -> nn.Module:
    """Check `blob` against `manifest` and return the loaded model in eval mode, or raise WeightsError.

    Checks, in order: size and sha256, the signature when `hmac_key` is given, that the model
    args build a network, the tensor names and shapes, a strict load, and a finite probe inference.
    The hot-swap worker runs the three steps itself to time each.
    """
    check_bytes(blob, manifest, hmac_key)
    model = load_model(blob, manifest)
    probe(model, manifest)
    return model


def build(kind: str, model_args: dict[str, Any]) -> nn.Module:
    """A fresh, randomly initialised network of `kind` (a key of KINDS); WeightsError if the args do not fit."""
    try:
        return NETS[kind].build(model_args)
    except (TypeError, ValueError, AttributeError) as e:
        raise WeightsError(f"model args {model_args} do not build a {KINDS[kind].label}: {e}") from None


def load_model(blob: bytes, manifest: Manifest, spare: nn.Module | None = None) -> nn.Module:
    """A network of the manifest's model args with `blob` loaded strictly, in eval mode.

    `spare`: a network nobody uses, built beforehand (`build`); taken when its args are the manifest's,
    which saves building one while a swap waits.
    """
    v = manifest.version
    fits = (spare is not None and isinstance(spare, NETS[manifest.kind].net)
            and json.loads(json.dumps(spare.args.to_dict())) == manifest.model_args)  # as the manifest has them
    try:
        model = spare if fits else build(manifest.kind, manifest.model_args)
    except WeightsError as e:
        raise WeightsError(f"weights v{v}: {e}") from None
    try:
        state = load_tensors(blob)
    except SafetensorError as e:
        raise WeightsError(f"weights v{v}: not a readable safetensors file: {e}") from None
    _check_shapes(v, model, state)
    model.load_state_dict(state, strict=True)
    return model.eval()


def probe(model: nn.Module, manifest: Manifest, crops: list[np.ndarray] = ()) -> None:
    """Parameters finite and in range, then an inference on `crops` ((9, N, N) float32 BEV in [0, 1] from the
    live map; seeded random ones without) whose outputs are finite, in range and not degenerate; else WeightsError."""
    v = manifest.version
    for name, p in model.named_parameters():
        p = p.detach()
        if not torch.isfinite(p).all():
            raise WeightsError(f"weights v{v}: parameter {name} is non-finite; refusing them")
        if (top := float(p.abs().max())) > MAX_PARAMETER:
            raise WeightsError(f"weights v{v}: parameter {name} reaches {top:.3g}, over {MAX_PARAMETER:g}; refusing")
    with torch.inference_mode():
        problem = NETS[manifest.kind].probe(model, list(crops))
    if problem is not None:
        raise WeightsError(f"weights v{v}: probe inference: {problem}; refusing them")


def compare_with_live(model: nn.Module, manifest: Manifest, reference: tuple[np.ndarray, np.ndarray] | None) -> None:
    """A DSLP version against the live trained model on the newest crop: `reference` is that (9, N, N) input and
    the live SLP (N, N) on it (None: nothing trained is live yet). A mean |SLP change| over MAX_SLP_CHANGE is no
    round of continual training from the live weights (one lineage, docs/architecture.md "Weights"): WeightsError."""
    if manifest.kind != "dslp" or reference is None:
        return
    bev, live_slp = reference
    with torch.inference_mode():
        slp = torch.sigmoid(model(network_input(torch.from_numpy(bev)[None].float())).slp)[0, 0].numpy()
    change = float(np.abs(slp - live_slp).mean())
    if not change <= MAX_SLP_CHANGE:
        raise WeightsError(f"weights v{manifest.version}: their SLP on the newest crop differs from the live model's "
                           f"by {change:.3f} on average, over {MAX_SLP_CHANGE}; refusing them")
    log.info("weights v%d: mean SLP change against the live model on the newest crop %.3f", manifest.version, change)


def _check_shapes(version: int, model: nn.Module, state: dict[str, torch.Tensor]) -> None:
    expected = {k: tuple(t.shape) for k, t in model.state_dict().items()}
    got = {k: tuple(t.shape) for k, t in state.items()}
    missing, unexpected = sorted(expected.keys() - got.keys()), sorted(got.keys() - expected.keys())
    wrong = sorted(k for k in expected.keys() & got.keys() if expected[k] != got[k])
    if missing or unexpected or wrong:
        raise WeightsError(
            f"weights v{version} do not fit their model args: missing {missing[:3]}, unexpected "
            f"{unexpected[:3]}, wrong shape {[(k, got[k], expected[k]) for k in wrong[:3]]}"
        )


_DSLP_MANIFEST = re.compile(r"^v(\d{6})\.json$")


def newest_manifest_path(path: Path) -> Path:
    """`--weights PATH`: a `vNNNNNN.safetensors` file gives its manifest beside it, a directory its newest DSLP one."""
    if path.is_dir():
        names = sorted(p.name for p in path.iterdir() if _DSLP_MANIFEST.match(p.name))
        if not names:
            raise WeightsError(f"--weights {path}: no vNNNNNN.json manifest in it; point at a learner's weights/")
        return path / names[-1]
    if path.suffix == ".safetensors":
        return path.with_suffix(".json")
    if path.suffix == ".json":
        return path
    raise WeightsError(f"--weights {path}: give a vNNNNNN.safetensors file or a learner's weights directory")


def load_weights(path: Path, *, hmac_key: bytes | None = None) -> tuple[nn.Module, Manifest]:
    """Read and verify the weights `path` names (see `newest_manifest_path`); WeightsError on any problem."""
    return read_verified(newest_manifest_path(Path(path)), "dslp", f"--weights {path}", hmac_key)


def read_verified(manifest_path: Path, kind: str, label: str, hmac_key: bytes | None) -> tuple[nn.Module, Manifest]:
    """A manifest and the safetensors beside it, of weights `kind`, verified; WeightsError starting with `label`."""
    try:
        manifest = Manifest.from_json(manifest_path.read_text())
        blob = manifest_path.with_suffix(".safetensors").read_bytes()
    except OSError as e:
        raise WeightsError(f"{label}: cannot read {e.filename}: {e.strerror}") from None
    if manifest.kind != kind:
        raise WeightsError(f"{label}: {manifest_path.name} holds '{manifest.kind}' weights, not '{kind}' weights")
    return verify(blob, manifest, hmac_key=hmac_key), manifest
