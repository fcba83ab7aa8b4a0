"""Online inference (docs/architecture.md, stage 7): its own thread, newest frame only, weights swapped
between inferences.

The frame loop `offer`s a prepared crop at `[agent.inference] rate_hz` of sensor time and never
waits: the one-slot mailbox keeps the newest job and counts the ones it overwrote as skips. The
thread runs the DSLP net, has the lanes (agent/live/lane_worker.py, a child process in the live agent)
fit the local lane graph (docs/method.md §9) and fuse the field into the global lane map (refit every
`[agent.inference] lane_map_update_s`, after the graph is answered), and hands an `InferenceResult` to its sink.
`offer_weights` (from the weights worker) swaps one reference to a verified model; the thread takes
that reference once at the start of each inference, so an inference always runs on one set of weights
and a new version is live from the next inference on, without waiting for the one in progress to end
(announcement -> live within 1 s, and one inference on a loaded machine can take longer).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agent.lanes.geojson import graph_lanes
from agent.lanes.graph import LaneGraph
from agent.lanes.lane_map import MapLane
from agent.lanes.raster import Grid
from agent.live.completion import CompletedInput, PartialInput
from agent.live.config import InferenceConfig
from agent.live.lane_worker import Field, LaneWorker, LocalLanes
from agent.models.device import torch_device
from agent.models.dslp import DslpNet, network_input
from agent.weights.check import Arrival, live_entry, load_weights
from agent.weights.manifest import Manifest
from agent.weights.prior import is_prior, load_prior
from core.errors import DslpError, WeightsError

log = logging.getLogger(__name__)

CPU = torch.device("cpu")
MAX_FAILED_IN_A_ROW = 5  # inferences that may fail one after another (each skipped, counted) before the run ends


@dataclass(frozen=True, slots=True)
class Job:
    """One frame offered to inference."""

    seq: int  # frame index
    stamp_ns: int
    T_world_base: np.ndarray  # (4, 4) float64 optimised pose at the frame; the field's sample frame
    bev: np.ndarray  # (9, N, N) float32 in [0, 1], prepared by agent/perception/bev/input.py `live_bev`
    offered_s: float  # time.monotonic() when offered
    observed: np.ndarray | None = None  # (N, N) bool m from the crop's counts; the world model needs it
    traj: np.ndarray | None = None  # (N, N) bool trajectory cells observed up to now; the world model needs it
    anchor: int = 0  # pose-graph node the frame hangs from: the lane map's evidence moves with it
    T_world_anchor: np.ndarray | None = None  # (4, 4) that node's pose when the frame was offered
    segment: int = 0  # the run's segment between pose jumps (agent/slam/continuity.py)


@dataclass(frozen=True, slots=True)
class LiveModel:
    """A DSLP net in eval mode and the version label it goes by ("" when untrained)."""

    net: DslpNet
    version: str
    manifest: Manifest | None


@dataclass(frozen=True, slots=True)
class InferenceResult:
    """What one inference produced, for the bus and the dashboard."""

    job: Job
    slp: np.ndarray  # (N, N) float32 probability, sample frame
    dp: np.ndarray  # (M, N, N) float32 pmf over direction bins
    graph: LaneGraph  # sample frame
    lanes_world: list[MapLane]  # the local graph in the world frame
    lane_map: tuple[MapLane, ...] | None  # the global map when it changed, else None
    model_version: str
    timing_ms: dict[str, float]


def inference_device(cfg: InferenceConfig) -> torch.device:
    """The device `[agent.inference] device` names; ConfigError at start where it does not exist."""
    return torch_device(cfg.device, asked=f'[agent.inference] device = "{cfg.device}"')


def live_model(net: DslpNet, manifest: Manifest, device: torch.device = CPU) -> LiveModel:
    """A verified net on `device`, laid out channels_last (docs/libraries.md §7)."""
    return LiveModel(net.to(device, memory_format=torch.channels_last), f"v{manifest.version}", manifest)


def make_live_model(weights: Path | None, hmac_key: bytes | None, device: torch.device = CPU) -> LiveModel:
    """The start-up model on `device`: verified weights from `--weights PATH`, else an untrained net (seed 0)."""
    if weights is None:
        torch.manual_seed(0)
        net = DslpNet().eval()
        log.info("inference starts from an untrained DSLP net (random init, seed 0) on %s", device)
        return LiveModel(net.to(device, memory_format=torch.channels_last), "", None)
    # the packaged prior is package data, trusted as the code is: unsigned, whatever DSLP_WEIGHTS_KEY says
    net, manifest = load_prior(weights) if is_prior(weights) else load_weights(weights, hmac_key=hmac_key)
    log.info("inference starts from weights v%d (%s) on %s", manifest.version, weights, device)
    return live_model(net, manifest, device)


def predict(net: DslpNet, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(9, N, N) BEV in [0, 1] -> SLP (N, N) and DP (M, N, N) float32 (docs/method.md §5), on the net's device."""
    device = next(net.parameters()).device
    x = network_input(torch.from_numpy(bev)[None].to(device)).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        out = net(x)
        return torch.sigmoid(out.slp)[0, 0].cpu().numpy(), torch.softmax(out.dp, dim=1)[0].cpu().numpy()


