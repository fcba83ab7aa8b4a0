"""ROS messages -> our records: `sensor_msgs/PointCloud2` -> `Sweep`, `vision_msgs/Detection3DArray` -> `Detection`s.

Shared by the bag source and the live ROS 2 source (docs/architecture.md, "Contracts"); decoding is
`rosbags`' own (no ROS install). Per-point times come from the first of the fields in `TIME_FIELDS`
the cloud has: offsets from the header stamp (Ouster `t` in ns, Velodyne `time` in s) or absolute
times (Hesai `timestamp` in s); a cloud with none has all its points at the header stamp, which
turns deskewing off for it (agent/slam/odometry.py, `deskew`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from core.errors import ConfigError, SensorError
from replay.schema import Detection, Sweep

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
# sensor_msgs/PointField datatypes
POINT_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
# field name -> (seconds per unit, absolute time): the drivers' per-point time fields
TIME_FIELDS = {"t": (1e-9, False), "time": (1.0, False), "timestamp": (1.0, True)}
LABELS = ("car", "truck", "bus", "motorcycle")
LABEL_ALIASES = {"vehicle": "car", "van": "car", "motorbike": "motorcycle", "bicycle": "motorcycle"}

# vision_msgs 4.x (ROS 2 humble and later) is not among rosbags' built-in types (rosbags.typesys.stores)
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": ("vision_msgs/ObjectHypothesis hypothesis\n"
                                                 "geometry_msgs/PoseWithCovariance pose\n"),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": ("std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                    "vision_msgs/BoundingBox3D bbox\nstring id\n"),
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}


def ros_typestore(ros1: bool = False):
    """A rosbags typestore of ROS 2 humble (or ROS 1 noetic) with the vision_msgs (and tf2_msgs) types registered."""
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as e:
        raise ConfigError("ROS input needs rosbags: pip install 'dslp[ros]'") from e
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types: dict = {}
    missing = {TF_MESSAGE: "geometry_msgs/TransformStamped[] transforms\n"} if TF_MESSAGE not in store.types else {}
    for name, text in {**VISION_MSGS, **missing}.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def decode_cdr(store, blob: bytes, typename: str):
    """One CDR payload (with its encapsulation header) as a message; SensorError when it is not one."""
    from rosbags.serde import SerdeError

    try:
        return store.deserialize_cdr(blob, typename)
    except SerdeError as e:
        raise SensorError(f"not a CDR {typename}: {e}") from e


def stamp_ns(header) -> int:
    """A std_msgs/Header's stamp in ns."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def transform_matrix(translation, rotation) -> np.ndarray:
    """(4, 4) float64 from a geometry_msgs Vector3/Point and Quaternion."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([rotation.x, rotation.y, rotation.z, rotation.w]).as_matrix()
    T[:3, 3] = (translation.x, translation.y, translation.z)
    return T


@dataclass(frozen=True, slots=True)
class Cloud:
    """One decoded PointCloud2: the sweep, the frame it is in and its header stamp."""

    sweep: Sweep
    frame_id: str
    header_ns: int  # the header stamp: the key its detections carry


def fields_of(msg) -> dict[str, tuple[int, str]]:
    """{name: (offset, numpy dtype)} of a PointCloud2's fields (count 1 each)."""
    order = ">" if msg.is_bigendian else "<"
    out = {}
    for f in msg.fields:
        if f.datatype not in POINT_FIELD_DTYPES:
            raise SensorError(f"PointCloud2 field {f.name!r} has datatype {f.datatype}, not a sensor_msgs/PointField "
                              "type: republish the cloud with standard fields")
        out[f.name] = (int(f.offset), order + POINT_FIELD_DTYPES[f.datatype])
    return out


