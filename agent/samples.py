"""Sample builder: a pending sample every 1 m of travel, finalised once the future horizon is driven.

At opening it takes the *present* crop (what was seen up to t_s); once the robot has driven
`future_horizon_m` further it takes the *full* crop and the trajectories of the window, checks the
acceptance rule of METHOD.md section 3 and hands the `Sample` to a sink (DESIGN.md stage 6). Crops
are the stored canvas of METHOD.md section 8 (512 px at 0.2 m/px), heading-up at the sample pose.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import Field, model_validator

from agent.bev import BevCrop, BevMap
from agent.growable import Growable
from agent.trajectories import WorldPath, to_sample
from replay.config import Section
from replay.schema import LanePolyline, Sample, Trajectory, saturating_u8

log = logging.getLogger(__name__)


class SamplesConfig(Section):
    """`[agent.samples]`."""

    spacing_m: float = Field(1.0, gt=0)
    past_horizon_m: float = Field(10.0, ge=0)
    future_horizon_m: float = Field(10.0, gt=0)
    canvas_px: int = Field(512, ge=16)
    grid_px: int = Field(256, ge=16)
    resolution_m: float = Field(0.2, gt=0)
    min_observed_fraction: float = Field(0.01, ge=0, le=1)
    region_size_m: float = Field(100.0, gt=0)

    @model_validator(mode="after")
    def _canvas_holds_grid(self) -> SamplesConfig:
        if self.grid_px > self.canvas_px:
            raise ValueError("grid_px must not exceed canvas_px")
        return self


class SampleSink(Protocol):
    """Where finalised samples go (the replay client plugs in here)."""

    def put(self, sample: Sample) -> None:
        """Take one finalised sample."""


class LaneTruth(Protocol):
    """Ground-truth lanes of a canvas (the simulator has them; `agent/gt_lanes.py`)."""

    def crop(self, T_world_sample: np.ndarray, half_extent_m: float) -> tuple[LanePolyline, ...]:
        """Lane pieces inside the square canvas, sample frame."""


@dataclass(frozen=True, slots=True)
class _Pending:
    """An open sample; its present layers are kept as they will be sent (issue 3: ~10 are open at
    once, 7.3 MB each as float crops, 2.3 MB like this)."""

    frame_idx: int
    stamp_ns: int
    odometer_m: float
    present_u8: np.ndarray  # (5, canvas, canvas) uint8 k/255, the present channels
    present_count: np.ndarray  # (canvas, canvas) float32, points per cell up to t_s

    @staticmethod
    def of(frame_idx: int, stamp_ns: int, odometer_m: float, crop: BevCrop) -> _Pending:
        """Keep what the sample and the acceptance rule need of a present crop."""
        return _Pending(frame_idx, stamp_ns, odometer_m, crop.maps, crop.count)


class SampleBuilder:
    """Verb: `advance` once per frame."""

    def __init__(self, cfg: SamplesConfig, robot_id: str, sink: SampleSink, lanes: LaneTruth | None = None,
                 first_seq: int = 0) -> None:
        """`lanes`: the simulator's ground truth, attached to each sample for evaluation (None elsewhere)."""
        self._cfg = cfg
        self._robot_id = robot_id
        self._sink = sink
        self._lanes = lanes
        self._first_seq = first_seq  # seqs stay unique per robot across runs: (robot_id, seq) is the replay key
        self._pending: list[_Pending] = []
        self._last_open_m = -np.inf
        self._odometer = Growable((), np.float64)  # per frame, for the past-horizon lookup
        self._stamps = Growable((), np.int64)
        self.finalised = 0
        self.rejected = 0

    def advance(self, frame_idx: int, stamp_ns: int, odometer_m: float, T_world_base: np.ndarray, bev: BevMap,
                pose_of: Callable[[int], np.ndarray], paths: Callable[[int, int], list[WorldPath]]) -> int:
        """Open a sample every spacing_m, finalise those whose horizon is driven; returns how many went out.

        Args:
            pose_of: frame index -> current optimised T_world_base (so samples follow closures).
            paths: (t0_ns, t1_ns) -> world paths (ego and tracks) overlapping that window.
        """
        c = self._cfg
        self._odometer.append(odometer_m)
        self._stamps.append(stamp_ns)
        if odometer_m - self._last_open_m >= c.spacing_m and odometer_m >= c.past_horizon_m:
            self._last_open_m = odometer_m
            present = bev.crop_layers(T_world_base, c.canvas_px, c.resolution_m)
            self._pending.append(_Pending.of(frame_idx, stamp_ns, odometer_m, present))
        done = [p for p in self._pending if odometer_m - p.odometer_m >= c.future_horizon_m]
        self._pending = self._pending[len(done):]  # opened in odometer order, so the done ones lead
        sent = 0
        for p in done:
            sample = self._finalise(p, stamp_ns, bev, pose_of(p.frame_idx), paths)
            if sample is None:
                self.rejected += 1
                continue
            self._sink.put(sample)
            self.finalised += 1
            sent += 1
        return sent

    def _finalise(self, p: _Pending, now_ns: int, bev: BevMap, T_world_sample: np.ndarray,
                  paths: Callable[[int, int], list[WorldPath]]) -> Sample | None:
        c = self._cfg
        full = bev.crop_layers(T_world_sample, c.canvas_px, c.resolution_m)
        if not self._observed_enough(p.present_count, full.count):
            return None
        t0_ns = int(self._stamps.view()[int(np.searchsorted(self._odometer.view(), p.odometer_m - c.past_horizon_m))])
        half_m = c.canvas_px * c.resolution_m / 2
        trajectories: list[Trajectory] = []
        for path in paths(t0_ns, now_ns):
            trajectories += to_sample(path, T_world_sample, p.stamp_ns, t0_ns, now_ns, half_m)
        x, y = T_world_sample[:2, 3]
        return Sample(
            robot_id=self._robot_id, seq=self._first_seq + self.finalised, stamp_ns=p.stamp_ns,
            region=f"{int(np.floor(x / c.region_size_m))}_{int(np.floor(y / c.region_size_m))}",
            resolution_m=c.resolution_m, T_world_sample=T_world_sample,
            present=p.present_u8, full=full.maps,
            present_count=saturating_u8(p.present_count), full_count=saturating_u8(full.count),
            static_vehicles=full.static, trajectories=tuple(trajectories),
            gt_lanes=self._lanes.crop(T_world_sample, half_m) if self._lanes is not None else (),
        )

    def _observed_enough(self, present_count: np.ndarray, full_count: np.ndarray) -> bool:
        """>= min_observed_fraction of the grid observed in present, future and full (METHOD.md section 3)."""
        c = self._cfg
        a = (c.canvas_px - c.grid_px) // 2
        grid = np.s_[a:a + c.grid_px, a:a + c.grid_px]
        need = c.min_observed_fraction * c.grid_px**2
        future = full_count[grid] > present_count[grid]
        return bool((present_count[grid] > 0).sum() >= need and (full_count[grid] > 0).sum() >= need
                    and future.sum() >= need)
