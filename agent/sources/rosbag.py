"""Source `rosbag`: the lidar sweeps (and detections) of a ROS 2 bag (sqlite3 or MCAP) or a ROS 1 bag.

Read with `rosbags`' AnyReader, so no ROS install is needed. The lidar topic carries
`sensor_msgs/PointCloud2`, the optional detections topic `vision_msgs/Detection3DArray` stamped with
their cloud's header stamp; the lidar mount is the `/tf_static` chain from `base_frame` to the cloud's
frame, or `[agent.rosbag] lidar_mount_*` when the bag has no such chain. A topic left empty is the
bag's only topic of its type; a missing or ambiguous one fails at start with the bag's topics listed.
Stamps are rebased to the first cloud's header stamp, so a run's sensor time starts at 0 as with the
other sources; `stamp_offset_ns` in summary.json maps them back to the bag's clock.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field

from agent.sources.base import SourceCounts, SourceSummary
from agent.sources.ros_messages import (
    DETECTION3D_ARRAY,
    POINTCLOUD2,
    TF_MESSAGE,
    StaticTransforms,
    array_to_detections,
    cloud_to_sweep,
    ros_typestore,
    stamp_ns,
)
from agent.sources.zenoh import lidar_mount
from core.config import Section
from core.errors import ConfigError, SensorError
from replay.schema import Detection, Frame, Sweep

log = logging.getLogger(__name__)

TF_STATIC = "/tf_static"


class RosbagConfig(Section):
    """`[agent.rosbag]`: a recorded bag (`dslp-agent run --bag PATH` sets `path`)."""

    path: str = ""  # a ROS 2 bag directory (or its .db3 / .mcap file), or a ROS 1 .bag file
    lidar_topic: str = ""  # sensor_msgs/PointCloud2; "" = the bag's only one
    detections_topic: str = ""  # vision_msgs/Detection3DArray; "" = the bag's only one, if any
    base_frame: str = "base_link"  # the robot base in /tf_static
    intensity_full_scale: float = Field(255.0, gt=0)  # the driver's intensity read as 1.0 (Velodyne, Hesai: 255)
    lidar_mount_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.9)  # T_base_lidar without /tf_static
    lidar_mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # its rotation, extrinsic x-y-z


@dataclass(frozen=True, slots=True)
class RosbagSummary(SourceSummary):
    """The summary.json entries of a bag."""

    bag: str
    lidar_topic: str
    detections_topic: str  # "" when the run had none
    lidar_frame: str
    lidar_mount: str  # "tf_static" | "config"
    stamp_offset_ns: int  # add to a run stamp for the bag's clock
    detections: int  # boxes handed on
    other_class_boxes: int  # boxes of classes that are not vehicles, dropped


@dataclass
class _Stats:
    frames: int = 0
    dropped: int = 0  # clouds not newer than the last, or empty
    points_last: int = 0
    boxes: int = 0
    other: int = 0
    frame_id: str = ""
    mount: str = ""
    offset_ns: int = 0
    by_header: dict[int, object] = field(default_factory=dict)  # header stamp -> Detection3DArray


def topic_table(topics: Mapping[str, str]) -> str:
    """'/a (type), /b (type)': what a bag or a bus carries, for error messages."""
    return ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "no topics"


def pick_topic(topics: Mapping[str, str], wanted: str, msgtype: str, what: str, required: bool) -> str:
    """The topic named (checked against its type), or the only one of `msgtype`; "" for an absent optional one."""
    if wanted:
        if topics.get(wanted) == msgtype:
            return wanted
        found = f"has type {topics[wanted]}" if wanted in topics else "is not there"
        raise SensorError(f"{what} topic {wanted!r} {found}; the source carries {topic_table(topics)}: "
                          f"name a {msgtype} topic")
    of_type = sorted(t for t, m in topics.items() if m == msgtype)
    if len(of_type) == 1:
        return of_type[0]
    if not of_type and not required:
        return ""
    many = f"{len(of_type)} {msgtype} topics" if of_type else f"no {msgtype} topic"
    raise SensorError(f"{many}; the source carries {topic_table(topics)}: name the {what} topic "
                      f"(--{what}-topic)")


class RosbagSource:
    """A `Source` (agent/sources/base.py): iterate the bag's clouds as `Frame`s, in order."""

    def __init__(self, cfg: RosbagConfig) -> None:
        try:
            from rosbags.highlevel import AnyReader, AnyReaderError
        except ImportError as e:
            raise ConfigError("reading bags needs rosbags: pip install 'dslp[ros]'") from e
        if not cfg.path:
            raise ConfigError("no bag: pass --bag PATH (or set [agent.rosbag] path)")
        self._cfg = cfg
        path = Path(cfg.path)
        if path.is_file() and path.suffix in (".db3", ".mcap"):
            path = path.parent  # a ROS 2 bag is its directory (metadata.yaml beside the storage files)
        try:
            self._reader = AnyReader([path], default_typestore=ros_typestore())
            self._reader.open()
        except (AnyReaderError, FileNotFoundError) as e:
            raise SensorError(f"cannot open the bag {cfg.path}: {e}; point --bag at a ROS 2 bag directory or a "
                              "ROS 1 .bag file") from e
        topics = {t: info.msgtype for t, info in self._reader.topics.items()}
        self.lidar_topic = pick_topic(topics, cfg.lidar_topic, POINTCLOUD2, "lidar", required=True)
        self.detections_topic = pick_topic(topics, cfg.detections_topic, DETECTION3D_ARRAY, "detections",
                                           required=False)
        self._stats = _Stats()
        self.T_base_lidar = lidar_mount(cfg)  # until the first cloud names its frame in /tf_static
        self._tf = StaticTransforms()
        for conn, _, raw in self._messages(TF_STATIC):
            if conn.msgtype == TF_MESSAGE:
                self._tf.add(self._reader.deserialize(raw, conn.msgtype))
        for conn, _, raw in self._messages(self.detections_topic):
            msg = self._reader.deserialize(raw, conn.msgtype)
            self._stats.by_header[stamp_ns(msg.header)] = msg
        log.info("bag %s: lidar %s (%d messages), detections %s (%d)", cfg.path, self.lidar_topic,
                 self._reader.topics[self.lidar_topic].msgcount, self.detections_topic or "none",
                 len(self._stats.by_header))

    def __iter__(self) -> Iterator[Frame]:
        last_ns = -1
        for conn, _, raw in self._messages(self.lidar_topic):
            cloud = cloud_to_sweep(self._reader.deserialize(raw, conn.msgtype), self._cfg.intensity_full_scale)
            if not self._stats.frame_id:
                self._first_cloud(cloud.frame_id, cloud.header_ns)
            sweep = _rebased(cloud.sweep, self._stats.offset_ns)
            if sweep.stamp_ns <= last_ns or not len(sweep.points):
                self._stats.dropped += 1
                log.warning("cloud at %d ns dropped: empty or not newer than the last", cloud.header_ns)
                continue
            last_ns = sweep.stamp_ns
            frame = Frame(self._stats.frames, sweep.stamp_ns, sweep, self._detections(cloud.header_ns, cloud.frame_id),
                          self.T_base_lidar)
            self._stats.frames += 1
            self._stats.points_last = len(sweep.points)
            yield frame

    def close(self) -> None:
        """Close the bag's files."""
        self._reader.close()

    def counts(self) -> SourceCounts:
        """Frames read, clouds dropped, the last frame's points; boxes handed on and of other classes."""
        s = self._stats
        return SourceCounts(s.frames, s.dropped, s.points_last, {"detections": s.boxes, "other_class_boxes": s.other})

    def summary(self) -> RosbagSummary:
        """The bag, its topics and lidar mount, and what was read."""
        s = self._stats
        return RosbagSummary("rosbag", s.frames, s.dropped, self._cfg.path, self.lidar_topic, self.detections_topic,
                             s.frame_id, s.mount, s.offset_ns, s.boxes, s.other)

    def timing_ms(self) -> Mapping[str, float]:
        """No stage times: a cloud is one read from the bag."""
        return {}

    def gt_lanes(self) -> None:
        """None: a bag has no ground-truth lanes."""
        return None

    def _messages(self, topic: str) -> Iterator:
        conns = [c for c in self._reader.connections if c.topic == topic]
        return self._reader.messages(connections=conns) if conns else iter(())

    def _first_cloud(self, frame_id: str, header_ns: int) -> None:
        """The lidar mount from /tf_static (or config) and the stamp offset, from the first cloud."""
        self._stats.frame_id, self._stats.offset_ns = frame_id, header_ns
        T = self._tf.lookup(self._cfg.base_frame, frame_id)
        if T is None and self._tf.frames():
            raise SensorError(f"/tf_static has no chain from {self._cfg.base_frame!r} to the cloud's frame "
                              f"{frame_id!r}; its frames are {self._tf.frames()}: set [agent.rosbag] base_frame")
        self._stats.mount = "config" if T is None else "tf_static"
        self.T_base_lidar = lidar_mount(self._cfg) if T is None else T
        log.info("lidar frame %r, mount from %s: xyz %s m", frame_id, self._stats.mount,
                 np.round(self.T_base_lidar[:3, 3], 3).tolist())

    def _detections(self, header_ns: int, lidar_frame: str) -> tuple[Detection, ...]:
        msg = self._stats.by_header.pop(header_ns, None)
        if msg is None:
            return ()
        box_frame = msg.header.frame_id or lidar_frame
        T_lidar_box = self._tf.lookup(lidar_frame, box_frame) if box_frame != lidar_frame else np.eye(4)
        if T_lidar_box is None:
            raise SensorError(f"detections in {box_frame!r} but /tf_static has no chain to the lidar frame "
                              f"{lidar_frame!r}: publish the boxes in the lidar frame or record /tf_static")
        boxes, other = array_to_detections(msg, T_lidar_box)
        self._stats.boxes += len(boxes)
        self._stats.other += other
        return boxes


def _rebased(sweep: Sweep, offset_ns: int) -> Sweep:
    return Sweep(sweep.stamp_ns - offset_ns, sweep.points, sweep.point_time_s, sweep.intensity, sweep.ring,
                 sweep.rgb, sweep.road_prob)
