"""A lidar-only robot end to end: `dslp-agent run` with the simulated camera off stores samples (docs/method.md §2)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from agent.perception.bev.input import UNOBSERVED
from agent.sources.sim import materials as mat
from agent.sources.sim.camera import CameraModel
from agent.sources.sim.config import CameraConfig
from replay.schema import LAYERS, to_unit_u8
from replay.store import ReplayReader
from tests.support import private_bus_toml


def test_without_a_camera_no_point_has_colour_or_a_road_value_and_the_rest_of_the_frame_is_the_same() -> None:
    n = 500
    rng = np.random.default_rng(0)
    args = (rng.uniform(-40, 40, (n, 3)), np.full(n, mat.ID["asphalt"]), rng.uniform(0, 1, n), np.full(n, np.inf))
    draws = []
    for enabled in (True, False):
        gen = np.random.default_rng(1)
        rgb, road_prob = CameraModel(CameraConfig(enabled=enabled)).observe(*args, gen)
        draws.append(gen.random())  # what the sensors after the camera draw
    assert not rgb.any() and np.isnan(road_prob).all()
    assert draws[0] == draws[1]


@pytest.mark.timeout(400)
def test_a_lidar_only_robot_stores_samples_with_the_lidar_layers_observed(tmp_path) -> None:
    config = tmp_path / "config.toml"
    config.write_text(private_bus_toml() + "\n[agent.sim.camera]\nenabled = false\n")
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", "from agent.cli import main; main()", "run", "--config", str(config), "--world",
           "grid", "--seed", "1", "--duration", "8s", "--pace", "lockstep", "--out", str(out), "--no-learner"]
    proc = subprocess.run(cmd, env=dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1"),
                          capture_output=True, text=True, timeout=360)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reader = ReplayReader(out / "replay")
    try:
        assert len(reader) > 0  # without the lidar's layers no sample passed the observed-cells rule
        fills = to_unit_u8(UNOBSERVED)
        for i in range(len(reader)):
            s = reader.get(i)
            for maps, count in ((s.present, s.present_count), (s.full, s.full_count)):
                seen = count > 0
                assert seen.mean() > 0.01
                assert np.all(maps[:5] == fills[:5, None, None])  # r, eps, R, G, B: the fill everywhere
                density, ground = maps[LAYERS.index("density")], maps[LAYERS.index("ground")]
                assert np.array_equal(density > 0, seen)  # the lidar saw exactly the counted cells
                assert np.mean(ground[seen] > fills[5]) > 0.5  # mostly ground returns: a street
    finally:
        reader.close()
