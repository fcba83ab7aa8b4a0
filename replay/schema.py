"""Every record that crosses a process boundary, and the key expressions they travel on.

Records are frozen dataclasses whose array fields are annotated with `Array(dtype, shape)`;
`replay/codec.py` is the only serialiser and checks every array against its annotation. Poses are
`(4, 4) float64` named after the frames they map (`T_world_base` takes base points to the world).
Bump `SCHEMA_VERSION` whenever a field changes meaning, type or shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

SCHEMA_VERSION = 3  # 3: nine BEV layers, the lidar's four after the camera's five (docs/method.md §2)
# the stored BEV layers in order (docs/method.md §2): the camera's r, eps, R, G, B, then the lidar's
LAYERS = ("r", "eps", "R", "G", "B", "ground", "intensity", "height", "density")


@dataclass(frozen=True, slots=True)
class Array:
    """Annotation of an ndarray field: its exact dtype and shape (None = any length on that axis)."""

    dtype: str
    shape: tuple[int | None, ...]


@dataclass(frozen=True, slots=True)
class Sweep:
    """One lidar revolution; each point in the lidar frame at its own firing time (not deskewed)."""

    stamp_ns: int  # end-of-sweep time; kiss-icp deskews to it
    points: Annotated[np.ndarray, Array("float64", (None, 3))]  # (N, 3) m, lidar frame at firing time
    point_time_s: Annotated[np.ndarray, Array("float64", (None,))]  # (N,) s since sweep start
    intensity: Annotated[np.ndarray, Array("float32", (None,))]  # (N,) 0..1
    ring: Annotated[np.ndarray, Array("uint8", (None,))]  # (N,) beam index, 0 = lowest
    rgb: Annotated[np.ndarray, Array("uint8", (None, 3))]  # (N, 3) camera colour; 0 where no camera sees it
    road_prob: Annotated[np.ndarray, Array("float32", (None,))]  # (N,) segmenter P(road); NaN where unseen


@dataclass(frozen=True, slots=True)
class Detection:
    """One 3D box from the detector: no identity, the tracker assigns those."""

    center_m: Annotated[np.ndarray, Array("float64", (3,))]  # box centre, lidar frame at stamp_ns
    size_m: Annotated[np.ndarray, Array("float64", (3,))]  # length, width, height
    yaw_rad: float  # lidar frame, CCW from +x
    label: str  # "car" | "truck" | "bus" | "motorcycle"
    score: float  # 0..1


@dataclass(frozen=True, slots=True)
class SimTruth:
    """Simulation ground truth of one frame, for evaluation only (never for training)."""

    T_world_base: Annotated[np.ndarray, Array("float64", (4, 4))]  # ego base pose at stamp_ns
    vehicle_ids: tuple[str, ...]  # other vehicles in the world, moving or parked
    vehicle_pose: Annotated[np.ndarray, Array("float64", (None, 3))]  # (K, 3) world x, y (m), yaw (rad)


@dataclass(frozen=True, slots=True)
class Detections:
    """The detector's boxes of one sweep (`dslp/<robot>/sensors/detections`), matched to the sweep by stamp."""

    stamp_ns: int  # the sweep's end-of-sweep time (Sweep.stamp_ns)
    boxes: tuple[Detection, ...]
    truth: SimTruth | None = None  # simulated robots only (tools/publish_sim.py): evaluation, never training


@dataclass(frozen=True, slots=True)
class Frame:
    """What a source yields: one sweep, its detections, the lidar mount and (sim only) ground truth."""

    seq: int  # frame counter of the source, from 0
    stamp_ns: int  # end-of-sweep time
    sweep: Sweep
    detections: tuple[Detection, ...]
    T_base_lidar: Annotated[np.ndarray, Array("float64", (4, 4))]  # lidar mount on the robot base
    truth: SimTruth | None = None


@dataclass(frozen=True, slots=True)
class Pose:
    """A robot pose in the run's world frame (the robot's first pose)."""

    stamp_ns: int
    T_world_base: Annotated[np.ndarray, Array("float64", (4, 4))]


@dataclass(frozen=True, slots=True)
class Trajectory:
    """A tracked agent's path inside one sample, in the sample's metric frame (docs/method.md §1)."""

    track_id: int  # tracker id; -1 is the ego
    label: str  # "ego" | "car" | "truck" | "bus" | "motorcycle"
    xy_m: Annotated[np.ndarray, Array("float32", (None, 2))]  # (K, 2) x right, y = ego heading at t_s
    t_s: Annotated[np.ndarray, Array("float32", (None,))]  # (K,) seconds relative to the sample time
    heading_rad: Annotated[np.ndarray, Array("float32", (None,))]  # (K,) CCW from +x of the sample frame


@dataclass(frozen=True, slots=True)
class LanePolyline:
    """A ground-truth lane centreline inside one sample (simulation only): for evaluation, never a label."""

    lane_id: str  # the simulator's lane id
    xy_m: Annotated[np.ndarray, Array("float32", (None, 2))]  # (K, 2) sample metric frame, driving direction
    successors: tuple[str, ...] = ()  # lane ids a vehicle may enter next


