"""Versioned weights: safetensors bytes plus a JSON manifest, written atomically, loaded only verified.

Each model kind has its own version line in the same directory: DSLP nets as `vNNNNNN`, world
models (docs/method.md §12) as `wm-vNNNNNN`, and the manifest names its `kind`.
`DIR/vNNNNNN.safetensors` holds the state dict (never pickle); `DIR/vNNNNNN.json` the manifest:
version, parent, sha256 and size of the bytes, model args, step, data range and validation
metrics, and an optional HMAC-SHA256 signature of everything else. `Manifest` lives in
agent/weights/manifest.py and `verify` in agent/weights/check.py, so the agent checks a version
exactly as this module does.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import time
from dataclasses import replace
from pathlib import Path

from safetensors.torch import save as save_tensors
from torch import nn

from agent.weights.check import NETS, verify
from agent.weights.manifest import KINDS, Manifest, sign
from core.errors import WeightsError

log = logging.getLogger(__name__)


def weights_bytes(model: nn.Module) -> bytes:
    """The model's state dict (BatchNorm statistics included) as safetensors bytes."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    return save_tensors(state)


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
        if not isinstance(model, NETS[self.kind].net):
            raise WeightsError(f"a {type(model).__name__} cannot be saved in the '{self.kind}' version line")
        versions = self.versions()
        if parent is not None and parent not in versions:  # lineage: a version names the one it trained from
            raise WeightsError(f"parent v{parent} is not a {self.kind} version in {self.path}: pass the version "
                               "the weights trained from, or None for weights trained from scratch")
        blob = weights_bytes(model)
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
