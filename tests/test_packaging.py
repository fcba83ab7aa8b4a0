"""Packaging: the licence, the extras a robot installs without the simulator, pins that agree with constraints.txt."""

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
SIM_ONLY = ("eclipse-sumo", "sumo-data", "sumolib", "libsumo", "osmium", "pyrosm")


def pins(requirements: list[str]) -> dict[str, str]:
    """name -> version of `name==version` requirements (comments and markers left out)."""
    out = {}
    for req in requirements:
        name, _, version = req.split(";")[0].split("#")[0].strip().partition("==")
        out[name.strip().lower().replace("_", "-")] = version.strip()
    return out


def test_licence_is_mit() -> None:
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "dslp developers" in text and PROJECT["license"]["text"] == "MIT"


def test_the_simulator_is_an_extra_pinned_with_its_data() -> None:
    core, extras = pins(PROJECT["dependencies"]), PROJECT["optional-dependencies"]
    assert not set(SIM_ONLY) & set(core)
    sim = pins(extras["sim"])
    assert set(SIM_ONLY) <= set(sim) and sim["sumo-data"] == sim["eclipse-sumo"] == sim["libsumo"]
    assert "rosbags" in pins(extras["ros"])


def test_constraints_hold_every_pin_at_its_version() -> None:
    lines = [x for x in (ROOT / "constraints.txt").read_text().splitlines() if x and not x.startswith("#")]
    constraints = pins(lines)
    assert all("==" in x for x in lines) and "dslp" not in constraints
    for group in (PROJECT["dependencies"], *PROJECT["optional-dependencies"].values()):
        for name, version in pins(group).items():
            assert constraints.get(name) == version, name
    ci = (ROOT / ".ci" / "run").read_text()
    assert "-c constraints.txt" in ci and "'.[sim,dev]'" in ci


def test_without_the_simulator_the_sim_names_the_extra(tmp_path) -> None:
    # a robot's install: no SUMO importable; the agent still starts its CLI and says what to install
    blocked = "import sys; sys.modules.update(dict.fromkeys(('sumo', 'sumolib', 'libsumo'), None)); "
    proc = subprocess.run([sys.executable, "-c", blocked + "from agent.cli import main; main()", "run", "--world",
                           "grid", "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, HOME=str(tmp_path)), cwd=tmp_path)
    assert proc.returncode == 2 and "pip install 'dslp[sim]'" in proc.stderr, proc.stderr
    assert not (tmp_path / "r").exists()
