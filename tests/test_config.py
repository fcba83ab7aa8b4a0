"""config.toml: the repo's file loads through every daemon's model; typos name the key and line."""

from pathlib import Path

import pytest

from agent.config import AgentSettings, load_agent_settings
from core.config import dump_toml, load
from core.errors import ConfigError

REPO_CONFIG = Path(__file__).resolve().parents[1] / "config.toml"


def test_repo_config_matches_the_defaults() -> None:
    # config.toml shows the defaults; a value that departs must say why (STYLE.md, Config)
    assert load_agent_settings(REPO_CONFIG) == AgentSettings()


def test_unknown_key_names_key_and_line(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[agent]\nrobot_id = "r2"\n\n[agent.sim.lidar]\nbeams = 16\nbeems = 3\n')
    with pytest.raises(ConfigError, match=r"c\.toml:6: unknown key 'agent\.sim\.lidar\.beems'"):
        load_agent_settings(path)


def test_bad_value_names_key_and_line(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[agent.sim]\npace = "fast"\n')
    with pytest.raises(ConfigError, match=r"c\.toml:2: 'agent\.sim\.pace'"):
        load_agent_settings(path)


def test_unknown_table_is_refused(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[agnet]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"c\.toml:1: unknown table \[agnet\]"):
        load_agent_settings(path)


def test_cross_field_rule(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[agent.sim.lidar]\nelevation_min_deg = 20.0\n")
    with pytest.raises(ConfigError, match="elevation_min_deg"):
        load_agent_settings(path)


def test_dump_reloads_to_the_same_config(tmp_path) -> None:
    cfg = load_agent_settings(REPO_CONFIG, {"agent.sim.seed": 7})
    path = tmp_path / "resolved.toml"
    path.write_text(dump_toml(cfg))
    assert load(AgentSettings, path) == cfg
    assert cfg.agent.sim.seed == 7
