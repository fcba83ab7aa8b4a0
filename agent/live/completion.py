"""What DSLP sees live: the partial crop x, or a world-model completion x_hat of it (docs/method.md §6, 9, 12).

Chosen once by `[agent.world_model] enabled` (docs/architecture.md, Conventions): `PartialInput` passes x on with
F = {r >= 0.5} and D = {r > 0.5}; `CompletedInput` rejection-samples x_hat from the present crop, its
observation mask and the trajectory cells observed up to now, with F = {r_hat = 1} and D = {r_hat > 0}.
The world model has its own version line (`wm-vNNNNNN`, agent/weights/manifest.py), announced on
`dslp/world_model/announce`; a newer verified version is swapped in by `offer` and used
from the next completion on, like the DSLP weights, and listed in `versions_live`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.lanes.raster import Grid, draw_polylines
from agent.live.config import WorldModelConfig
from agent.models.world_model.net import ROAD_ONE, WorldModelNet, complete, grid_mismatch
from agent.perception.bev.input import road_evidence
from agent.perception.trajectories import WorldPath, to_sample
from agent.weights.check import Arrival, live_entry, read_verified
from agent.weights.manifest import Manifest
from core.errors import WeightsError

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class DslpInput:
    """One DSLP input and the sets the graph fit and the lane map use."""

    bev: np.ndarray  # (9, N, N) float32 in [0, 1], sample frame: x, or x_hat with the world model
    feasible: np.ndarray  # (N, N) bool F (docs/method.md §9)
    drivable: np.ndarray  # (N, N) bool D (docs/method.md §6)
    tries: int  # world-model top-down passes; 0 without the world model


class PartialInput:
    """No world model: DSLP on x (docs/method.md §12, optional; the paper's ablation row 2)."""

    version = ""
    versions_live: tuple[dict, ...] = ()

    def prepare(self, bev: np.ndarray, observed: np.ndarray | None, traj: np.ndarray | None) -> DslpInput:
        """x as it is; F = observed road or unobserved, D = observed road (`road_evidence`)."""
        road = road_evidence(bev)
        return DslpInput(bev, road >= 0.5, road > 0.5, 0)


class CompletedInput:
    """DSLP on x_hat; verbs `prepare` (inference thread) and `offer` (weights worker)."""

    def __init__(self, model: WorldModelNet, manifest: Manifest, tries: int, grid: Grid) -> None:
        """`grid`: the inference crop; a world model for other cells is refused (like DSLP weights)."""
        if (problem := grid_mismatch(model.args, grid.size_px, grid.resolution_m)) is not None:
            raise WeightsError(f"world-model weights refused: {problem}")
        self._model, self._manifest, self._tries, self._grid = model.eval(), manifest, tries, grid
        self._lock = threading.Lock()
        self.versions_live: list[dict] = [live_entry(f"wm-v{manifest.version}" if manifest else "", manifest, None)]
        self._first: tuple[dict, float] | None = None  # live entry, put time (monotonic) of a version not yet used

    @property
    def version(self) -> str:
        """The live world-model version label."""
        return f"wm-v{self._manifest.version}"

    @property
    def manifest(self) -> Manifest:
        """The live world model's manifest."""
        return self._manifest

    def offer(self, model: WorldModelNet, manifest: Manifest, arrival: Arrival) -> None:
        """Swap in a verified newer world model for the next `prepare` (a completion running keeps its own);
        one for another grid is refused."""
        if (problem := grid_mismatch(model.args, self._grid.size_px, self._grid.resolution_m)) is not None:
            log.warning("world model wm-v%d refused, %s stays: %s", manifest.version, self.version, problem)
            return
        with self._lock:
            self._model, self._manifest = model.eval(), manifest
            entry = live_entry(self.version, manifest, arrival)
            self.versions_live.append(entry)
            self._first = (entry, arrival.received_s - arrival.phases_s.get("transit", 0.0))
        log.info("world model %s live, %.3f s after the announcement (%s s)", entry["version"],
                 entry["announce_to_live_s"], entry["phases_s"])

    def prepare(self, bev: np.ndarray, observed: np.ndarray | None, traj: np.ndarray | None) -> DslpInput:
        """x_hat of the present crop bev (9, N, N), observed and traj (N, N) bool (docs/method.md §12, Inference)."""
        if observed is None or traj is None:
            raise ValueError("the world model needs the crop's observation mask and trajectory cells")
        with self._lock:
            model, first, self._first = self._model, self._first, None  # one set of weights per completion
        if first is not None:
            first[0]["first_inference_s"] = round(time.monotonic() - first[1], 3)
        done = complete(model, bev, observed, traj, tries=self._tries)
        road = done.bev[0]
        return DslpInput(done.bev, road >= ROAD_ONE, road > 0, done.tries)


def load_world_model(path: Path, hmac_key: bytes | None = None) -> tuple[WorldModelNet, Manifest]:
    """Verified world-model weights from a wm-vNNNNNN.json (or a weights directory: its newest one)."""
    if path.is_dir():
        names = sorted(p.name for p in path.glob("wm-v[0-9]*.json"))
        if not names:
            raise WeightsError(f"{path}: no wm-vNNNNNN.json in it; train the world model first or turn "
                               "[agent.world_model] enabled off")
        path = path / names[-1]
    return read_verified(path, "world_model", f"world-model weights {path}", hmac_key)


def make_dslp_input(cfg: WorldModelConfig, weights: Path | None, hmac_key: bytes | None,
                    grid: Grid) -> PartialInput | CompletedInput:
    """The DSLP input stage of `[agent.world_model]` for crops on `grid`; enabled, `weights` must hold world-model
    weights for that grid."""
    if not cfg.enabled:
        return PartialInput()
    if weights is None:
        raise WeightsError("[agent.world_model] enabled needs --weights pointing at a weights directory with "
                           "wm-vNNNNNN files")
    model, manifest = load_world_model(weights, hmac_key)
    log.info("world model wm-v%d completes the crops (%d tries)", manifest.version, cfg.tries)
    return CompletedInput(model, manifest, cfg.tries, grid)


def trajectory_cells(paths: Sequence[WorldPath], T_world_base: np.ndarray, stamp_ns: int, past_ns: int,
                     grid: Grid) -> np.ndarray:
    """(N, N) bool: the paths' last `past_ns` up to `stamp_ns` drawn 1 px wide in the heading-up crop
    around T_world_base (the conditioning trajectories of docs/method.md §12: observed up to t_s only)."""
    trajectories = [t for p in paths for t in to_sample(p, T_world_base, stamp_ns, stamp_ns - past_ns, stamp_ns,
                                                          grid.extent_m / 2)]
    return draw_polylines([t.xy_m.astype(np.float64) for t in trajectories], grid, width_px=1)
