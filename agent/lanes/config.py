"""`[agent.lanes]`: the maximum-likelihood lane graph fit and the global lane map (docs/method.md §9).

Every length is in metres; `PixelParams` derives the pixel values for a grid, so the fast profile
(0.4 m/px) keeps the method unchanged (docs/method.md §13, Fast profile).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from pydantic import Field, model_validator

from core.config import Section

if TYPE_CHECKING:  # the config stays importable without opencv and shapely
    from agent.lanes.raster import Grid


class LaneGraphConfig(Section):
    """The graph fit on one DSLP field (docs/method.md §9)."""

    search_resolution_m: float = Field(0.4, gt=0)  # entry/exit search grid
    border_strip_m: float = Field(0.8, gt=0)
    nms_window_m: float = Field(4.8, gt=0)
    min_slp: float = Field(0.05, ge=0, lt=1)  # entry/exit SLP floor
    min_direction_mass: float = Field(0.4, gt=0, lt=1)  # p_out / p_in threshold of the direction test
    max_border_points: int = Field(16, ge=1)  # ours: entries (and exits) kept per field, strongest SLP first
    min_pair_distance_m: float = Field(9.6, ge=0)
    control_points: int = Field(1000, ge=1)
    control_sigma_frac: float = Field(0.3, gt=0)  # sigma of the control points / frame side
    bezier_steps: int = Field(100, ge=4)
    arc_samples: int = Field(34, ge=4)  # of the bezier_steps samples, these tabulate arc length (ours)
    resample_step_m: float = Field(2.0, gt=0)  # path score points
    tangent_handles: int = Field(
        16, ge=0
    )  # ours: a x b grid of DP-tangent cubic candidates per pair; 0 = off
    coarse_keep: int = Field(16, ge=1)  # ours: per pair and family, the coarse best that get the exact S
    refine_sigmas_m: tuple[float, ...] = (1.0, 0.3)  # ours: perturbation rounds around each winner
    refine_samples: int = Field(64, ge=1)  # perturbations per round and pair
    max_nll_per_m: float = Field(2.0, gt=0)  # tau_m, docs/method.md §9 (b): 0.93 x the uninformed field's 2.14 nats/m
    support_half_bins: int = Field(1, ge=0)  # ours: the DP supports a heading with mass in +-this many bins
    max_unsupported_m: float = Field(1.0, ge=0)  # ours: longest stretch of a kept path without that support
    trace_half_width_m: float = Field(4.0, ge=0)  # ours: unsupported paths re-traced within this of the Bezier; 0 off
    trace_step_m: float = Field(1.0, gt=0)  # ours: ... with a vertex this often (trace.py)
    split_distance_m: float = Field(1.0, gt=0)
    split_angle_deg: float = Field(30.0, gt=0, le=180)
    u_turn_angle_deg: float = Field(150.0, gt=90, le=180)
    lane_change_m: float = Field(4.0, ge=0)  # ours: paths into one exit from entries this close: keep one
    fan_out_m: float = Field(2.5, ge=0)  # ours: ... and from one entry to exits this close (under a lane)
    edge_step_m: float = Field(0.5, gt=0)  # vertex spacing of output polylines
    ridge_half_width_m: float = Field(0.6, ge=0)  # ours: kept paths move onto the SLP ridge within this (ridge.py)
    ridge_smooth_m: float = Field(2.0, gt=0)  # ours: ... with their moves smoothed over this length
    ridge_iterations: int = Field(5, ge=0)  # ours: ... in this many rounds; 0 = keep the Bezier curves
    seed: int = 0  # control points are drawn once per fitter from this seed
    chunk_mib: float = Field(64.0, gt=0)  # working-memory bound of the vectorised path search

    @model_validator(mode="after")
    def _subset(self) -> LaneGraphConfig:
        if self.arc_samples > self.bezier_steps:
            raise ValueError("arc_samples must not exceed bezier_steps: it is a subset of those samples")
        return self


class LaneMapConfig(Section):
    """The world-frame lane map fused from successive fields (beyond the paper, docs/method.md §9)."""

    tile_m: float = Field(25.6, gt=0)  # world tiles; each is fitted in a window of one field around it
    half_life_updates: float = Field(
        20.0, gt=0
    )  # recency: a tile's old evidence halves after this many updates
    unobserved_weight: float = Field(0.2, ge=0, le=1)  # weight of unobserved cells relative to observed ones
    join_distance_m: float = Field(1.5, gt=0)  # lane ends closer than this across a tile border are joined
    id_match_m: float = Field(
        1.0, gt=0
    )  # a refitted lane keeps the id of an old one within this mean distance
    refit_change: float = Field(0.05, ge=0)  # a tile is refitted once its fused SLP moved this much
    refit_area_change: float = Field(0.1, ge=0, le=1)  # ... or once this share of its cells became known
    min_weight: float = Field(0.1, gt=0)  # cells with less accumulated weight count as unseen (not feasible)


class LanesSection(Section):
    """`[agent.lanes]`: the local graph fit and the global lane map."""

    graph: LaneGraphConfig = LaneGraphConfig()
    map: LaneMapConfig = LaneMapConfig()


@dataclass(frozen=True, slots=True)
class PixelParams:
    """The pixel values of a `LaneGraphConfig` on one grid (docs/method.md §9, default-profile values)."""

    search_factor: int  # full-res px per search px: 2 at 0.2 m/px, 1 at 0.4 m/px
    strip_px: int  # search grid
    nms_half_px: int  # search grid; the NMS window is 2 h + 1, centred
    pair_distance_px: float  # full grid
    sigma_px: float  # full grid
    split_distance_px: float

    @classmethod
    def of(cls, cfg: LaneGraphConfig, grid: Grid) -> PixelParams:
        """Derive the pixel constants for `grid`; the search grid is never finer than the field."""
        factor = max(1, round(cfg.search_resolution_m / grid.resolution_m))
        search_m = factor * grid.resolution_m
        return cls(
            search_factor=factor,
            strip_px=max(1, round(cfg.border_strip_m / search_m)),
            nms_half_px=max(1, round(cfg.nms_window_m / search_m / 2)),
            pair_distance_px=cfg.min_pair_distance_m / grid.resolution_m,
            sigma_px=cfg.control_sigma_frac * grid.size_px,
            split_distance_px=cfg.split_distance_m / grid.resolution_m,
        )
