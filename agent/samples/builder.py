"""Sample builder: a pending sample every 1 m of travel, finalised once the future horizon is driven.

At opening it takes the *present* crop (what was seen up to t_s); once the robot has driven
`future_horizon_m` further it takes the *full* crop and the trajectories of the window, checks the
acceptance rule of docs/method.md §3 and hands the `Sample` to a sink (docs/architecture.md, stage 6). Crops
are the stored canvas of docs/method.md §8 (512 px at 0.2 m/px), heading-up at the sample pose.

The frame loop only copies the map cells under each crop (`BevMap.mosaic`) and resolves the
trajectories; resampling, the layers, the acceptance test and the `Sample` are made on a worker
thread, in order. At speed, two 512 px crops a frame done in the loop on a loaded 2-core
machine dropped realtime frames; the copy is a small part of a crop's work. The samples are
exactly those of doing it all in the loop: every crop reads the map as it was at its frame.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import Field, model_validator

from agent.perception.bev.map import BevCrop, BevMap, Mosaic
from agent.perception.trajectories import WorldPath, to_sample
from core.config import Section
from core.errors import DslpError
from core.growable import Growable
from replay.schema import LanePolyline, Sample, Trajectory, region_of, saturating_u8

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
    min_track_span_m: float = Field(5.0, ge=0)  # a vehicle's trajectory in a sample spans at least this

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
    """Ground-truth lanes of a canvas (the simulator has them; `agent/eval/gt_lanes.py`)."""

    def crop(self, T_world_sample: np.ndarray, half_extent_m: float) -> tuple[LanePolyline, ...]:
        """Lane pieces inside the square canvas, sample frame."""


# finalisations in flight at most; the frame loop waits for the oldest beyond this, so a worker that
# falls behind bounds memory (a 512 px mosaic is 15 MB) instead of growing it
MAX_IN_FLIGHT = 8


@dataclass(frozen=True, slots=True)
class _Pending:
    """An open sample; its present crop is being made (bounded memory: ~10 are open at once, 2.3 MB each as uint8)."""

    frame_idx: int
    stamp_ns: int
    odometer_m: float
    present: Future  # -> BevCrop, the present layers (9, canvas, canvas) uint8 and counts up to t_s


class SampleBuilder:
    """Verbs: `advance` once per frame, `flush` to wait for the samples in the making, `close`."""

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
        self._segment_start_m = 0.0  # odometer at the last pose jump (agent/slam/continuity.py)
        self._odometer = Growable((), np.float64)  # per frame, for the past-horizon lookup
        self._stamps = Growable((), np.int64)
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="dslp-samples")  # one: samples stay in order
        self._jobs: deque[Future] = deque()  # finalisations submitted, oldest first
        self._storage: list[np.ndarray] = []  # mosaic buffers the worker is done with
        self._users: dict[int, int] = {}  # id(mosaic buffer) -> crops of it not finished yet
        self._storage_lock = threading.Lock()
        self.finalised = 0  # counted on the worker
        self.rejected = 0
        self.dropped_at_jumps = 0
        self.failed = 0  # finalisations that raised: logged, counted, the sample given up (on the worker)

    def advance(self, frame_idx: int, stamp_ns: int, odometer_m: float, T_world_base: np.ndarray, bev: BevMap,
                pose_of: Callable[[int], np.ndarray], paths: Callable[[int, int], list[WorldPath]]) -> None:
        """Open a sample every spacing_m, start finalising those whose horizon is driven.

        Raises what a finalisation on the worker raised.

        Args:
            pose_of: frame index -> current optimised T_world_base (so samples follow closures).
            paths: (t0_ns, t1_ns) -> world paths (ego and tracks) overlapping that window.
        """
        c = self._cfg
        self._odometer.append(odometer_m)
        self._stamps.append(stamp_ns)
        opening = (odometer_m - self._last_open_m >= c.spacing_m
                   and odometer_m - self._segment_start_m >= c.past_horizon_m)
        done = [p for p in self._pending if odometer_m - p.odometer_m >= c.future_horizon_m]
        self._pending = self._pending[len(done):]  # opened in odometer order, so the done ones lead
        samples_at = [pose_of(p.frame_idx) for p in done]
        mosaics = iter(self._mosaics(bev, ([T_world_base] if opening else []) + samples_at))  # one copy for all
        if opening:
            self._last_open_m = odometer_m
            self._pending.append(_Pending(frame_idx, stamp_ns, odometer_m,
                                          self._worker.submit(self._layers, next(mosaics))))
        for p, T_world_sample, mosaic in zip(done, samples_at, mosaics, strict=True):
            first = int(np.searchsorted(self._odometer.view(), p.odometer_m - c.past_horizon_m))
            t0_ns = int(self._stamps.view()[first])
            window = paths(t0_ns, stamp_ns)
            self._jobs.append(self._worker.submit(self._finalise_or_skip, p, mosaic, T_world_sample, t0_ns, stamp_ns,
                                                  window))
        while self._jobs and (self._jobs[0].done() or len(self._jobs) > MAX_IN_FLIGHT):
            self._jobs.popleft().result()

    def split(self, odometer_m: float) -> None:
        """The pose jumped: the open samples would span it and are dropped, and the next one opens only after
        past_horizon_m more of driving, so neither its past nor its future reaches back over the jump."""
        self.dropped_at_jumps += len(self._pending)
        self._pending = []
        self._segment_start_m = odometer_m

    def flush(self) -> None:
        """Wait until every sample started is finalised or rejected (raises what the worker raised)."""
        while self._jobs:
            self._jobs.popleft().result()

    def close(self) -> None:
        """`flush`, then stop the worker; the samples still open are dropped. Closing again does nothing."""
        try:
            self.flush()
        finally:
            self._worker.shutdown(wait=True, cancel_futures=True)

    def _mosaics(self, bev: BevMap, centres: list[np.ndarray]) -> list[Mosaic]:
        if not centres:
            return []
        with self._storage_lock:
            out = self._storage.pop() if self._storage else None
        mosaics = bev.mosaics(centres, self._cfg.canvas_px, self._cfg.resolution_m, out)
        with self._storage_lock:
            self._users[id(mosaics[0].storage)] = len(mosaics)
        return mosaics

    def _layers(self, mosaic: Mosaic, static: bool = False) -> BevCrop:
        """Worker: finish a crop (the static-vehicle layer only when asked: only the full crop stores it); the
        last crop of a shared mosaic gives its buffer back."""
        crop = mosaic.layers(static)
        with self._storage_lock:
            key = id(mosaic.storage)
            self._users[key] -= 1
            if not self._users[key]:
                del self._users[key]
                self._storage.append(mosaic.storage)
        return crop

    def _finalise_or_skip(self, *args) -> None:
        """Worker: `_finalise`; a sample that cannot be made is logged and counted, the others go on."""
        try:
            self._finalise(*args)
        except (DslpError, ValueError, ArithmeticError, IndexError) as e:
            self.failed += 1
            log.warning("sample at frame %d given up (%s: %s); %d failed so far", args[0].frame_idx,
                        type(e).__name__, e, self.failed)

    def _finalise(self, p: _Pending, mosaic: Mosaic, T_world_sample: np.ndarray, t0_ns: int, now_ns: int,
                  window: list[WorldPath]) -> None:
        """Worker: the full crop, the acceptance rule, the trajectories; the sample to the sink."""
        c = self._cfg
        full = self._layers(mosaic, static=True)
        present = p.present.result()
        if not self._observed_enough(present.count, full.count):
            self.rejected += 1
            return
        half_m = c.canvas_px * c.resolution_m / 2
        trajectories: list[Trajectory] = []
        for path in window:
            trajectories += [t for t in to_sample(path, T_world_sample, p.stamp_ns, t0_ns, now_ns, half_m)
                             if path.track_id < 0 or span_m(t.xy_m) >= c.min_track_span_m]
        x, y = T_world_sample[:2, 3]
        self._sink.put(Sample(
            robot_id=self._robot_id, seq=self._first_seq + self.finalised, stamp_ns=p.stamp_ns,
            region=region_of(f"run{self._first_seq}", x, y, c.region_size_m),  # the run, named by its first seq
            resolution_m=c.resolution_m, T_world_sample=T_world_sample,
            present=present.maps, full=full.maps,
            present_count=saturating_u8(present.count), full_count=saturating_u8(full.count),
            static_vehicles=full.static, trajectories=tuple(trajectories),
            gt_lanes=self._lanes.crop(T_world_sample, half_m) if self._lanes is not None else (),
        ))
        self.finalised += 1

    def _observed_enough(self, present_count: np.ndarray, full_count: np.ndarray) -> bool:
        """>= min_observed_fraction of the grid observed in present, future and full (docs/method.md §3)."""
        c = self._cfg
        a = (c.canvas_px - c.grid_px) // 2
        grid = np.s_[a:a + c.grid_px, a:a + c.grid_px]
        need = c.min_observed_fraction * c.grid_px**2
        future = full_count[grid] > present_count[grid]
        return bool((present_count[grid] > 0).sum() >= need and (full_count[grid] > 0).sum() >= need
                    and future.sum() >= need)


def span_m(xy: np.ndarray) -> float:
    """The diagonal of a polyline's (K, 2) bounding box: how far the vehicle got within the sample.

    A parked car's box wanders by metres as the robot passes it (the lidar detector completes whichever
    faces it sees, docs/method.md §3), so its "moving" track lies beside the lane and would teach one there.
    """
    return float(np.linalg.norm(np.ptp(xy, axis=0))) if len(xy) else 0.0
