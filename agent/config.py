"""The tables `dslp-agent` reads: `[agent.*]`, `[bus]`, `[replay]`, `[viz]`.

Each stage's section model lives beside the stage; this module only composes them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from agent.lanes.config import LanesSection
from agent.live.config import InferenceConfig, WorldModelConfig
from agent.perception.bev.map import BevConfig
from agent.perception.tracker import TrackerConfig
from agent.samples.builder import SamplesConfig
from agent.slam.odometry import OdometryConfig
from agent.slam.pose_graph import PoseGraphConfig
from agent.sources.kitti import KittiConfig
from agent.sources.sim.config import SimConfig
from agent.sources.zenoh import ZenohSourceConfig
from core.config import BusConfig, Section, load
from replay.config import ReplayConfig


class VizConfig(Section):
    """`[viz]`: the rerun dashboard."""

    rerun: Literal["off", "save", "serve", "connect"] = "off"


class AgentSection(Section):
    """`[agent]`: the robot process."""

    robot_id: str = Field("r1", pattern=r"^[A-Za-z0-9_\-]+$")
    source: Literal["sim", "kitti", "zenoh"] = "sim"
    sim: SimConfig = SimConfig()
    kitti: KittiConfig = KittiConfig()
    zenoh_source: ZenohSourceConfig = ZenohSourceConfig()
    odometry: OdometryConfig = OdometryConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    tracker: TrackerConfig = TrackerConfig()
    bev: BevConfig = BevConfig()
    samples: SamplesConfig = SamplesConfig()
    lanes: LanesSection = LanesSection()
    world_model: WorldModelConfig = WorldModelConfig()
    inference: InferenceConfig = InferenceConfig()


class AgentSettings(Section):
    """Everything `dslp-agent` reads from config.toml."""

    agent: AgentSection = AgentSection()
    bus: BusConfig = BusConfig()
    replay: ReplayConfig = ReplayConfig()
    viz: VizConfig = VizConfig()


def load_agent_settings(path: Path | None, overrides: dict[str, Any] | None = None) -> AgentSettings:
    """Load config.toml (or defaults) for the agent; `overrides` are dotted keys from the CLI."""
    return load(AgentSettings, path, overrides)
