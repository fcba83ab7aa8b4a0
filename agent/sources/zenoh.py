"""Source `zenoh`: the frames a live robot (or tools/publish_sim.py) publishes on `dslp/<robot>/sensors/...`.

The protocol (docs/architecture.md, "Key expressions"; README "Plug in a real robot"):
- `.../sensors/lidar` carries codec `Sweep` records, `.../sensors/detections` codec `Detections` records
  stamped with their sweep's stamp; the two are paired by stamp (agent/sources/pairing.py).
- The publisher declares the liveliness token `.../sensors/alive`; once it goes (close or crash) and
  nothing more arrives, the stream ends. A publisher without the token ends it by `idle_timeout_s` of silence.
- The agent publishes `.../sensors/taken` (JSON {"frames": n}) when it takes a frame and twice a second
  while it waits: a lockstep publisher paces itself on it, a real robot ignores it.
- A simulated robot also sends `SimTruth` inside `Detections` and serves its ground-truth lanes on the
  `.../sim/lanes` queryable; both are moved into the agent's world frame (its first frame), so ATE, tracker
  metrics and gt lanes in samples come out as with the in-process sim, and gt/ is written as there.

The zenoh callbacks only copy payloads into a bounded inbox (docs/libraries.md §1: keep callbacks tiny); a
sweep that finds it full is dropped and counted. Decoding, checks and pairing run in the iterating
thread; a malformed message (not a codec record, the wrong record, inconsistent arrays) is counted,
logged with its key and dropped, and the stream goes on.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from pydantic import Field
from scipy.spatial.transform import Rotation

from agent.eval.gt_lanes import GroundTruthLanes, LateLanes
from agent.run_dir import to_file_form
from agent.slam.tum import TumWriter
from agent.sources.base import SourceCounts, SourceSummary
from agent.sources.inbox import DETECTIONS, LIDAR, Inbox
from agent.sources.pairing import StampPairer
from agent.sources.sim.groundtruth import lanes_geojson, network_from_geojson
from core.bus import open_session
from core.config import BusConfig, Section
from core.errors import CodecError, SensorError
from replay.codec import decode
from replay.schema import (
    SENSORS_ALIVE,
    SENSORS_DETECTIONS,
    SENSORS_LIDAR,
    SENSORS_TAKEN,
    SIM_LANES,
    Detections,
    Frame,
    SimTruth,
    Sweep,
    key,
)

log = logging.getLogger(__name__)

POLL_S = 0.05  # inbox wait between checks for the end of the stream
TAKEN_EVERY_S = 0.5  # `taken` heartbeat while waiting, so a publisher that joins late learns where the agent is
END_GRACE_S = 0.5  # after the token goes: messages still in flight may land (liveliness can overtake data)
LANES_TIMEOUT_S = 5.0
LOG_FIRST_MALFORMED = 10  # then one line per 100


class ZenohSourceConfig(Section):
    """`[agent.zenoh_source]`: a robot publishing its sensors on zenoh (the keys use `[agent] robot_id`)."""

    queue_frames: int = Field(8, ge=1)  # sweeps waiting to be taken (detection sets: 4x); more are dropped
    detections_wait_s: float = Field(0.5, ge=0)  # a sweep's wait for its detections; 0 = no detector
    idle_timeout_s: float = Field(10.0, gt=0)  # silence that ends the stream of a publisher without a token
    start_timeout_s: float = Field(0.0, ge=0)  # no publisher within this long is an error; 0 = wait forever
    lidar_mount_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.9)  # T_base_lidar translation; the sim's mount
    lidar_mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # its rotation, extrinsic x-y-z


@dataclass
class ZenohStats:
    """What the source took, dropped and refused."""

    frames: int = 0
    points_last: int = 0
    malformed: dict[str, int] = field(default_factory=dict)  # key -> messages refused
    end: str = ""  # why the stream ended


@dataclass(frozen=True, slots=True)
class ZenohSummary(SourceSummary):
    """The summary.json entries of a robot's stream."""

    robot_id: str
    dropped_detections: int
    malformed_messages: int
    malformed_by_key: Mapping[str, int]  # key expression -> messages refused
    unpaired_sweeps: int
    late_messages: int
    orphan_detections: int
    sim_truth: bool  # the robot sent its ground truth (a simulated robot)
    gt_lanes: int
    end_of_stream: str  # why the stream ended


def lidar_mount(cfg: ZenohSourceConfig) -> np.ndarray:
    """T_base_lidar (4, 4) float64 from the configured mount."""
    T_base_lidar = np.eye(4)
    T_base_lidar[:3, :3] = Rotation.from_euler("xyz", cfg.lidar_mount_rpy_deg, degrees=True).as_matrix()
    T_base_lidar[:3, 3] = cfg.lidar_mount_xyz_m
    return T_base_lidar


