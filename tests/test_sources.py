"""The `Source` protocol: every source class satisfies it, and `make_source` picks the one config names."""

import dataclasses
import threading
import typing

import pytest

from agent.config import AgentSection
from agent.sources.base import Source, SourceCounts, SourceSummary, reached
from agent.sources.factory import make_source
from agent.sources.kitti import KittiSource, KittiSummary
from agent.sources.ros2_zenoh import Ros2ZenohSource, Ros2ZenohSummary
from agent.sources.rosbag import RosbagSource, RosbagSummary
from agent.sources.rosbag_writer import write_bag
from agent.sources.sim.process import SimProcess, SimSummary
from agent.sources.zenoh import ZenohSource, ZenohSummary
from core.config import BusConfig
from core.errors import SensorError
from tests.support import free_port
from tests.synthetic_town import frames_along, make_town, straight
from tests.test_kitti import write_sequence

SOURCES = (SimProcess, KittiSource, ZenohSource, RosbagSource, Ros2ZenohSource)
# the summary.json entries each source wrote before the protocol (tests/ and tools/ read them)
SUMMARY_KEYS = {
    SimSummary: {"source", "world", "world_key", "seed", "pace", "frames", "dropped_frames",
                 "dropped_frames_at_handover", "ego_loop_m", "gt_lanes", "buildings", "driving"},
    KittiSummary: {"source", "sequence_dir", "frames", "dropped_frames"},
    ZenohSummary: {"source", "robot_id", "frames", "dropped_frames", "dropped_detections", "malformed_messages",
                   "malformed_by_key", "unpaired_sweeps", "late_messages", "orphan_detections", "sim_truth",
                   "gt_lanes", "end_of_stream"},
    RosbagSummary: {"source", "frames", "dropped_frames", "bag", "lidar_topic", "detections_topic", "lidar_frame",
                    "lidar_mount", "stamp_offset_ns", "detections", "other_class_boxes"},
    Ros2ZenohSummary: {"source", "frames", "dropped_frames", "lidar_key", "detections_key", "stamp_offset_ns",
                       "malformed_messages", "unpaired_sweeps", "end_of_stream"},
}


@pytest.mark.parametrize("cls", SOURCES, ids=lambda c: c.__name__)
def test_each_source_class_satisfies_the_protocol(cls) -> None:
    assert issubclass(cls, Source)
    returns = {name: typing.get_type_hints(getattr(cls, name))["return"] for name in ("counts", "summary", "gt_lanes")}
    assert returns["counts"] is SourceCounts
    summary = returns["summary"]
    assert issubclass(summary, SourceSummary) and summary.__dataclass_params__.frozen
    assert {f.name for f in dataclasses.fields(summary)} == SUMMARY_KEYS[summary]
    lanes = returns["gt_lanes"]
    assert lanes is type(None) or callable(getattr(lanes, "crop", None))  # agent/samples/builder.py LaneTruth


def test_a_kitti_source_reports_through_the_protocol(tmp_path) -> None:
    write_sequence(tmp_path, 3)
    source = KittiSource(AgentSection().kitti.model_copy(update={"sequence_dir": str(tmp_path)}))
    assert isinstance(source, Source)
    frames = list(source)
    source.close()
    assert source.counts() == SourceCounts(3, 0, len(frames[-1].sweep.points))
    assert source.summary().to_json() == {"source": "kitti", "frames": 3, "dropped_frames": 0,
                                          "sequence_dir": str(tmp_path)}
    assert source.timing_ms() == {} and source.gt_lanes() is None


def test_the_factory_builds_the_kitti_source_config_names(tmp_path) -> None:
    write_sequence(tmp_path / "seq", 2)
    cfg = AgentSection.model_validate({"source": "kitti", "kitti": {"sequence_dir": str(tmp_path / "seq")}})
    source = make_source(cfg, tmp_path / "run", BusConfig(), threading.Event(), None)
    assert type(source) is KittiSource and len(list(source)) == 2


@pytest.mark.timeout(60)
def test_the_factory_builds_the_zenoh_source_config_names(tmp_path) -> None:
    bus = BusConfig(hub_endpoint=f"tcp/127.0.0.1:{free_port()}")
    cfg = AgentSection.model_validate({"source": "zenoh", "robot_id": "f1"})
    source = make_source(cfg, tmp_path, bus, threading.Event(), None)
    try:
        assert type(source) is ZenohSource and source.summary().robot_id == "f1"
        assert source.counts().to_json() == {"frames": 0, "dropped": 0, "points": 0, "malformed": 0, "unpaired": 0,
                                             "late": 0}
    finally:
        source.close()


@pytest.mark.timeout(120)
def test_the_factory_builds_the_simulator_by_default(tmp_path) -> None:
    # the simulator child raises its world error in the agent: the sim source was the one built
    cfg = AgentSection.model_validate({"sim": {"world": "no-such-world", "cache_dir": str(tmp_path / "worlds")}})
    assert cfg.source == "sim"
    with pytest.raises(SensorError, match="no-such-world"):
        make_source(cfg, tmp_path, BusConfig(), threading.Event(), None)


def test_reached_marks_the_last_frame_of_the_duration() -> None:
    assert not reached(900_000_000, 1.0) and reached(1_000_000_000, 1.0) and not reached(10**12, None)


def test_the_factory_builds_the_rosbag_source_config_names(tmp_path) -> None:
    bag = write_bag(tmp_path / "bag", frames_along(make_town(seed=2), straight(8.0), 2, columns=128), "mcap", "t")
    cfg = AgentSection.model_validate({"source": "rosbag", "rosbag": {"path": str(bag)}})
    source = make_source(cfg, tmp_path / "run", BusConfig(), threading.Event(), None)
    assert type(source) is RosbagSource and len(list(source)) == 2
    assert source.summary().to_json()["lidar_topic"] == "/points" and source.gt_lanes() is None
    source.close()
