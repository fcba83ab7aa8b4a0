"""Source `ros2_zenoh`: a ROS 2 robot's PointCloud2 (and Detection3DArray) topics, carried on zenoh by the bridge.

zenoh-bridge-ros2dds puts each ROS 2 topic on the key of its name without the leading slash (after the
bridge's `namespace`, if it has one), the payload the DDS sample's CDR bytes; for each publisher it
routes it declares the liveliness token `@ros2_lv/<zid>/MP/<key>/<type>/<qos>` with `/` written as `§`
(zenoh-plugin-ros2dds, liveliness_mgt.rs). The tokens give the topics and types on offer, so a topic that
is missing or of the wrong type fails at start with the list, and the lidar route's token going ends the
stream. Payloads are decoded with rosbags' CDR deserialiser (no ROS install); clouds and detection
arrays are paired by header stamp as the `zenoh` source pairs its records (agent/sources/pairing.py).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np
import zenoh
from pydantic import Field

from agent.sources.base import SourceCounts, SourceSummary
from agent.sources.inbox import DETECTIONS, LIDAR, Inbox
from agent.sources.pairing import StampPairer
from agent.sources.ros_messages import (
    DETECTION3D_ARRAY,
    POINTCLOUD2,
    array_to_detections,
    cloud_to_sweep,
    decode_cdr,
    ros_typestore,
    stamp_ns,
)
from agent.sources.rosbag import pick_topic
from agent.sources.zenoh import lidar_mount
from core.bus import open_session
from core.config import BusConfig, Section
from core.errors import SensorError
from replay.schema import Detections, Frame, Sweep

log = logging.getLogger(__name__)

POLL_S = 0.05
TOKEN_PREFIX = "@ros2_lv/*/MP"
SLASH = "§"  # the bridge's stand-in for "/" inside one key chunk
DISCOVERY_TIMEOUT_S = 2.0
END_GRACE_S = 0.5


class Ros2ZenohConfig(Section):
    """`[agent.ros2_zenoh]`: ROS 2 topics on zenoh through zenoh-bridge-ros2dds (the bridge joins `[bus]`)."""

    lidar_topic: str = "/points"  # sensor_msgs/PointCloud2
    detections_topic: str = ""  # vision_msgs/Detection3DArray; "" = none
    namespace: str = ""  # the bridge's `namespace` setting, if it has one
    queue_frames: int = Field(8, ge=1)  # clouds waiting to be taken; more are dropped
    detections_wait_s: float = Field(0.5, ge=0)  # a cloud's wait for its detections
    idle_timeout_s: float = Field(10.0, gt=0)  # silence that ends the stream
    start_timeout_s: float = Field(0.0, ge=0)  # no cloud within this long is an error; 0 = wait forever
    intensity_full_scale: float = Field(255.0, gt=0)  # the driver's intensity read as 1.0
    lidar_mount_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.9)  # T_base_lidar translation
    lidar_mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # its rotation, extrinsic x-y-z


@dataclass(frozen=True, slots=True)
class Ros2ZenohSummary(SourceSummary):
    """The summary.json entries of a ROS 2 robot's stream."""

    lidar_key: str
    detections_key: str
    stamp_offset_ns: int  # add to a run stamp for the robot's clock
    malformed_messages: int
    unpaired_sweeps: int
    end_of_stream: str


@dataclass
class _Stats:
    frames: int = 0
    points_last: int = 0
    malformed: int = 0
    offset_ns: int | None = None
    end: str = ""
    end_offset_ns: dict[int, int] = field(default_factory=dict)  # header stamp -> end-of-sweep offset


def topic_key(topic: str, namespace: str = "") -> str:
    """The bridge's zenoh key of a ROS 2 topic: its name without the leading slash, after the namespace."""
    return "/".join(p.strip("/") for p in (namespace, topic) if p.strip("/"))


def offered_topics(session: zenoh.Session, namespace: str = "") -> dict[str, str]:
    """{"/topic": type} of the ROS 2 publishers the bridges on the bus route now (their liveliness tokens)."""
    out = {}
    prefix = topic_key("", namespace)
    for reply in session.liveliness().get(f"{TOKEN_PREFIX}/**", timeout=DISCOVERY_TIMEOUT_S):
        if reply.ok is None:
            continue
        parts = str(reply.ok.key_expr).split("/")
        if len(parts) < 6:
            continue
        ke, typ = parts[3].replace(SLASH, "/"), parts[4].replace(SLASH, "/")
        if prefix and not ke.startswith(prefix + "/"):
            continue
        out["/" + ke[len(prefix) + 1 if prefix else 0:]] = typ
    return out


