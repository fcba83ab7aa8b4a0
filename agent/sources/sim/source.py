"""The simulated robot: SUMO traffic, the town scene and the sensors, yielding one `Frame` per sweep.

Pacing: "lockstep" produces the next frame whenever asked; "realtime" delivers frames on the
lidar's wall-clock schedule and, when the consumer is late, simulates the missed frames' traffic
without rendering them and counts them as dropped; "capped" is lockstep never ahead of the wall clock
(nothing is dropped, and an agent faster than real time leaves the CPU to its learner: in lockstep a
fast machine outran real time and starved the learner beside it). Every
random draw comes from a generator seeded by (seed, frame number), so the same seed gives the same frames.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.slam.poses import planar_pose
from agent.slam.tum import TumWriter
from agent.sources.sim import materials as mat
from agent.sources.sim.camera import CameraModel
from agent.sources.sim.config import SimConfig
from agent.sources.sim.detections import Boxes, Detector
from agent.sources.sim.driver import DrivingStats
from agent.sources.sim.ground import GroundRaster
from agent.sources.sim.groundtruth import net_georef, write_ground_truth
from agent.sources.sim.network import RoadNetwork
from agent.sources.sim.raycast import Lidar, WallIndex, Walls, box_walls
from agent.sources.sim.scene import PARKED_SIZE_M, build_scene
from agent.sources.sim.traffic import Traffic, Vehicles
from agent.sources.sim.worlds import World, build_world
from replay.schema import Frame, SimTruth, Sweep

log = logging.getLogger(__name__)

GROUND = np.array([mat.ID[n] for n in ("terrain", "asphalt", "paint_white", "paint_yellow", "sidewalk")])


@dataclass
class SimStats:
    """Counters and the last frame's stage timings (ms)."""

    frames: int = 0
    dropped: int = 0  # all frames lost: `late` ones and those the simulator itself rendered too late
    late: int = 0  # rendered, but the agent had not taken the previous ones yet (its queue was full)
    points_last: int = 0
    timing_ms: dict[str, float] = field(default_factory=dict)
    driving: DrivingStats = field(default_factory=DrivingStats)  # the ego's distance, stops, teleports


