"""`make_source`: the `[agent] source` named in config.toml, built from its own section."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path

from agent.config import AgentSection
from agent.sources.base import Source
from agent.sources.kitti import KittiSource
from agent.sources.ros2_zenoh import Ros2ZenohSource
from agent.sources.rosbag import RosbagSource
from agent.sources.sim.config import default_cache_dir
from agent.sources.sim.process import SimProcess
from agent.sources.sim.worlds import require_simulator
from agent.sources.zenoh import ZenohSource
from core.config import BusConfig

log = logging.getLogger(__name__)


def make_source(cfg: AgentSection, run_dir: Path, bus: BusConfig, stop: threading.Event,
                duration_s: float | None) -> Source:
    """The source `cfg.source` names: the simulated world (default), a KITTI-layout sequence, a robot on zenoh,
    a ROS bag or ROS 2 topics on zenoh.

    Args:
        cfg: the `[agent]` section; each source gets only its own sub-table.
        run_dir: the run directory; a source with ground truth writes it to `run_dir/gt`.
        stop: the agent's shutdown Event (a live source's wait for messages ends with it).
        duration_s: seconds of sensor time to drive (None: until the source ends or a signal).
    """
    gt_dir = run_dir / "gt"
    makers: dict[str, Callable[[], Source]] = {
        "sim": lambda: SimProcess(cfg.sim, default_cache_dir(cfg.sim.cache_dir), gt_dir=gt_dir, duration_s=duration_s),
        "kitti": lambda: KittiSource(cfg.kitti),
        "zenoh": lambda: ZenohSource(cfg.zenoh_source, cfg.robot_id, bus, stop, gt_dir=gt_dir),
        "rosbag": lambda: RosbagSource(cfg.rosbag),
        "ros2_zenoh": lambda: Ros2ZenohSource(cfg.ros2_zenoh, bus, stop),
    }
    log.info("run directory %s; source %s", run_dir, cfg.source)
    if cfg.source == "sim":
        require_simulator()  # before the simulator's child starts: a robot's install has no SUMO
    return makers[cfg.source]()
