"""The weights manifest as a record: its JSON, the hash and HMAC signature of a version, and the version lines.

No torch and no network here: the learner's weights directory (learner/weights.py), its publisher and the
agent's watcher read manifests through this module; agent/weights/check.py builds, loads and probes the
network a manifest names. Each model kind has its own version line: DSLP nets as `vNNNNNN`, world models
(docs/method.md §12) as `wm-vNNNNNN`.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import math
import re
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from typing import Any

from core.errors import WeightsError
from replay.schema import MODEL_ANNOUNCE, MODEL_WEIGHTS, WORLD_MODEL_ANNOUNCE, WORLD_MODEL_WEIGHTS

log = logging.getLogger(__name__)

MANIFEST_FORMAT = 1
SENT_ATTACHMENT = "sent_unix_s="  # an announcement's attachment: the learner's wall clock at the put


@dataclass(frozen=True, slots=True)
class VersionLine:
    """One model kind's version line: its file prefix, its name in messages and its keys on the bus."""

    prefix: str
    label: str  # in messages
    announce_key: str  # where new versions are announced (docs/architecture.md, "Key expressions")
    weights_key: str  # queryable template of the bytes, with {version}


KINDS = {
    "dslp": VersionLine("v", "DSLP net", MODEL_ANNOUNCE, MODEL_WEIGHTS),
    "world_model": VersionLine("wm-v", "world model", WORLD_MODEL_ANNOUNCE, WORLD_MODEL_WEIGHTS),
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
    metrics: dict[str, float] = field(default_factory=dict)  # validation metrics (docs/method.md §6)
    signature: str = ""  # HMAC-SHA256 hex of the manifest without this field; "" = unsigned
    format: int = MANIFEST_FORMAT
    kind: str = "dslp"  # a key of KINDS: which network these weights are for

    def to_json(self) -> str:
        """The manifest as JSON text (sorted keys, so the signature is reproducible)."""
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, hmac_key: bytes | None = None) -> Manifest:
        """Parse manifest JSON strictly: every field present or defaulted, of its exact type, none unknown.

        With `hmac_key` the signature is checked first, on the JSON object as it came, before any other field is
        trusted or even typed. Anything wrong raises WeightsError.
        """
        try:
            data = json.loads(text)
        except (ValueError, TypeError) as e:
            raise _invalid(f"not JSON ({e})") from None
        if not isinstance(data, dict):
            raise _invalid(f"a JSON {type(data).__name__}, not an object")
        if hmac_key is not None:
            _check_signature(data, hmac_key)
        _check_fields(data)
        manifest = cls(**data)
        if manifest.format != MANIFEST_FORMAT:
            raise WeightsError(
                f"weights manifest format {manifest.format}, this code reads {MANIFEST_FORMAT}: "
                "use weights written by the same dslp version"
            )
        if manifest.kind not in KINDS:
            raise WeightsError(f"weights manifest kind '{manifest.kind}' is not one of {sorted(KINDS)}")
        return manifest


_HEX64 = re.compile(r"[0-9a-f]{64}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_RULES: dict[str, tuple[str, Any]] = {  # field -> (what it must be, test)
    "version": ("an integer >= 1", lambda v: _is_int(v) and v >= 1),
    "parent": ("null or an integer >= 1", lambda v: v is None or (_is_int(v) and v >= 1)),
    "sha256": ("64 lowercase hex digits", lambda v: isinstance(v, str) and _HEX64.fullmatch(v) is not None),
    "size_bytes": ("an integer >= 0", lambda v: _is_int(v) and v >= 0),
    "model_args": ("an object", lambda v: isinstance(v, dict)),
    "step": ("an integer >= 0", lambda v: _is_int(v) and v >= 0),
    "created_unix_s": ("a finite number", lambda v: _is_number(v) and math.isfinite(v)),
    "data_range": ("an object of integers", lambda v: isinstance(v, dict) and all(map(_is_int, v.values()))),
    "metrics": ("an object of numbers", lambda v: isinstance(v, dict) and all(map(_is_number, v.values()))),
    "signature": ("a string", lambda v: isinstance(v, str)),
    "format": ("an integer", _is_int),
    "kind": ("a string", lambda v: isinstance(v, str)),
}


def _invalid(what: str) -> WeightsError:
    return WeightsError(f"weights manifest is not valid: {what}; re-publish it with this learner")


def _check_fields(data: dict[str, Any]) -> None:
    names = {f.name for f in fields(Manifest)}
    if unknown := sorted(set(data) - names):
        raise _invalid(f"unknown field(s) {unknown[:5]}")
    required = {f.name for f in fields(Manifest) if f.default is MISSING and f.default_factory is MISSING}
    if missing := sorted(required - set(data)):
        raise _invalid(f"missing field(s) {missing}")
    for name, value in data.items():
        what, ok = _RULES[name]
        if not ok(value):
            raise _invalid(f"'{name}' must be {what}, got {value!r:.60}")
    if data["parent"] is not None and data["parent"] >= data["version"]:
        raise _invalid(f"v{data['version']} names parent v{data['parent']}, not an older version")


def _check_signature(data: dict[str, Any], key: bytes) -> None:
    """The HMAC over the object as it came (its `to_json` form with an empty signature), before trusting it."""
    got = data.get("signature")
    want = hmac.new(key, json.dumps({**data, "signature": ""}, sort_keys=True).encode(), hashlib.sha256).hexdigest()
    if not isinstance(got, str) or not hmac.compare_digest(got, want):
        raise WeightsError("weights announcement: HMAC signature missing or wrong: check the key both sides use")


def sign(manifest: Manifest, key: bytes) -> str:
    """HMAC-SHA256 hex of the manifest with an empty signature (covers sha256, so the bytes too)."""
    return hmac.new(key, replace(manifest, signature="").to_json().encode(), hashlib.sha256).hexdigest()


def check_bytes(blob: bytes, manifest: Manifest, hmac_key: bytes | None) -> None:
    """Size and sha256 of `blob`, then the signature when `hmac_key` is given; WeightsError on a mismatch."""
    v = manifest.version
    digest = hashlib.sha256(blob).hexdigest()  # the only hash pass over the bytes
    if len(blob) != manifest.size_bytes or digest != manifest.sha256:
        raise WeightsError(
            f"weights v{v}: sha256 {digest[:12]}... ({len(blob)} bytes) does not match the manifest "
            f"{manifest.sha256[:12]}... ({manifest.size_bytes} bytes): the file is corrupt or was "
            "changed; fetch it again"
        )
    if hmac_key is not None and not hmac.compare_digest(manifest.signature, sign(manifest, hmac_key)):
        raise WeightsError(f"weights v{v}: HMAC signature missing or wrong: check the key both sides use")
