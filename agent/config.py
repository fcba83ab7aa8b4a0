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
from agent.perception.detection import DetectionConfig
from agent.perception.tracker import TrackerConfig
from agent.samples.builder import SamplesConfig
from agent.slam.continuity import ContinuityConfig
from agent.slam.odometry import OdometryConfig
from agent.slam.pose_graph import PoseGraphConfig
from agent.sources.kitti import KittiConfig
from agent.sources.ros2_zenoh import Ros2ZenohConfig
from agent.sources.rosbag import RosbagConfig
from agent.sources.sim.config import SimConfig
from agent.sources.zenoh import ZenohSourceConfig
from core.config import BusConfig, Section, load
from replay.config import ReplayConfig


class VizConfig(Section):
    """`[viz]`: the rerun dashboard."""

    rerun: Literal["off", "save", "serve", "spawn", "connect"] = "off"
    address: str = "127.0.0.1"  # serve: the address bound; connect: the viewer's host
    port: int = Field(9876, ge=1, le=65535)  # serve: the gRPC port bound; spawn/connect: the viewer's port


class AgentSection(Section):
    """`[agent]`: the robot process."""

    robot_id: str = Field("r1", pattern=r"^[A-Za-z0-9_\-]+$")
    source: Literal["sim", "kitti", "zenoh", "rosbag", "ros2_zenoh"] = "sim"
    sim: SimConfig = SimConfig()
    kitti: KittiConfig = KittiConfig()
    zenoh_source: ZenohSourceConfig = ZenohSourceConfig()
    rosbag: RosbagConfig = RosbagConfig()
    ros2_zenoh: Ros2ZenohConfig = Ros2ZenohConfig()
    odometry: OdometryConfig = OdometryConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    continuity: ContinuityConfig = ContinuityConfig()
    detection: DetectionConfig = DetectionConfig()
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