def grid_mismatch(model: LiveModel, cfg: InferenceConfig) -> str | None:
    """Why `model` cannot run on the inference crop, or None: a net sees its training grid (docs/method.md §1)."""
    args = model.net.args
    if model.manifest is None or (args.grid_px, args.resolution_m) == (cfg.grid_px, cfg.resolution_m):
        return None  # an untrained net has no grid
    return (f"weights {model.version} were trained on a {args.grid_px} px, {args.resolution_m} m/px grid, "
            f"[agent.inference] crops {cfg.grid_px} px at {cfg.resolution_m} m/px: set grid_px and resolution_m to "
            f"the learner's [learner.labels] size_px and resolution_m")


class Inference:
    """Verbs: `offer` a frame (never blocks), `offer_weights` a verified model; `close` joins the thread."""

    def __init__(self, cfg: InferenceConfig, lanes: LocalLanes | LaneWorker, model: LiveModel,
                 sink: Callable[[InferenceResult], None], stop: threading.Event, *,
                 dslp_input: PartialInput | CompletedInput | None = None) -> None:
        if lanes.grid != Grid(cfg.grid_px, cfg.resolution_m):
            raise ValueError("the lane fitter's grid must be the inference grid")
        if (problem := grid_mismatch(model, cfg)) is not None:
            raise WeightsError(problem)
        torch.set_num_threads(cfg.torch_threads)
        self._cfg, self._lanes, self._sink, self._stop = cfg, lanes, sink, stop
        self.model = model
        self.dslp_input = dslp_input or PartialInput()  # x, or the world model's x_hat (docs/method.md §12)
        self._cond = threading.Condition()
        self._job: Job | None = None
        self._first: tuple[dict, float] | None = None  # live entry, put time (monotonic) of a version not yet used
        self._moved: dict[int, np.ndarray] = {}  # node poses a loop closure changed, not yet applied to the map
        self._last_map_s = 0.0
        self._closing = False
        self.offered = self.skipped = self.done = 0
        self.failed = 0  # inferences that raised a DslpError (the lane child's, say): skipped, counted
        self.failure: str | None = None  # why the thread ended the run, for summary.json; None while it runs
        self._newest_bev: np.ndarray | None = None  # the last crop inferred on: the weights probe's real input
        self._reference: tuple[np.ndarray, np.ndarray] | None = None  # the last DSLP input, a trained model's SLP
        self.lag_s: list[float] = []
        self.live: list[dict] = [live_entry(model.version, model.manifest, None)]
        self._thread = threading.Thread(target=self._run, name="inference", daemon=True)
        self._thread.start()

    @property
    def waiting(self) -> bool:
        """Whether an offered job has not started yet: the frame loop then builds no other to overwrite it
        (a crop costs frame-loop time, and most were thrown away unused; docs/measurements.md), and the job
        waiting runs as soon as the thread is free, the drive's last one too."""
        return self._job is not None

    def offer(self, job: Job) -> None:
        """Leave `job` for the thread; a job it had not started yet is overwritten and counted as skipped."""
        with self._cond:
            if self._job is not None:
                self.skipped += 1
            self._job = job
            self.offered += 1
            self._cond.notify()

    def skip(self) -> None:
        """Count a due inference the frame loop did not offer because a job was `waiting`."""
        with self._cond:
            self.offered += 1
            self.skipped += 1

    def offer_weights(self, model: LiveModel, arrival: Arrival) -> None:
        """Swap in a verified model for the next inference (a running one keeps its own); another grid's is refused."""
        if (problem := grid_mismatch(model, self._cfg)) is not None:
            log.warning("weights refused, the current ones stay: %s", problem)
            return
        with self._cond:
            self.model = model
            entry = live_entry(model.version, model.manifest, arrival)
            self.live.append(entry)
            self._first = (entry, arrival.received_s - arrival.phases_s.get("transit", 0.0))
        log.info("weights %s live, %.3f s after the announcement (%s s)", model.version, entry["announce_to_live_s"],
                 entry["phases_s"])

    def recent_crops(self) -> list[np.ndarray]:
        """The newest (9, N, N) BEV crop of the live map inferred on (none before the first inference)."""
        bev = self._newest_bev
        return [] if bev is None else [bev]

    def reference(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The newest DSLP input (9, N, N) and the live model's SLP (N, N) on it; None until a trained one ran."""
        return self._reference

    def reanchor(self, T_world_node: dict[int, np.ndarray]) -> None:
        """A loop closure moved these nodes: the lane map follows before the next inference (never during one)."""
        with self._cond:
            self._moved |= T_world_node

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop after the inference in progress and the job waiting, if any: the drive's last field reaches
        the lane map (in lockstep the nice-19 lane fit may get no core until the drive ends)."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout_s)

    def final_map(self) -> tuple[MapLane, ...]:
        """After `close`: follow the last closures, refit what changed since the last update, return the whole map."""
        if self._moved:
            self._lanes.reanchor(self._moved)
        return self._lanes.final_map()

    def _run(self) -> None:
        tid = threading.get_native_id()  # Linux nice is per thread: this one only; never raised above the
        # process's own (an agent started under `nice` stays there, and only root may lower a nice)
        os.setpriority(os.PRIO_PROCESS, tid, max(self._cfg.thread_nice, os.getpriority(os.PRIO_PROCESS, tid)))
        in_a_row = 0
        try:
            while True:
                with self._cond:
                    while self._job is None and not self._closing:
                        self._cond.wait()
                    if self._job is None:  # closing, and nothing waits
                        return
                    job, self._job = self._job, None
                    model, first, self._first = self.model, self._first, None  # one set of weights per inference
                    moved, self._moved = self._moved, {}
                if first is not None:  # the key exists already: status may be serialising the entry meanwhile
                    first[0]["first_inference_s"] = round(time.monotonic() - first[1], 3)
                self._newest_bev = job.bev
                try:
                    if moved:
                        self._lanes.reanchor(moved)
                    result = self._infer(job, model)
                except DslpError as e:
                    self.failed, in_a_row = self.failed + 1, in_a_row + 1
                    if in_a_row >= MAX_FAILED_IN_A_ROW:
                        raise
                    log.warning("inference of frame %d failed (%s); skipped, %d failed so far", job.seq, e,
                                self.failed)
                    continue
                in_a_row = 0
                self._sink(result)
        except Exception as e:  # the thread's last guard: the run ends cleanly, the reason in summary.json
            self.failure = f"inference thread failed: {type(e).__name__}: {e}"
            log.exception("inference thread failed; stopping the agent")
            self._stop.set()

    def _infer(self, job: Job, model: LiveModel) -> InferenceResult:
        # completion (with the world model) -> DSLP field -> local graph -> global map (docs/architecture.md, stage 7)
        tw = time.perf_counter()
        inp = self.dslp_input.prepare(job.bev, job.observed, job.traj)
        t0 = time.perf_counter()
        slp, dp = predict(model.net, inp.bev)
        self._reference = (inp.bev, slp) if model.manifest is not None else None
        t1 = time.perf_counter()
        update_map = time.monotonic() - self._last_map_s >= self._cfg.lane_map_update_s
        if update_map:
            self._last_map_s = time.monotonic()
        fitted = self._lanes.fit(Field(slp, dp, inp.feasible, inp.drivable | ~inp.feasible, job.T_world_base,
                                       job.anchor, job.T_world_anchor, model.version, job.segment), update_map)
        t2 = time.perf_counter()
        self.done += 1
        self.lag_s.append(time.monotonic() - job.offered_s)
        timing = {"world_model_ms": 1e3 * (t0 - tw), "dslp_ms": 1e3 * (t1 - t0), "lanes_ms": 1e3 * (t2 - t1),
                  "lane_fit_cpu_ms": fitted.fit_ms, "lane_map_cpu_ms": fitted.map_ms}
        graph = fitted.graph
        return InferenceResult(job, slp, dp, graph, graph_lanes(graph, job.T_world_base, model.version),
                               fitted.lane_map, model.version, timing)