class ZenohSource:
    """A `Source`: iterate the `Frame`s a robot publishes, until its stream ends; `close()` leaves the bus."""

    def __init__(self, cfg: ZenohSourceConfig, robot_id: str, bus: BusConfig, stop: threading.Event,
                 gt_dir: Path | None = None) -> None:
        """`stop`: the agent's shutdown Event (the wait for messages ends with it); `gt_dir`: where gt/ goes."""
        self._cfg, self._robot, self._stop, self._gt_dir = cfg, robot_id, stop, gt_dir
        self._keys = {LIDAR: key(SENSORS_LIDAR, robot=robot_id), DETECTIONS: key(SENSORS_DETECTIONS, robot=robot_id)}
        self.T_base_lidar = lidar_mount(cfg)
        self.stats = ZenohStats()
        self._lanes = LateLanes()
        self._pairer = StampPairer(cfg.detections_wait_s)
        self._inbox = Inbox(cfg.queue_frames)
        self._T_world_sim: np.ndarray | None = None  # the publisher's world frame in ours (its truth only)
        self._gt_poses: TumWriter | None = None
        self._publisher = "unseen"  # "unseen" | "alive" | "gone": the liveliness token
        self._session = open_session(bus)
        self._subs = [self._session.declare_subscriber(k, self._inbox.callback(kind)) for kind, k in self._keys.items()]
        self._alive = self._session.liveliness().declare_subscriber(key(SENSORS_ALIVE, robot=robot_id),
                                                                   self._on_token, history=True)
        self._taken = self._session.declare_publisher(key(SENSORS_TAKEN, robot=robot_id),
                                                      encoding=zenoh.Encoding.APPLICATION_JSON)
        log.info("zenoh source: waiting for %s and %s", *self._keys.values())

    def __iter__(self) -> Iterator[Frame]:
        idle_since = next_taken = time.monotonic()
        seen = False
        while not self._stop.is_set():
            item = self._inbox.take(POLL_S)
            now = time.monotonic()
            if item is not None:
                self._accept(*item, now)
            appeared = not seen and self._publisher != "unseen"  # the idle clock starts with the publisher
            if item is not None or appeared:
                seen, idle_since = True, now
            for sweep, detections in self._pairer.pop(now):
                yield self._take(sweep, detections)
                idle_since = time.monotonic()
            if item is None and self._ended(time.monotonic() - idle_since):
                for sweep, detections in self._pairer.pop(math.inf):  # the last sweeps go without their detections
                    yield self._take(sweep, detections)
                return
            if now >= next_taken:
                next_taken = now + TAKEN_EVERY_S
                self._announce()

    def counts(self) -> SourceCounts:
        """Frames taken, sweeps dropped, the last frame's points; messages refused, sweeps unpaired or late."""
        pairing = self._pairer.stats
        extra = {"malformed": sum(self.stats.malformed.values()), "unpaired": pairing.unpaired, "late": pairing.late}
        return SourceCounts(self.stats.frames, self._inbox.dropped[LIDAR], self.stats.points_last, extra)

    def summary(self) -> ZenohSummary:
        """The robot, what its stream brought and refused, and why it ended."""
        pairing = self._pairer.stats
        return ZenohSummary("zenoh", self.stats.frames, self._inbox.dropped[LIDAR], self._robot,
                            self._inbox.dropped[DETECTIONS], sum(self.stats.malformed.values()),
                            dict(self.stats.malformed), pairing.unpaired, pairing.late, pairing.orphans,
                            self._T_world_sim is not None, self._lanes.count, self.stats.end)

    def timing_ms(self) -> Mapping[str, float]:
        """No stage times: the robot's own are not on the bus."""
        return {}

    def gt_lanes(self) -> LateLanes:
        """The simulated robot's lanes once its first frame has come; they stay empty for a real robot."""
        return self._lanes

    def close(self) -> None:
        """Undeclare everything and close the session and the ground-truth file."""
        self._session.close()
        if self._gt_poses is not None:
            self._gt_poses.close()

    def _on_token(self, sample: zenoh.Sample) -> None:
        # on a zenoh thread: one assignment
        self._publisher = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"

    def _accept(self, kind: str, blob: bytes, now_s: float) -> None:
        """Decode and check one message; a bad one is counted, logged with its key and dropped."""
        if self._publisher == "unseen":
            self._publisher = "alive"  # a publisher without a token
        try:
            if kind == LIDAR:
                self._pairer.add_sweep(_checked_sweep(decode(blob, Sweep)), now_s)
            else:
                self._pairer.add_detections(_checked_detections(decode(blob, Detections)))
        except CodecError as e:
            where = self._keys[kind]
            n = self.stats.malformed[where] = self.stats.malformed.get(where, 0) + 1
            if n <= LOG_FIRST_MALFORMED or n % 100 == 0:
                log.warning("malformed message on %s dropped (%d so far): %s", where, n, e)

    def _ended(self, idle_s: float) -> bool:
        """Whether the stream is over, after `idle_s` with nothing to do; raises if no publisher ever came."""
        if self._publisher == "unseen":
            if self._cfg.start_timeout_s and idle_s >= self._cfg.start_timeout_s:
                raise SensorError(f"nothing on {self._keys[LIDAR]} for {self._cfg.start_timeout_s:g} s: start the "
                                  f"robot's publisher (or tools/publish_sim.py) with robot id {self._robot!r} on the "
                                  "same [bus], or raise [agent.zenoh_source] start_timeout_s")
            return False
        if self._publisher == "gone" and idle_s >= END_GRACE_S:
            self.stats.end = "publisher left"
        elif idle_s >= self._cfg.idle_timeout_s:
            self.stats.end = f"no sensor message for {self._cfg.idle_timeout_s:g} s"
        else:
            return False
        log.info("zenoh source: stream ended (%s) after %d frames", self.stats.end, self.stats.frames)
        return True

    def _take(self, sweep: Sweep, detections: Detections | None) -> Frame:
        """The next frame, announced as taken before the agent gets it (a lockstep publisher may go on)."""
        truth = None
        if detections is not None and detections.truth is not None:
            truth = self._to_our_world(detections.truth, sweep.stamp_ns)
        frame = Frame(self.stats.frames, sweep.stamp_ns, sweep, detections.boxes if detections is not None else (),
                      self.T_base_lidar, truth)
        self.stats.frames += 1
        self.stats.points_last = len(sweep.points)
        self._announce()
        return frame

    def _announce(self) -> None:
        self._taken.put(json.dumps({"frames": self.stats.frames}))

    def _to_our_world(self, truth: SimTruth, stamp_ns: int) -> SimTruth:
        """Truth in the agent's world frame (its first frame), which is the sim's unless the agent joined late."""
        if self._T_world_sim is None:
            self._T_world_sim = np.linalg.inv(truth.T_world_base)
            self._fetch_lanes()
            if self._gt_dir is not None:
                self._gt_poses = TumWriter(self._gt_dir / "poses.tum")
        T = self._T_world_sim
        xy = truth.vehicle_pose[:, :2] @ T[:2, :2].T + T[:2, 3]
        yaw = truth.vehicle_pose[:, 2] + math.atan2(T[1, 0], T[0, 0])
        out = SimTruth(T @ truth.T_world_base, truth.vehicle_ids, np.c_[xy, yaw].reshape(-1, 3))
        if self._gt_poses is not None:
            self._gt_poses.write(stamp_ns, out.T_world_base)
        return out

    def _fetch_lanes(self) -> None:
        """Ask the simulated robot for its ground-truth lanes (once, with its first truth)."""
        where = key(SIM_LANES, robot=self._robot)
        texts = [r.ok.payload.to_string() for r in self._session.get(where, timeout=LANES_TIMEOUT_S) if r.ok]
        if not texts:
            log.warning("no ground-truth lanes on %s: samples carry no gt lanes", where)
            return
        try:
            net = network_from_geojson(texts[0])
        except (KeyError, TypeError, ValueError, IndexError) as e:
            log.warning("ground-truth lanes on %s refused (%s): samples carry no gt lanes", where, e)
            return
        self._lanes.lanes, self._lanes.count = GroundTruthLanes(net, self._T_world_sim), len(net.lanes)
        if self._gt_dir is not None:
            self._gt_dir.mkdir(parents=True, exist_ok=True)
            # local form: the bus carries no georef (docs/architecture.md, "Run directory")
            (self._gt_dir / "lanes.geojson").write_text(json.dumps(to_file_form(lanes_geojson(net, self._T_world_sim),
                                                                                None)))


def _checked_sweep(sweep: Sweep) -> Sweep:
    """The sweep, if its per-point arrays agree and its points are finite (the codec checks each array alone)."""
    n = len(sweep.points)
    lengths = {len(a) for a in (sweep.point_time_s, sweep.intensity, sweep.ring, sweep.rgb, sweep.road_prob)}
    if lengths != {n}:
        raise CodecError(f"Sweep at {sweep.stamp_ns} ns: per-point arrays of lengths {sorted(lengths)} for {n} points")
    if not np.isfinite(sweep.points).all():
        raise CodecError(f"Sweep at {sweep.stamp_ns} ns has non-finite points: drop no-return points before publishing")
    return sweep


def _checked_detections(detections: Detections) -> Detections:
    """The detection set, if its ground truth (when present) has one pose per vehicle id."""
    truth = detections.truth
    if truth is not None and len(truth.vehicle_ids) != len(truth.vehicle_pose):
        raise CodecError(f"Detections at {detections.stamp_ns} ns: {len(truth.vehicle_ids)} vehicle ids for "
                         f"{len(truth.vehicle_pose)} poses")
    return detections