def cloud_to_sweep(msg, intensity_full_scale: float) -> Cloud:
    """A PointCloud2 as a `Sweep` of its finite returns; raises SensorError on a cloud without x, y, z.

    Args:
        intensity_full_scale: the driver's intensity that maps to 1.0 (clipped above).
    """
    fields = fields_of(msg)
    missing = {"x", "y", "z"} - fields.keys()
    if missing:
        raise SensorError(f"PointCloud2 in {msg.header.frame_id!r} has no field {sorted(missing)}: "
                          f"its fields are {sorted(fields)}")
    n = int(msg.width) * int(msg.height)
    rows = np.asarray(msg.data, np.uint8).reshape(int(msg.height), int(msg.row_step))
    raw = rows[:, : int(msg.width) * int(msg.point_step)].reshape(n, int(msg.point_step))
    dtype = np.dtype({"names": list(fields), "formats": [d for _, d in fields.values()],
                      "offsets": [o for o, _ in fields.values()], "itemsize": int(msg.point_step)})
    pts = np.ascontiguousarray(raw).view(dtype).reshape(n)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    keep = np.isfinite(xyz).all(axis=1) & (np.abs(xyz).sum(axis=1) > 0)  # no-return points: NaN or 0 (Ouster)
    pts, xyz = pts[keep], xyz[keep]
    header_ns = stamp_ns(msg.header)
    offset_s = _time_offsets_s(pts, header_ns)
    start_s = min(0.0, float(offset_s.min())) if len(offset_s) else 0.0
    end_ns = header_ns + (round(float(offset_s.max()) * 1e9) if len(offset_s) else 0)
    m = len(xyz)
    intensity = (np.clip(pts["intensity"].astype(np.float64) / intensity_full_scale, 0.0, 1.0).astype(np.float32)
                 if "intensity" in fields else np.zeros(m, np.float32))
    ring = np.clip(pts["ring"], 0, 255).astype(np.uint8) if "ring" in fields else np.zeros(m, np.uint8)
    sweep = Sweep(stamp_ns=end_ns, points=xyz, point_time_s=offset_s - start_s, intensity=intensity, ring=ring,
                  rgb=np.zeros((m, 3), np.uint8), road_prob=np.full(m, np.nan, np.float32))
    return Cloud(sweep, msg.header.frame_id, header_ns)


def _time_offsets_s(pts: np.ndarray, header_ns: int) -> np.ndarray:
    """(N,) float64 seconds of each point after the header stamp (zeros for a cloud without a time field)."""
    for name, (unit_s, absolute) in TIME_FIELDS.items():
        if name in (pts.dtype.names or ()):
            t = pts[name].astype(np.float64) * unit_s
            return t - header_ns * 1e-9 if absolute else t
    return np.zeros(len(pts))


def array_to_detections(msg, T_lidar_box: np.ndarray) -> tuple[tuple[Detection, ...], int]:
    """A Detection3DArray's vehicle boxes in the lidar frame, and how many boxes of other classes it dropped.

    Args:
        T_lidar_box: the boxes' frame (the array's header frame) in the lidar frame.
    """
    out, other = [], 0
    for det in msg.detections:
        label, score = _best_hypothesis(det.results)
        if label is None:
            other += 1
            continue
        c = det.bbox.center
        T = T_lidar_box @ transform_matrix(c.position, c.orientation)
        size = det.bbox.size
        out.append(Detection(T[:3, 3].copy(), np.array([size.x, size.y, size.z], np.float64),
                             math.atan2(T[1, 0], T[0, 0]), label,
                             float(np.clip(score, 0.0, 1.0))))
    return tuple(out), other


def _best_hypothesis(results) -> tuple[str | None, float]:
    """The best-scoring vehicle class of one box (vision_msgs 4.x `hypothesis.class_id`, 3.x and ROS 1 `id`)."""
    best: tuple[str | None, float] = (None, 0.0)
    for r in results:
        h = getattr(r, "hypothesis", r)
        name = str(getattr(h, "class_id", getattr(h, "id", ""))).lower()
        label = LABEL_ALIASES.get(name, name)
        if label in LABELS and (best[0] is None or h.score > best[1]):
            best = (label, float(h.score))
    if not results:  # a detector that sends bare boxes: vehicles at full confidence
        return "car", 1.0
    return best


class StaticTransforms:
    """Verbs: `add` the transforms of a tf2_msgs/TFMessage; `lookup` T_target_source through the tree."""

    def __init__(self) -> None:
        self._parent: dict[str, tuple[str, np.ndarray]] = {}  # child frame -> (parent frame, T_parent_child)

    def add(self, msg) -> None:
        """Keep every transform of one TFMessage (a later one for the same child replaces it)."""
        for tf in msg.transforms:
            T = transform_matrix(tf.transform.translation, tf.transform.rotation)
            self._parent[tf.child_frame_id.lstrip("/")] = (tf.header.frame_id.lstrip("/"), T)

    def frames(self) -> list[str]:
        """Every frame named, parents and children."""
        return sorted(set(self._parent) | {p for p, _ in self._parent.values()})

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """T_target_source, or None when the two frames are not in one tree."""
        root_t, T_rt = self._to_root(target.lstrip("/"))
        root_s, T_rs = self._to_root(source.lstrip("/"))
        return np.linalg.inv(T_rt) @ T_rs if root_t == root_s else None

    def _to_root(self, frame: str) -> tuple[str, np.ndarray]:
        T = np.eye(4)
        for _ in range(len(self._parent) + 1):  # a cycle ends the walk
            if frame not in self._parent:
                break
            frame, T_parent = self._parent[frame][0], self._parent[frame][1]
            T = T_parent @ T
        return frame, T