class SimSource:
    """Iterate to drive; `close()` ends SUMO."""

    def __init__(self, cfg: SimConfig, cache_dir: Path, gt_dir: Path | None = None) -> None:
        self._cfg = cfg
        self.world: World = build_world(cfg.world, cfg.seed, cfg.netgen, cache_dir)
        self.net = RoadNetwork.load(self.world.net_path)
        self.scene = build_scene(self.net, cfg.scene, cfg.seed, self.world.buildings_path)
        self._index = WallIndex(self.scene.walls)
        self._ground = GroundRaster(self.scene.ground, cfg.scene.raster_resolution_m, cfg.scene.curb_height_m)
        self._lidar = Lidar(cfg.lidar)
        self._camera = CameraModel(cfg.camera)
        self._detector = Detector(cfg.detections, cfg.lidar.mount_height_m)
        self._dt = 1.0 / cfg.lidar.rate_hz
        self.T_base_lidar = planar_pose(0, 0, 0, cfg.lidar.mount_height_m)
        self._traffic = Traffic(self.world, self.net, cfg.traffic, self._dt, cfg.seed)
        self.ego_loop_m = self._traffic.ego_route_m
        self.ego_edges = self._traffic.ego_edges
        self._T_net_base = planar_pose(*self._traffic.ego_pose())
        self.T_world_net = np.linalg.inv(self._T_net_base)  # the run's world frame is the first pose
        self._gt_dir = gt_dir
        self._gt_poses = TumWriter(gt_dir / "poses.tum") if gt_dir is not None else None
        if gt_dir is not None:
            write_ground_truth(gt_dir, self.net, self.scene.road_area, self.T_world_net,
                               net_georef(cfg.world, self.world.net_path, self.T_world_net))
        self.stats = SimStats()
        self._seq = 0
        self._wall_t0: float | None = None
        self.handover_deadline = math.inf  # realtime: monotonic time by which the last frame must reach the agent
        self._decimated = False  # realtime: the slot before the last frame was dropped for being late

    def __iter__(self) -> Iterator[Frame]:
        while True:
            yield self.next_frame()

    def next_frame(self) -> Frame:
        """The next frame (after sleeping, or after dropping late frames, in realtime pacing)."""
        if self._cfg.pace == "capped":
            self._wait_for_wall_clock()
        elif self._cfg.pace == "realtime":
            now = time.monotonic()
            if self._wall_t0 is None:
                self._wall_t0 = now - self._seq * self._dt
            due = self._wall_t0 + self._seq * self._dt
            # held up (starved of CPU, or by an agent not taking frames), the simulator catches up within
            # driver_buffer_s, as a lidar driver works off the sweeps it buffered; older frames are lost
            while now - due > self._dt + self._cfg.driver_buffer_s:
                self._advance()
                self._seq += 1
                self.stats.dropped += 1
                due += self._dt
            # more than half the buffer behind: every other frame is dropped until it catches up, so the
            # agent gets single gaps it can bridge, not the run of lost sweeps that made kiss-icp diverge in a
            # turn, and half the frames to work off
            if now - due > self._dt + self._cfg.driver_buffer_s / 2 and not self._decimated:
                self._advance()
                self._seq += 1
                self.stats.dropped += 1
                due += self._dt
                self._decimated = True
            else:
                self._decimated = False
            self.handover_deadline = due + self._dt + self._cfg.driver_buffer_s
            if due > now:
                time.sleep(due - now)
        return self._render()

    def _wait_for_wall_clock(self) -> None:
        """Capped pacing: sleep until this frame's time; behind it, restart the schedule from now (no bursts)."""
        now = time.monotonic()
        if self._wall_t0 is None or self._wall_t0 + self._seq * self._dt < now:
            self._wall_t0 = now - self._seq * self._dt
        time.sleep(max(0.0, self._wall_t0 + self._seq * self._dt - now))

    def close(self) -> None:
        """End the simulation and close the ground-truth files."""
        self._traffic.close()
        if self._gt_poses is not None:
            self._gt_poses.close()

    def _advance(self) -> tuple[np.ndarray, np.ndarray, Vehicles]:
        """Step traffic by one sweep; return the ego pose at its start and end and the vehicles."""
        T_start = self._T_net_base
        if self._seq > 0:
            self._traffic.step()
        self._T_net_base = planar_pose(*self._traffic.ego_pose())
        self.stats.driving = self._traffic.driving
        if self._gt_poses is not None:
            self._gt_poses.write(self._stamp_ns(), self.T_world_net @ self._T_net_base)
        return T_start, self._T_net_base, self._traffic.others()

    def _stamp_ns(self) -> int:
        return int(round((self._seq + 1) * self._dt * 1e9))

    def _render(self) -> Frame:
        t0 = time.perf_counter()
        T_start, T_end, vehicles = self._advance()
        t1 = time.perf_counter()
        rng = np.random.default_rng([self._cfg.seed, 31, self._seq])
        T_lidar_start, T_lidar_end = T_start @ self.T_base_lidar, T_end @ self.T_base_lidar
        moving = box_walls(vehicles.center_xy, vehicles.size_m[:, 0], vehicles.size_m[:, 1], vehicles.yaw_rad,
                           np.zeros(len(vehicles.ids)), vehicles.size_m[:, 2], vehicles.material,
                           np.arange(len(vehicles.ids), dtype=np.int32))
        reach = self._cfg.lidar.max_range_m + 15.0
        walls = Walls.concat([self._index.near(T_end[:2, 3], reach), moving])
        hits = self._lidar.cast(T_lidar_start, T_lidar_end, walls, self._ground, rng)
        t2 = time.perf_counter()
        lidar_cfg = self._cfg.lidar
        intensity = mat.REFLECTIVITY[hits.material] * (0.35 + 0.65 * hits.cos_incidence)
        intensity = np.clip(intensity + rng.normal(0, lidar_cfg.intensity_noise, len(intensity)), 0, 1)
        on_ground = np.isin(hits.material, GROUND) & (hits.owner < 0)
        road_edge_m = np.full(len(hits.material), np.inf, np.float32)
        road_edge_m[on_ground] = self._ground.lookup(hits.world_xyz[on_ground, :2])[1]
        rgb, road_prob = self._camera.observe(hits.points_lidar, hits.material, hits.cos_incidence, road_edge_m, rng)
        t3 = time.perf_counter()
        boxes = self._boxes(vehicles)
        detections = self._detector.detect(boxes, hits.owner, np.linalg.inv(T_lidar_end), rng)
        t4 = time.perf_counter()
        # the sweep as a lidar driver publishes it: float32 coordinates and per-point times in whole ns, so
        # a recorded bag of this drive carries the very values the in-process run sees (docs/libraries.md §4)
        sweep = Sweep(self._stamp_ns(), hits.points_lidar.astype(np.float32).astype(np.float64),
                      np.rint(hits.point_time_s * 1e9) * 1e-9, intensity.astype(np.float32), hits.ring, rgb, road_prob)
        frame = Frame(self._seq, self._stamp_ns(), sweep, detections, self.T_base_lidar, self._truth(boxes, vehicles))
        self._seq += 1
        self.stats.frames += 1
        self.stats.points_last = len(hits.ring)
        self.stats.timing_ms = {"traffic": (t1 - t0) * 1e3, "lidar": (t2 - t1) * 1e3, "camera": (t3 - t2) * 1e3,
                                "detections": (t4 - t3) * 1e3, "frame": (time.perf_counter() - t0) * 1e3}
        return frame

    def _boxes(self, vehicles: Vehicles) -> Boxes:
        parked = self.scene.parked
        n = len(parked.owner)
        return Boxes(
            owner=np.r_[np.arange(len(vehicles.ids)), parked.owner].astype(np.int32),
            center_xy=np.r_[vehicles.center_xy, parked.center_xy],
            yaw_rad=np.r_[vehicles.yaw_rad, parked.yaw_rad],
            size_m=np.r_[vehicles.size_m, np.tile(PARKED_SIZE_M, (n, 1))],
            label=vehicles.label + ("car",) * n,
        )

    def _truth(self, boxes: Boxes, vehicles: Vehicles) -> SimTruth:
        ids = vehicles.ids + tuple(f"parked{o}" for o in self.scene.parked.owner)
        xy = boxes.center_xy @ self.T_world_net[:2, :2].T + self.T_world_net[:2, 3]
        yaw = boxes.yaw_rad + math.atan2(self.T_world_net[1, 0], self.T_world_net[0, 0])
        return SimTruth(self.T_world_net @ self._T_net_base, ids, np.c_[xy, yaw].astype(np.float64).reshape(-1, 3))
