"""Versioned weights: safetensors bytes plus a JSON manifest, written atomically, loaded only verified.

Each model kind has its own version line in the same directory: DSLP nets as `vNNNNNN`, world
models (METHOD.md 12) as `wm-vNNNNNN`, and the manifest names its `kind`.
`DIR/vNNNNNN.safetensors` holds the state dict (never pickle); `DIR/vNNNNNN.json` the manifest:
version, parent, sha256 and size of the bytes, model args, step, data range and validation
metrics, and an optional HMAC-SHA256 signature of everything else. `verify` refuses anything that
does not match: hash, signature, shapes (strict load) and a finite probe inference (DESIGN.md,
Contracts; STYLE.md, Optional outputs, weights and shutdown).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import re
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from torch import nn

from agent.model import DslpNet, ModelArgs
from agent.world_model import WorldModelArgs, WorldModelNet, complete_batch
from replay.errors import WeightsError

log = logging.getLogger(__name__)

MANIFEST_FORMAT = 1


def _build_dslp(args: dict[str, Any]) -> DslpNet:
    return DslpNet(ModelArgs.from_dict(args))


def _probe_dslp(model: DslpNet) -> bool:
    side = model.args.multiple_px
    out = model(torch.zeros(1, model.args.in_channels, side, side))
    return bool(torch.isfinite(out.slp).all() and torch.isfinite(out.dp).all())


def _build_world_model(args: dict[str, Any]) -> WorldModelNet:
    return WorldModelNet(WorldModelArgs.from_dict(args))


def _probe_world_model(model: WorldModelNet) -> bool:
    side = model.args.multiple_px
    cells = torch.zeros(1, side, side, dtype=torch.bool)
    x_hat, _, _ = complete_batch(model, torch.full((1, 5, side, side), 0.5), cells, cells, tries=1)
    return bool(torch.isfinite(x_hat).all())


@dataclass(frozen=True, slots=True)
class Kind:
    """One version line: its file prefix, its network type and how to build and probe one."""

    prefix: str
    label: str  # in messages
    net: type[nn.Module]
    build: Callable[[dict[str, Any]], nn.Module]
    probe: Callable[[Any], bool]  # True when a probe inference gives finite outputs


KINDS = {
    "dslp": Kind("v", "DSLP net", DslpNet, _build_dslp, _probe_dslp),
    "world_model": Kind("wm-v", "world model", WorldModelNet, _build_world_model, _probe_world_model),
}


@dataclass(frozen=True, slots=True)
class Manifest:
    """What a weights version is; the announcement on dslp/model/announce carries the same fields."""

    version: int  # 1, 2, ...
    parent: int | None  # version these weights were trained from; None for a fresh start
    sha256: str  # hex digest of the safetensors bytes
    size_bytes: int
    model_args: dict[str, Any]  # ModelArgs.to_dict()
    step: int  # optimiser steps behind these weights, over all rounds
    created_unix_s: float
    data_range: dict[str, int] = field(default_factory=dict)  # e.g. samples, first and last seq
    metrics: dict[str, float] = field(default_factory=dict)  # validation metrics (METHOD.md 6)
    signature: str = ""  # HMAC-SHA256 hex of the manifest without this field; "" = unsigned
    format: int = MANIFEST_FORMAT
    kind: str = "dslp"  # a key of KINDS: which network these weights are for

    def to_json(self) -> str:
        """The manifest as JSON text (sorted keys, so the signature is reproducible)."""
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Manifest:
        """Parse manifest JSON; anything malformed raises WeightsError."""
        try:
            data = json.loads(text)
            manifest = cls(**data)
        except (ValueError, TypeError) as e:
            msg = f"weights manifest is not valid: {e}; re-publish it with this learner"
            raise WeightsError(msg) from None
        if manifest.format != MANIFEST_FORMAT:
            raise WeightsError(
                f"weights manifest format {manifest.format}, this code reads {MANIFEST_FORMAT}: "
                "use weights written by the same dslp version"
            )
        if manifest.kind not in KINDS:
            raise WeightsError(f"weights manifest kind '{manifest.kind}' is not one of {sorted(KINDS)}")
        return manifest


def weights_bytes(model: nn.Module) -> bytes:
    """The model's state dict (BatchNorm statistics included) as safetensors bytes."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    return save_tensors(state)


def sign(manifest: Manifest, key: bytes) -> str:
    """HMAC-SHA256 hex of the manifest with an empty signature (covers sha256, so the bytes too)."""
    return hmac.new(key, replace(manifest, signature="").to_json().encode(), hashlib.sha256).hexdigest()


