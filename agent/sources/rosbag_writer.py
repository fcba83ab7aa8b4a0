"""Write frames as a ROS bag, the topics `agent/sources/rosbag.py` reads, with rosbags' own types and writers.

For turning simulated drives into bags (tools/bag_from_sim.py) and for tests; no ROS install is needed.
Each frame becomes a `sensor_msgs/PointCloud2` on the lidar topic (x, y, z, intensity 0-255, ring and a
per-point time field, stamped at the sweep's start) and a `vision_msgs/Detection3DArray` with the same
header stamp; the first frame's lidar mount goes on `/tf_static` as base_link -> lidar. Stamps are wall
clock: sensor time plus `EPOCH_NS`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from agent.sources.ros_messages import DETECTION3D_ARRAY, POINTCLOUD2, TF_MESSAGE, ros_typestore
from core.errors import ConfigError
from replay.schema import Frame

log = logging.getLogger(__name__)

PERIOD_NS = 100_000_000  # one sweep at 10 Hz
STORAGES = ("mcap", "sqlite3", "ros1")
# time field -> (PointField datatype, numpy dtype, value of an offset in s from the header stamp)
TIME_FIELDS = {
    "t": (6, "<u4", lambda off_s, header_s: np.rint(off_s * 1e9)),  # Ouster: ns after the header stamp
    "time": (7, "<f4", lambda off_s, header_s: off_s),  # Velodyne: s after the header stamp
    "timestamp": (8, "<f8", lambda off_s, header_s: header_s + off_s),  # Hesai: absolute s
}
EPOCH_NS = 1_700_000_000 * 10**9  # bag clocks are wall clocks


def _header(store, stamp_ns: int, frame_id: str, ros1: bool):
    time = store.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header = store.types["std_msgs/msg/Header"]
    return header(seq=0, stamp=time, frame_id=frame_id) if ros1 else header(stamp=time, frame_id=frame_id)


def cloud(store, frame: Frame, time_field: str | None, ros1: bool = False, frame_id: str = "lidar",
          period_ns: int = PERIOD_NS):
    """The frame's sweep as a PointCloud2 stamped at the sweep's start (x, y, z, intensity 0-255, ring, time)."""
    sweep = frame.sweep
    header_ns = EPOCH_NS + sweep.stamp_ns - period_ns
    names, formats, datatypes = ["x", "y", "z", "intensity", "ring"], ["<f4"] * 4 + ["<u2"], [7, 7, 7, 7, 4]
    if time_field is not None:
        datatype, dtype, _ = TIME_FIELDS[time_field]
        names, formats, datatypes = [*names, time_field], [*formats, dtype], [*datatypes, datatype]
    rec = np.zeros(len(sweep.points), np.dtype({"names": names, "formats": formats}))
    for i, axis in enumerate("xyz"):
        rec[axis] = sweep.points[:, i]
    rec["intensity"] = sweep.intensity * 255.0
    rec["ring"] = sweep.ring
    if time_field is not None:
        rec[time_field] = TIME_FIELDS[time_field][2](sweep.point_time_s, header_ns * 1e-9)
    field = store.types["sensor_msgs/msg/PointField"]
    fields = [field(name=n, offset=rec.dtype.fields[n][1], datatype=d, count=1)
              for n, d in zip(names, datatypes, strict=True)]
    return store.types[POINTCLOUD2](
        header=_header(store, header_ns, frame_id, ros1), height=1, width=len(rec), fields=fields,
        is_bigendian=False, point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * len(rec),
        data=rec.view(np.uint8).reshape(-1), is_dense=True)


def detection_array(store, frame: Frame, ros1: bool = False, frame_id: str = "lidar", period_ns: int = PERIOD_NS):
    """The frame's boxes as a Detection3DArray with its cloud's header stamp."""
    t = store.types
    header = _header(store, EPOCH_NS + frame.sweep.stamp_ns - period_ns, frame_id, ros1)
    dets = []
    for d in frame.detections:
        q = Rotation.from_euler("z", d.yaw_rad).as_quat()
        pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=d.center_m[0], y=d.center_m[1],
                                                                                z=d.center_m[2]),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2],
                                                                                         w=q[3]))
        size = t["geometry_msgs/msg/Vector3"](x=d.size_m[0], y=d.size_m[1], z=d.size_m[2])
        hyp = t["vision_msgs/msg/ObjectHypothesisWithPose"](
            hypothesis=t["vision_msgs/msg/ObjectHypothesis"](class_id=d.label, score=d.score),
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)))
        dets.append(t["vision_msgs/msg/Detection3D"](header=header, results=[hyp],
                                                     bbox=t["vision_msgs/msg/BoundingBox3D"](center=pose, size=size),
                                                     id=""))
    return t[DETECTION3D_ARRAY](header=header, detections=dets)


def tf_static(store, T_base_lidar: np.ndarray, ros1: bool = False):
    """A TFMessage with base_link -> lidar."""
    t = store.types
    q = Rotation.from_matrix(T_base_lidar[:3, :3]).as_quat()
    tf = t["geometry_msgs/msg/Transform"](
        translation=t["geometry_msgs/msg/Vector3"](x=T_base_lidar[0, 3], y=T_base_lidar[1, 3], z=T_base_lidar[2, 3]),
        rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    stamped = t["geometry_msgs/msg/TransformStamped"](header=_header(store, EPOCH_NS, "base_link", ros1),
                                                      child_frame_id="lidar", transform=tf)
    return t[TF_MESSAGE](transforms=[stamped])


def _open(path: Path, storage: str):
    """rosbags' writer for `storage`, opened; the import waits until here, rosbags being the `[ros]` extra."""
    if storage == "ros1":
        from rosbags.rosbag1 import Writer as Writer1
        writer = Writer1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2
        writer = Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap"
                         else StoragePlugin.SQLITE3)
    writer.open()
    return writer