@dataclass(frozen=True, slots=True)
class Sample:
    """One training sample: present and full BEV crops around the ego at t_s, and the trajectories."""

    robot_id: str
    seq: int  # per-robot sample counter; (robot_id, seq) is the replay key
    stamp_ns: int  # sample time t_s
    region: str  # spatial region key, for held-out splits and eviction
    resolution_m: float  # m/px
    T_world_sample: Annotated[np.ndarray, Array("float64", (4, 4))]  # sample frame in the world
    present: Annotated[np.ndarray, Array("uint8", (9, None, None))]  # (9, N, N) LAYERS x 255, seen up to t_s
    full: Annotated[np.ndarray, Array("uint8", (9, None, None))]  # (9, N, N) x 255, past and future window
    present_count: Annotated[np.ndarray, Array("uint8", (None, None))]  # (N, N) lidar points per cell, saturating
    full_count: Annotated[np.ndarray, Array("uint8", (None, None))]  # (N, N)
    static_vehicles: Annotated[np.ndarray, Array("uint8", (None, None))]  # (N, N) P(static vehicle) x 255
    trajectories: tuple[Trajectory, ...]
    gt_lanes: tuple[LanePolyline, ...] = ()  # sim only; evaluation, never a training label


@dataclass(frozen=True, slots=True)
class Ack:
    """The replay daemon's receipt to one robot: these of its samples are committed to the store."""

    robot_id: str
    seqs: Annotated[np.ndarray, Array("int64", (None,))]  # (K,) Sample.seq values stored (or already there)


@dataclass(frozen=True, slots=True)
class Field:
    """The latest DSLP field of one robot (`dslp/<robot>/field`), heading-up around its pose (docs/method.md §1, 5)."""

    stamp_ns: int  # time of the frame the field was inferred on
    T_world_sample: Annotated[np.ndarray, Array("float64", (4, 4))]  # the field's sample frame in the world
    resolution_m: float  # m/px
    model_version: str  # weights version that produced it; "" for an untrained model
    slp: Annotated[np.ndarray, Array("uint8", (None, None))]  # (N, N) soft lane probability x 255
    dp: Annotated[np.ndarray, Array("uint8", (None, None, None))]  # (M, N, N) direction pmf x 255, sample frame


def region_of(frame: str, x_m: float, y_m: float, size_m: float) -> str:
    """A sample's region key: its run's world frame and the `size_m` cell its pose lies in, e.g. "run120/3_-1".

    A run's world frame is its robot's first pose (docs/architecture.md), so the same cell of two runs
    is two places; `frame` names the run.
    """
    return f"{frame}/{int(np.floor(x_m / size_m))}_{int(np.floor(y_m / size_m))}"


def region_frame(region: str) -> str:
    """The world frame a region key names ("" for keys without one, which stores wrote one frame per robot)."""
    return region.rpartition("/")[0]


def to_unit_u8(x: np.ndarray) -> np.ndarray:
    """Values in [0, 1] as uint8 k/255 (how samples store BEV layers)."""
    return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def from_unit_u8(q: np.ndarray) -> np.ndarray:
    """uint8 k/255 back to float32 in [0, 1]."""
    return q.astype(np.float32) * np.float32(1.0 / 255.0)


def saturating_u8(counts: np.ndarray) -> np.ndarray:
    """Counts as uint8, clipped at 255 (only m = count > 0 and relative counts are used)."""
    return np.minimum(counts, 255).astype(np.uint8)


RECORDS: dict[str, type] = {
    cls.__name__: cls
    for cls in (Sweep, Detection, Detections, SimTruth, Frame, Pose, Trajectory, LanePolyline, Sample, Ack, Field)
}


def key(template: str, **parts: str) -> str:
    """A key expression from one of the templates below, e.g. key(POSE, robot="r1")."""
    return template.format(**parts)


SENSORS_LIDAR = "dslp/{robot}/sensors/lidar"
SENSORS_DETECTIONS = "dslp/{robot}/sensors/detections"
SENSORS_ALIVE = "dslp/{robot}/sensors/alive"  # liveliness token of the sensor publisher; its end ends the stream
SENSORS_TAKEN = "dslp/{robot}/sensors/taken"  # JSON {"frames": n}: frames the agent took (lockstep flow control)
SIM_LANES = "dslp/{robot}/sim/lanes"  # queryable of a simulated robot: ground-truth lanes GeoJSON, its world frame
POSE = "dslp/{robot}/pose"
LANE_GRAPH = "dslp/{robot}/lane_graph"
LANE_MAP = "dslp/{robot}/lane_map"
FIELD = "dslp/{robot}/field"
STATUS = "dslp/{robot}/status"
REPLAY_SAMPLES = "dslp/replay/samples/{robot}"
REPLAY_ACK = "dslp/replay/ack/{robot}"
REPLAY_STATS = "dslp/replay/stats"
REPLAY_ALIVE = "dslp/alive/replay"  # liveliness token of the replay daemon
LEARNER_ALIVE = "dslp/alive/learner/{zid}"  # liveliness token of each weights publisher (a learner), by session
MODEL_ANNOUNCE = "dslp/model/announce"
MODEL_WEIGHTS = "dslp/model/weights/{version}"
WORLD_MODEL_ANNOUNCE = "dslp/world_model/announce"  # the world model's own version line
WORLD_MODEL_WEIGHTS = "dslp/world_model/weights/{version}"