def verify(blob: bytes, manifest: Manifest, *, hmac_key: bytes | None = None) -> nn.Module:
    """Check `blob` against `manifest` and return the loaded model in eval mode, or raise WeightsError.

    Checks, in order: size and sha256, the signature when `hmac_key` is given, that the model
    args build a network, the tensor names and shapes, a strict load, and a finite probe inference.
    """
    v = manifest.version
    digest = hashlib.sha256(blob).hexdigest()
    if len(blob) != manifest.size_bytes or digest != manifest.sha256:
        raise WeightsError(
            f"weights v{v}: sha256 {digest[:12]}... ({len(blob)} bytes) does not match the manifest "
            f"{manifest.sha256[:12]}... ({manifest.size_bytes} bytes): the file is corrupt or was "
            "changed; fetch it again"
        )
    if hmac_key is not None and not hmac.compare_digest(manifest.signature, sign(manifest, hmac_key)):
        raise WeightsError(f"weights v{v}: HMAC signature missing or wrong: check the key both sides use")
    kind = KINDS[manifest.kind]
    try:
        model = kind.build(manifest.model_args)
    except (TypeError, ValueError, AttributeError) as e:
        msg = f"weights v{v}: model args {manifest.model_args} do not build a {kind.label}: {e}"
        raise WeightsError(msg) from None
    try:
        state = load_tensors(blob)
    except SafetensorError as e:
        raise WeightsError(f"weights v{v}: not a readable safetensors file: {e}") from None
    _check_shapes(v, model, state)
    model.load_state_dict(state, strict=True)
    model.eval()
    with torch.inference_mode():
        finite = kind.probe(model)
    if not finite:
        raise WeightsError(f"weights v{v}: probe inference gives non-finite outputs; refusing them")
    return model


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


class WeightsDir:
    """The versioned weights of one learner and one model kind in one directory; `save` writes, `load` verifies."""

    def __init__(self, path: Path, *, hmac_key: bytes | None = None, kind: str = "dslp") -> None:
        if kind not in KINDS:
            raise WeightsError(f"unknown weights kind '{kind}': use one of {sorted(KINDS)}")
        self.path = Path(path)
        self.kind = kind
        self._key = hmac_key
        self._prefix = KINDS[kind].prefix
        self._name = re.compile(rf"^{re.escape(self._prefix)}(\d{{6}})\.json$")

    def versions(self) -> list[int]:
        """Versions with a manifest, ascending."""
        if not self.path.is_dir():
            return []
        return sorted(int(m.group(1)) for p in self.path.iterdir() if (m := self._name.match(p.name)))

    def manifest(self, version: int) -> Manifest:
        """The manifest of `version`; WeightsError if absent or malformed."""
        path = self._file(version, "json")
        try:
            return Manifest.from_json(path.read_text())
        except OSError as e:
            raise WeightsError(f"cannot read weights manifest {path}: {e.strerror}") from None

    def latest(self) -> Manifest | None:
        """The newest manifest, or None in an empty directory."""
        versions = self.versions()
        return self.manifest(versions[-1]) if versions else None

    def save(
        self,
        model: nn.Module,
        *,
        parent: int | None,
        step: int,
        data_range: dict[str, int] | None = None,
        metrics: dict[str, float] | None = None,
    ) -> Manifest:
        """Write the next version (bytes, then manifest, each atomically); return its manifest."""
        if not isinstance(model, KINDS[self.kind].net):
            raise WeightsError(f"a {type(model).__name__} cannot be saved in the '{self.kind}' version line")
        blob = weights_bytes(model)
        versions = self.versions()
        manifest = Manifest(
            version=(versions[-1] if versions else 0) + 1,
            parent=parent,
            sha256=hashlib.sha256(blob).hexdigest(),
            size_bytes=len(blob),
            model_args=model.args.to_dict(),
            step=step,
            created_unix_s=time.time(),
            data_range=dict(data_range or {}),
            metrics={k: float(x) for k, x in (metrics or {}).items()},
            kind=self.kind,
        )
        if self._key is not None:
            manifest = replace(manifest, signature=sign(manifest, self._key))
        self.path.mkdir(parents=True, exist_ok=True)
        write_atomic(self._file(manifest.version, "safetensors"), blob)
        write_atomic(self._file(manifest.version, "json"), manifest.to_json().encode())
        v = manifest.version
        log.info("saved %s weights v%d (parent %s, step %d, %d B)", self.kind, v, parent, step, len(blob))
        return manifest

    def read_bytes(self, version: int) -> bytes:
        """The raw safetensors bytes of `version` (what dslp/model/weights/<version> serves)."""
        path = self._file(version, "safetensors")
        try:
            return path.read_bytes()
        except OSError as e:
            raise WeightsError(f"cannot read weights file {path}: {e.strerror}") from None

    def load(self, version: int | None = None) -> tuple[nn.Module, Manifest]:
        """Verify and load `version` (default: the newest); WeightsError on any mismatch."""
        if version is None:
            latest = self.latest()
            if latest is None:
                raise WeightsError(f"no weights in {self.path}: train a first version or use another DIR")
            version = latest.version
        manifest = self.manifest(version)
        if manifest.kind != self.kind:
            raise WeightsError(f"{self._file(version, 'json')} holds '{manifest.kind}' weights, not '{self.kind}'")
        return verify(self.read_bytes(version), manifest, hmac_key=self._key), manifest

    def _file(self, version: int, ext: str) -> Path:
        return self.path / f"{self._prefix}{version:06d}.{ext}"


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` via a temp file in the same directory, fsync, rename, fsync the directory."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