class RosbagWriter:
    """Append frames one by one to a new bag; `close()` finishes it. Also a context manager."""

    def __init__(self, path: Path, storage: str = "mcap", time_field: str | None = "t", *,
                 lidar_topic: str = "/points", detections_topic: str = "/detections", with_tf: bool = True,
                 period_ns: int = PERIOD_NS) -> None:
        """Args:
        path: the bag to create: a ROS 2 bag directory, or for storage "ros1" a file that gets the suffix .bag.
        storage: "mcap" | "sqlite3" (ROS 2, bag version 9) or "ros1".
        time_field: the clouds' per-point time field, a key of `TIME_FIELDS`; None: no per-point times.
        with_tf: put the first frame's lidar mount on /tf_static.
        period_ns: one sweep's duration; a cloud's header stamp is its sweep's start.
        """
        if storage not in STORAGES:
            raise ConfigError(f"bag storage {storage!r}: one of {', '.join(STORAGES)}")
        if time_field is not None and time_field not in TIME_FIELDS:
            raise ConfigError(f"cloud time field {time_field!r}: one of {', '.join(TIME_FIELDS)} or none")
        self._ros1, self._time_field, self._with_tf, self._period_ns = storage == "ros1", time_field, with_tf, period_ns
        self._store = ros_typestore(ros1=self._ros1)
        self._serialize = self._store.serialize_ros1 if self._ros1 else self._store.serialize_cdr
        self.path = Path(path).with_suffix(".bag") if self._ros1 else Path(path)
        self._writer = _open(self.path, storage)
        topics = (("tf", "/tf_static", TF_MESSAGE), ("lidar", lidar_topic, POINTCLOUD2),
                  ("detections", detections_topic, DETECTION3D_ARRAY))
        self._conns = {name: self._writer.add_connection(topic, msgtype, typestore=self._store)
                       for name, topic, msgtype in topics}
        self._frames = 0

    def __len__(self) -> int:
        return self._frames

    def __enter__(self) -> RosbagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, frame: Frame) -> None:
        """One frame: its cloud at the end-of-sweep time, its detections 1 ms later (and first the mount)."""
        if self._with_tf and self._frames == 0:
            self._put("tf", EPOCH_NS, tf_static(self._store, frame.T_base_lidar, self._ros1), TF_MESSAGE)
        log_ns = EPOCH_NS + frame.sweep.stamp_ns
        self._put("lidar", log_ns, cloud(self._store, frame, self._time_field, self._ros1,
                                         period_ns=self._period_ns), POINTCLOUD2)
        self._put("detections", log_ns + 1_000_000,
                  detection_array(self._store, frame, self._ros1, period_ns=self._period_ns), DETECTION3D_ARRAY)
        self._frames += 1

    def close(self) -> None:
        """Finish the bag (its index and metadata)."""
        self._writer.close()
        log.info("bag %s: %d frames", self.path, self._frames)

    def _put(self, conn: str, log_ns: int, msg, msgtype: str) -> None:
        self._writer.write(self._conns[conn], log_ns, self._serialize(msg, msgtype))


def write_bag(path: Path, frames: list[Frame], storage: str, time_field: str | None, *,
              lidar_topic: str = "/points", detections_topic: str = "/detections", with_tf: bool = True) -> Path:
    """The frames as a bag: storage "sqlite3" | "mcap" (ROS 2, version 9) or "ros1" (path gets .bag)."""
    with RosbagWriter(path, storage, time_field, lidar_topic=lidar_topic, detections_topic=detections_topic,
                      with_tf=with_tf) as writer:
        for f in frames:
            writer.write(f)
    return writer.path
