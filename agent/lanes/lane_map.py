"""The global lane map: graphs fitted on fused world tiles, joined across tile borders.

Beyond the paper, which stops at per-frame graphs. Each changed tile is fitted in a window of one
field (51.2 m) centred on it, so lanes crossing its border are fitted with context; the edges are
clipped to the tile and become lanes. Lanes link to successors whose start lies within
`join_distance_m` of their end with a similar heading, which joins the pieces of neighbouring
tiles and the edges meeting at a split or merge alike. A refitted tile's lanes keep the ids of the
old lanes they lie on; a tile whose evidence did not change is not refitted, so its ids stay.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import shapely
from scipy.spatial import cKDTree

from agent.lanes.config import LaneMapConfig
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.graph import Lanes
from agent.lanes.world_field import Tile, WorldField
from core.errors import ConfigError

log = logging.getLogger(__name__)

_MAX_JOIN_TURN_RAD = np.radians(45.0)


@dataclass(frozen=True, slots=True)
class MapLane:
    """One directed lane of the map."""

    id: int
    xy_m: np.ndarray  # (K, 2) float64 world frame, in driving direction
    successors: tuple[int, ...]  # lane ids
    nll_per_m: float  # S-bar of the graph edge it was cut from, nats/m
    model_version: str  # weights version of the latest field fused into its tile
    segment: int = 0  # the run's segment between pose jumps whose fields it was fitted on (agent/lanes/segments.py)


class LaneIds:
    """Hands out lane ids; the maps of a run's segments share one, so ids stay unique across them."""

    def __init__(self) -> None:
        self._next = 0

    def take(self) -> int:
        """A new id."""
        self._next += 1
        return self._next - 1


