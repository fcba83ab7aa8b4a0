"""config.toml: the repo's file loads through every daemon's model; typos name the key and line."""

from pathlib import Path

import pytest

from agent.config import AgentSettings, load_agent_settings
from core.config import _check_exact, dump_toml, load
from core.errors import ConfigError

REPO_CONFIG = Path(__file__).resolve().parents[1] / "config.toml"


def test_repo_config_matches_the_defaults() -> None:
    # config.toml shows the defaults; a value that departs must say why (docs/architecture.md, Conventions)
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


@pytest.mark.parametrize(("text", "key"), [
    ("[replay]\ncapacity_samples = true\n", "replay.capacity_samples"),  # lax pydantic: 1
    ('[replay]\ncapacity_samples = "123"\n', "replay.capacity_samples"),  # lax pydantic: 123
    ('[replay]\nreservoir = "no"\n', "replay.reservoir"),  # lax pydantic: false
    ("[replay]\nreservoir = 1\n", "replay.reservoir"),
    ("[replay]\ncapacity_gib = inf\n", "replay.capacity_gib"),  # passed, and crashed the daemon
    ("[replay]\ncapacity_gib = nan\n", "replay.capacity_gib"),
    ("[replay]\nbatch_samples = 2.0\n", "replay.batch_samples"),
    ("[replay]\nresend_after_s = true\n", "replay.resend_after_s"),
    ('[bus]\nmulticast_scouting = "false"\n', "bus.multicast_scouting"),
])
def test_values_are_never_coerced(tmp_path, text, key) -> None:
    from replay.config import ReplaySettings

    path = tmp_path / "c.toml"
    path.write_text("\n" + text)
    with pytest.raises(ConfigError, match=rf"c\.toml:3: '{key}'"):
        load(ReplaySettings, path)


def test_integers_still_fill_float_keys(tmp_path) -> None:
    from replay.config import ReplaySettings

    path = tmp_path / "c.toml"
    path.write_text("[replay]\ncapacity_gib = 2\nresend_after_s = 1\n")
    cfg = load(ReplaySettings, path).replay
    assert (cfg.capacity_gib, cfg.resend_after_s) == (2, 1)


def test_a_nested_tuple_of_floats_is_checked_item_by_item() -> None:
    _check_exact(tuple[float, float], [1, 2.5])
    with pytest.raises(ValueError, match="finite"):
        _check_exact(tuple[float, ...], [1.0, float("inf")])
    with pytest.raises(ValueError, match="integer"):
        _check_exact(list[int], [1, True])


def test_the_repo_config_loads_through_every_settings_model() -> None:
    from learner.config import LearnerSettings
    from replay.config import ReplaySettings

    for model in (AgentSettings, LearnerSettings, ReplaySettings):
        assert isinstance(load(model, REPO_CONFIG), model)  # every value of the file passes the strict types