class Ros2ZenohSource:
    """A `Source`: iterate the clouds a ROS 2 robot publishes through the bridge, until its stream ends."""

    def __init__(self, cfg: Ros2ZenohConfig, bus: BusConfig, stop: threading.Event) -> None:
        self._cfg, self._stop = cfg, stop
        self._store = ros_typestore()
        self.T_base_lidar = lidar_mount(cfg)
        self._keys = {LIDAR: topic_key(cfg.lidar_topic, cfg.namespace)}
        if cfg.detections_topic:
            self._keys[DETECTIONS] = topic_key(cfg.detections_topic, cfg.namespace)
        self._stats = _Stats()
        self._pairer = StampPairer(cfg.detections_wait_s if cfg.detections_topic else 0.0)
        self._inbox = Inbox(cfg.queue_frames)
        self._publisher = "unseen"  # the lidar route's liveliness token: "unseen" | "alive" | "gone"
        self._session = open_session(bus)
        try:
            self._check_topics()
        except SensorError:
            self._session.close()
            raise
        self._subs = [self._session.declare_subscriber(k, self._inbox.callback(kind)) for kind, k in self._keys.items()]
        token = f"{TOKEN_PREFIX}/{self._keys[LIDAR].replace('/', SLASH)}/**"
        self._alive = self._session.liveliness().declare_subscriber(token, self._on_token, history=True)
        log.info("ros2_zenoh source: waiting for %s", ", ".join(self._keys.values()))

    def __iter__(self) -> Iterator[Frame]:
        idle_since = time.monotonic()
        while not self._stop.is_set():
            item = self._inbox.take(POLL_S)
            now = time.monotonic()
            if item is not None:
                self._accept(*item, now)
                idle_since = now
            for sweep, detections in self._pairer.pop(now):
                yield self._take(sweep, detections)
            if item is None and self._ended(time.monotonic() - idle_since):
                for sweep, detections in self._pairer.pop(math.inf):
                    yield self._take(sweep, detections)
                return

    def counts(self) -> SourceCounts:
        """Frames taken, clouds dropped, the last frame's points; messages refused, clouds unpaired."""
        extra = {"malformed": self._stats.malformed, "unpaired": self._pairer.stats.unpaired}
        return SourceCounts(self._stats.frames, self._inbox.dropped[LIDAR], self._stats.points_last, extra)

    def summary(self) -> Ros2ZenohSummary:
        """The keys, what the stream brought and refused, and why it ended."""
        s = self._stats
        return Ros2ZenohSummary("ros2_zenoh", s.frames, self._inbox.dropped[LIDAR], self._keys[LIDAR],
                                self._keys.get(DETECTIONS, ""), s.offset_ns or 0, s.malformed,
                                self._pairer.stats.unpaired, s.end)

    def timing_ms(self) -> Mapping[str, float]:
        """No stage times: the robot's own are not on the bus."""
        return {}

    def gt_lanes(self) -> None:
        """None: a real robot has no ground-truth lanes."""
        return None

    def close(self) -> None:
        """Undeclare everything and close the session."""
        self._session.close()

    def _check_topics(self) -> None:
        """Fail at start when the bridges offer topics but not ours (or ours with another type)."""
        offered = offered_topics(self._session, self._cfg.namespace)
        if not offered:
            log.info("no ROS 2 publisher on the bus yet: waiting for %s", self._cfg.lidar_topic)
            return
        pick_topic(offered, self._cfg.lidar_topic, POINTCLOUD2, "lidar", required=True)
        if self._cfg.detections_topic:
            pick_topic(offered, self._cfg.detections_topic, DETECTION3D_ARRAY, "detections", required=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        # on a zenoh thread: one assignment
        self._publisher = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"

    def _accept(self, kind: str, blob: bytes, now_s: float) -> None:
        """Decode one CDR message; a bad one is counted, logged and dropped."""
        if self._publisher == "unseen":
            self._publisher = "alive"  # a route seen before its token
        try:
            if kind == LIDAR:
                cloud = cloud_to_sweep(decode_cdr(self._store, blob, POINTCLOUD2), self._cfg.intensity_full_scale)
                self._stats.end_offset_ns[cloud.header_ns] = cloud.sweep.stamp_ns - cloud.header_ns
                # paired by header stamp, which the detector copies from the cloud
                self._pairer.add_sweep(dataclasses.replace(cloud.sweep, stamp_ns=cloud.header_ns), now_s)
            else:
                msg = decode_cdr(self._store, blob, DETECTION3D_ARRAY)
                boxes, _ = array_to_detections(msg, np.eye(4))
                self._pairer.add_detections(Detections(stamp_ns(msg.header), boxes))
        except (SensorError, ValueError) as e:  # ValueError: a cloud whose sizes disagree
            self._stats.malformed += 1
            log.warning("malformed message on %s dropped (%d so far): %s", self._keys[kind], self._stats.malformed, e)

    def _ended(self, idle_s: float) -> bool:
        if self._publisher == "unseen":
            if self._cfg.start_timeout_s and idle_s >= self._cfg.start_timeout_s:
                offered = offered_topics(self._session, self._cfg.namespace)
                raise SensorError(f"nothing on {self._keys[LIDAR]} for {self._cfg.start_timeout_s:g} s; the bus "
                                  f"offers {offered or 'no ROS 2 topics'}: start zenoh-bridge-ros2dds on the robot "
                                  "with the same [bus], or set [agent.ros2_zenoh] lidar_topic")
            return False
        if self._publisher == "gone" and idle_s >= END_GRACE_S:
            self._stats.end = "publisher left"
        elif idle_s >= self._cfg.idle_timeout_s:
            self._stats.end = f"no cloud for {self._cfg.idle_timeout_s:g} s"
        else:
            return False
        log.info("ros2_zenoh source: stream ended (%s) after %d frames", self._stats.end, self._stats.frames)
        return True

    def _take(self, keyed: Sweep, detections: Detections | None) -> Frame:
        """The next frame, its stamps rebased to the first cloud's header stamp."""
        header_ns = keyed.stamp_ns
        if self._stats.offset_ns is None:
            self._stats.offset_ns = header_ns
        end_ns = header_ns + self._stats.end_offset_ns.pop(header_ns) - self._stats.offset_ns
        sweep = dataclasses.replace(keyed, stamp_ns=end_ns)
        frame = Frame(self._stats.frames, end_ns, sweep, detections.boxes if detections is not None else (),
                      self.T_base_lidar)
        self._stats.frames += 1
        self._stats.points_last = len(sweep.points)
        return frame