class LaneMap:
    """Fuses fields into world tiles and keeps the lane graph of what has been seen."""

    def __init__(self, cfg: LaneMapConfig, fitter: LaneGraphFitter, segment: int = 0,
                 ids: LaneIds | None = None) -> None:
        """`segment`: carried by every lane; `ids`: the counter shared with the other segments' maps."""
        self.cfg, self._fitter = cfg, fitter
        self.segment = segment
        self._ids = ids if ids is not None else LaneIds()
        self.field = WorldField(cfg, fitter.grid)
        if 2 * self.field.tile_px > fitter.grid.size_px:
            raise ConfigError(
                f"[agent.lanes.map] tile_m = {cfg.tile_m} m is more than half the {fitter.grid.extent_m} m"
                " field: lanes need a margin around each tile; set tile_m to at most half the field extent"
            )
        self._fitted: dict[Tile, np.ndarray] = {}  # tile -> its fused SLP at the last fit (NaN: unknown)
        self._lanes: dict[Tile, list[MapLane]] = {}
        self._stale: dict[Tile, list[MapLane]] = {}  # moved lanes waiting to hand their ids on
        self._version: dict[Tile, str] = {}
        self._fit_at: dict[Tile, int] = {}  # tile -> the update that last fitted it
        self._updates = 0

    def accumulate(
        self,
        slp,
        dp,
        feasible,
        T_world_sample,
        *,
        observed=None,
        anchor=0,
        T_world_anchor=None,
        model_version: str = "",
    ) -> None:
        """Fuse one field cropped around the ego pose T_world_sample (4, 4); see `WorldField.accumulate`."""
        before = {k: d.version for k, d in self.field.tiles.items()}
        self.field.accumulate(
            slp, dp, feasible, T_world_sample, observed=observed, anchor=anchor, T_world_anchor=T_world_anchor
        )
        for key, data in self.field.tiles.items():
            if before.get(key) != data.version:
                self._version[key] = model_version

    def reanchor(self, T_world_anchor: dict[int, np.ndarray]) -> None:
        """Follow a loop closure: tiles move with their anchors, their lanes wait to hand on their ids."""
        for key, delta in self.field.reanchor(T_world_anchor).items():
            for lane in self._lanes.pop(key, []):
                xy = lane.xy_m @ delta[:2, :2].T + delta[:2, 3]
                self._stale.setdefault(self._tile_of(xy[len(xy) // 2]), []).append(replace(lane, xy_m=xy))
            self._fitted.pop(key, None)

    def update(self, max_refits: int | None = None) -> bool:
        """Refit tiles whose evidence changed (at most `max_refits`, longest unfitted first), relink;
        True if any lane changed.

        The live loop bounds the refits per update so one inference costs a bounded time
        (a drive into new ground dirties many tiles at once); the rest stay changed for the next update.
        """
        dirty = sorted((k for k in self.field.tiles if self._changed(k)), key=lambda k: self._fit_at.get(k, -1))
        dirty = dirty[:max_refits] if max_refits is not None else dirty
        dirty += [k for k in self._stale if k not in self.field.tiles]  # moved away: lanes vanish, no fit
        if not dirty:
            return False
        self._updates += 1
        for key in dirty:
            old = self._lanes.pop(key, []) + self._stale.pop(key, [])
            new = self._fit_tile(key) if key in self.field.tiles else []
            self._lanes[key] = self._keep_ids(new, old)
            if key in self.field.tiles:
                self._fitted[key] = self._snapshot(key)
                self._fit_at[key] = self._updates
        self._link()
        log.debug("lane map: %d tiles refitted, %d lanes", len(dirty), len(self.lanes()))
        return True

    def lanes(self) -> tuple[MapLane, ...]:
        """Every lane, by id."""
        return tuple(sorted((lane for ls in self._lanes.values() for lane in ls), key=lambda lane: lane.id))

    def as_lanes(self) -> Lanes:
        """The map as `Lanes` (for the map metrics)."""
        lanes = self.lanes()
        index = {lane.id: i for i, lane in enumerate(lanes)}
        return Lanes(
            tuple(lane.xy_m for lane in lanes),
            tuple(tuple(index[s] for s in lane.successors) for lane in lanes),
        )

    def _snapshot(self, key: Tile) -> np.ndarray:
        sums = self.field.tiles[key].sums
        known = sums[..., 0] >= self.cfg.min_weight
        return np.where(known, sums[..., 1] / np.maximum(sums[..., 0], 1e-12), np.nan)

    def _changed(self, key: Tile) -> bool:
        """A tile is refitted when more than refit_area_change of its cells became known (or unknown)
        or its fused SLP moved by more than refit_change where it was known before."""
        if key in self._stale or key not in self._fitted:
            return True
        now, then = self._snapshot(key), self._fitted[key]
        if np.mean(np.isnan(now) != np.isnan(then)) > self.cfg.refit_area_change:
            return True
        return bool(np.nanmax(np.abs(now - then), initial=0.0) > self.cfg.refit_change)

    def _tile_of(self, xy: np.ndarray) -> Tile:
        i, j = np.floor(xy / self.field.tile_m).astype(int)
        return int(i), int(j)

    def _fit_tile(self, key: Tile) -> list[MapLane]:
        """Fit a field-sized window centred on the tile; keep the edges' parts inside the tile."""
        grid = self._fitter.grid
        lo = self.field.tile_origin_m(key)
        centre = lo + self.field.tile_m / 2
        half = grid.extent_m / 2
        slp, dp, feasible, weight = self.field.fused(centre + np.array([-half, half]), grid.size_px)
        graph = self._fitter.fit(slp, dp, feasible, known=weight >= self.cfg.min_weight)
        out = []
        for edge in graph.edges:
            line = shapely.LineString(edge.xy_m + centre)
            clipped = shapely.clip_by_rect(
                line, lo[0], lo[1], lo[0] + self.field.tile_m, lo[1] + self.field.tile_m
            )
            for part in shapely.get_parts(clipped):
                xy = shapely.get_coordinates(part)
                if (
                    part.geom_type == "LineString"
                    and len(xy) >= 2
                    and part.length > 0.5 * self.cfg.join_distance_m
                ):
                    out.append(MapLane(-1, xy, (), edge.nll_per_m, self._version.get(key, ""), self.segment))
        return out

    def _keep_ids(self, new: list[MapLane], old: list[MapLane]) -> list[MapLane]:
        """Each new lane takes the id of the old lane it lies on (mean distance, same way), else a new id."""
        cands = []
        for a, lane in enumerate(new):
            for b, prev in enumerate(old):
                same_way = np.dot(lane.xy_m[-1] - lane.xy_m[0], prev.xy_m[-1] - prev.xy_m[0]) > 0
                d = shapely.distance(shapely.points(lane.xy_m), shapely.LineString(prev.xy_m)).mean()
                if same_way and d < self.cfg.id_match_m:
                    cands.append((d, a, b))
        ids: dict[int, int] = {}
        used: set[int] = set()
        for _, a, b in sorted(cands):
            if a not in ids and b not in used:
                ids[a] = old[b].id
                used.add(b)
        out = []
        for a, lane in enumerate(new):
            if a not in ids:
                ids[a] = self._ids.take()
            out.append(replace(lane, id=ids[a]))
        return out

    def _link(self) -> None:
        """Successors: lanes starting at a lane's end node, or within join_distance_m of its end heading alike."""
        lanes = self.lanes()
        if not lanes:
            return
        starts = np.array([lane.xy_m[0] for lane in lanes])
        tree = cKDTree(starts)
        succ: dict[int, tuple[int, ...]] = {}
        for lane in lanes:
            out_dir = lane.xy_m[-1] - lane.xy_m[-2]
            near = tree.query_ball_point(lane.xy_m[-1], self.cfg.join_distance_m)
            # edges of one fitted graph meeting at a node share its exact point: successors whatever the
            # headings of their last and first few centimetres; pieces from different windows must agree
            ahead = [
                k for k in near
                if np.array_equal(starts[k], lane.xy_m[-1])
                or _angle(out_dir, lanes[k].xy_m[1] - lanes[k].xy_m[0]) < _MAX_JOIN_TURN_RAD
            ]  # fmt: skip
            succ[lane.id] = tuple(sorted(lanes[k].id for k in ahead if lanes[k].id != lane.id))
        for key, ls in self._lanes.items():
            self._lanes[key] = [replace(lane, successors=succ[lane.id]) for lane in ls]


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    cos = np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))
