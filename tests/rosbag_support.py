"""Simulated frames as ROS messages and bags, written with rosbags' own types and writers (no ROS install)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from scipy.spatial.transform import Rotation

from agent.sources.ros_messages import DETECTION3D_ARRAY, POINTCLOUD2, TF_MESSAGE, ros_typestore
from replay.schema import Detection, Frame

PERIOD_NS = 100_000_000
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


def cloud(store, frame: Frame, time_field: str | None, ros1: bool = False, frame_id: str = "lidar"):
    """The frame's sweep as a PointCloud2 stamped at the sweep's start (x, y, z, intensity 0-255, ring, time)."""
    sweep = frame.sweep
    header_ns = EPOCH_NS + sweep.stamp_ns - PERIOD_NS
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


def detection_array(store, frame: Frame, ros1: bool = False, frame_id: str = "lidar"):
    """The frame's boxes as a Detection3DArray with its cloud's header stamp."""
    t = store.types
    header = _header(store, EPOCH_NS + frame.sweep.stamp_ns - PERIOD_NS, frame_id, ros1)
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


def write_bag(path: Path, frames: list[Frame], storage: str, time_field: str | None, *,
              lidar_topic: str = "/points", detections_topic: str = "/detections", with_tf: bool = True) -> Path:
    """The frames as a bag: storage "sqlite3" | "mcap" (ROS 2, version 9) or "ros1" (path gets .bag)."""
    ros1 = storage == "ros1"
    store = ros_typestore(ros1=ros1)
    if ros1:
        path = path.with_suffix(".bag")
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    with writer:
        conns = {name: writer.add_connection(topic, msgtype, typestore=store) for name, topic, msgtype in (
            ("tf", "/tf_static", TF_MESSAGE), ("lidar", lidar_topic, POINTCLOUD2),
            ("detections", detections_topic, DETECTION3D_ARRAY))}
        if with_tf:
            writer.write(conns["tf"], EPOCH_NS, serialize(tf_static(store, frames[0].T_base_lidar, ros1), TF_MESSAGE))
        for f in frames:
            log_ns = EPOCH_NS + f.sweep.stamp_ns
            writer.write(conns["lidar"], log_ns, serialize(cloud(store, f, time_field, ros1), POINTCLOUD2))
            writer.write(conns["detections"], log_ns + 1_000_000,
                         serialize(detection_array(store, f, ros1), DETECTION3D_ARRAY))
    return path


def car_ahead(i: int, T_world_base: np.ndarray) -> tuple[Detection, ...]:
    """A box 15 m ahead in the next lane (lidar frame), for `frames_along(detections=...)`."""
    return (Detection(np.array([15.0, -2.5, -1.1]), np.array([4.5, 1.9, 1.6]), 0.1 + 0.01 * i, "car", 0.9),)
