"""`[agent.sim]` and its sub-tables: the simulated world, its traffic and its sensors."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from core.config import Section


class LidarConfig(Section):
    """`[agent.sim.lidar]`: a spinning multi-beam lidar."""

    beams: int = Field(32, ge=1, le=256)
    elevation_min_deg: float = -25.0
    elevation_max_deg: float = 15.0
    azimuth_steps: int = Field(1024, ge=64)
    rate_hz: float = Field(10.0, gt=0)
    max_range_m: float = Field(80.0, gt=0)
    min_range_m: float = Field(1.5, ge=0)
    range_noise_m: float = Field(0.02, ge=0)
    dropout_rate: float = Field(0.01, ge=0, le=1)
    intensity_noise: float = Field(0.03, ge=0)
    mount_height_m: float = Field(1.9, gt=0)

    @model_validator(mode="after")
    def _elevations(self) -> LidarConfig:
        if not self.elevation_min_deg < self.elevation_max_deg:
            raise ValueError("elevation_min_deg must be below elevation_max_deg")
        return self


class CameraConfig(Section):
    """`[agent.sim.camera]`: cameras + a road segmenter, as per-point colour and P(road)."""

    enabled: bool = True  # false: a lidar-only robot, no colour and no road value on any point
    fov_deg: float = Field(360.0, gt=0, le=360)
    max_range_m: float = Field(60.0, gt=0)
    error_rate_near: float = Field(0.02, ge=0, le=0.5)
    error_rate_far: float = Field(0.15, ge=0, le=0.5)
    border_error_rate: float = Field(0.30, ge=0, le=0.5)
    border_width_m: float = Field(0.6, ge=0)
    colour_noise: float = Field(10.0, ge=0)


class DetectionConfig(Section):
    """`[agent.sim.detections]`: a 3D box detector for vehicles in line of sight."""

    range_m: float = Field(60.0, gt=0)
    min_points: int = Field(6, ge=1)
    miss_rate: float = Field(0.05, ge=0, le=1)
    false_alarms_per_frame: float = Field(0.1, ge=0)
    position_noise_m: float = Field(0.10, ge=0)
    position_noise_per_m: float = Field(0.004, ge=0)
    yaw_noise_deg: float = Field(3.0, ge=0)
    size_noise_m: float = Field(0.10, ge=0)


class TrafficConfig(Section):
    """`[agent.sim.traffic]`: SUMO vehicles around the ego."""

    vehicles: int = Field(100, ge=0)  # at most; the network's size sets the demand below it
    vehicles_per_lane_km: float = Field(3.0, ge=0)
    car_share: float = Field(0.75, ge=0)
    truck_share: float = Field(0.08, ge=0)
    bus_share: float = Field(0.05, ge=0)
    motorcycle_share: float = Field(0.12, ge=0)
    lateral_wander_m: float = Field(0.35, ge=0)
    lateral_wander_tau_s: float = Field(4.0, gt=0)
    ego_loop_length_m: float = Field(1500.0, gt=100)
    ego_speed_factor: float = Field(0.9, gt=0)
    time_to_teleport_s: float = Field(120.0, gt=0)
    ego_stuck_s: float = Field(20.0, gt=0)
    ignore_junction_blocker_s: float = Field(20.0, gt=0)
    reroute_period_s: float = Field(60.0, gt=0)

    @model_validator(mode="after")
    def _ego_resolved_before_teleport(self) -> TrafficConfig:
        # SUMO cannot exempt one vehicle from teleporting: the ego's stops are resolved well before it would
        if not self.ego_stuck_s < 0.5 * self.time_to_teleport_s:
            raise ValueError("ego_stuck_s must be below half of time_to_teleport_s, so the ego's stops are "
                             "resolved before SUMO would teleport it")
        return self


class SceneConfig(Section):
    """`[agent.sim.scene]`: what stands beside the roads."""

    raster_resolution_m: float = Field(0.1, gt=0, le=0.5)
    sidewalk_width_m: float = Field(2.5, ge=0)
    curb_height_m: float = Field(0.15, ge=0)
    building_setback_m: tuple[float, float] = (1.0, 6.0)
    building_frontage_m: tuple[float, float] = (8.0, 30.0)
    building_depth_m: tuple[float, float] = (8.0, 20.0)
    building_gap_m: tuple[float, float] = (1.0, 12.0)
    building_height_m: tuple[float, float] = (4.0, 24.0)
    pole_spacing_m: float = Field(30.0, gt=0)
    tree_spacing_m: float = Field(11.0, gt=0)
    tree_street_share: float = Field(0.5, ge=0, le=1)
    parked_cars_per_km: float = Field(20.0, ge=0)
    marking_width_m: float = Field(0.15, gt=0)


class NetgenConfig(Section):
    """`[agent.sim.netgen]`: the generated towns (`world = "grid" | "spider" | "random"`)."""

    max_lanes: int = Field(3, ge=1, le=4)
    turn_lanes: int = Field(1, ge=0, le=2)
    grid_junctions: int = Field(8, ge=2)
    grid_block_m: float = Field(200.0, gt=30)
    block_jitter_m: float = Field(40.0, ge=0)
    spider_arms: int = Field(8, ge=3)
    spider_circles: int = Field(6, ge=1)
    spider_radius_m: float = Field(110.0, gt=30)
    random_iterations: int = Field(150, ge=10)


class SimConfig(Section):
    """`[agent.sim]`: the default source, a simulated robot car in a town."""

    world: str = "grid"
    seed: int = 1
    pace: Literal["realtime", "lockstep", "capped"] = "realtime"
    driver_buffer_s: float = Field(2.0, ge=0)
    cache_dir: str = ""
    lidar: LidarConfig = LidarConfig()
    camera: CameraConfig = CameraConfig()
    detections: DetectionConfig = DetectionConfig()
    traffic: TrafficConfig = TrafficConfig()
    scene: SceneConfig = SceneConfig()
    netgen: NetgenConfig = NetgenConfig()


def default_cache_dir(configured: str) -> Path:
    """Where built worlds are cached: `[agent.sim] cache_dir`, or ~/.cache/dslp/worlds when it is empty."""
    return Path(configured).expanduser() if configured else Path.home() / ".cache" / "dslp" / "worlds"
