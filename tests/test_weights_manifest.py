"""The weights manifest as a record: JSON round trip, signature, and no torch or network on import."""

import hashlib
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from agent.weights.manifest import KINDS, MANIFEST_FORMAT, Manifest, check_bytes, sign
from core.errors import WeightsError

ROOT = Path(__file__).resolve().parents[1]


def a_manifest(**changes) -> Manifest:
    """A world-model manifest with every field set."""
    m = Manifest(version=3, parent=2, sha256="ab" * 32, size_bytes=10, model_args={"features": 8, "grid": [1, 2]},
                 step=40, created_unix_s=1.5, data_range={"samples": 7}, metrics={"nll": 0.25},
                 kind="world_model")
    return replace(m, **changes)


def test_import_pulls_in_neither_torch_nor_the_networks() -> None:
    code = "import json, sys, agent.weights.manifest; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    loaded = set(json.loads(out.stdout))
    assert "agent.weights.manifest" in loaded
    assert "torch" not in loaded and "agent.models.dslp" not in loaded
    assert not {m for m in loaded if m.startswith("agent.models")}, loaded


def test_json_round_trip() -> None:
    m = a_manifest(signature="cd" * 32)
    text = m.to_json()
    assert json.loads(text)["format"] == MANIFEST_FORMAT
    assert Manifest.from_json(text) == m
    assert list(json.loads(text)) == sorted(json.loads(text))  # sorted keys: the signature is reproducible


def test_from_json_refuses_malformed_other_formats_and_unknown_kinds() -> None:
    data = json.loads(a_manifest().to_json())
    for bad in ("{", json.dumps({**data, "extra": 1}), json.dumps({**data, "format": MANIFEST_FORMAT + 1}),
                json.dumps({**data, "kind": "nope"})):
        with pytest.raises(WeightsError):
            Manifest.from_json(bad)
    assert set(KINDS) == {"dslp", "world_model"}


def test_check_bytes_and_signature() -> None:
    blob = b"0123456789"
    m = a_manifest(sha256=hashlib.sha256(blob).hexdigest(), size_bytes=len(blob))
    signed = replace(m, signature=sign(m, b"key"))
    check_bytes(blob, signed, b"key")
    check_bytes(blob, m, None)
    with pytest.raises(WeightsError, match="sha256"):
        check_bytes(blob[:-1], signed, b"key")
    with pytest.raises(WeightsError, match="HMAC"):
        check_bytes(blob, replace(signed, step=41), b"key")  # an edited manifest
