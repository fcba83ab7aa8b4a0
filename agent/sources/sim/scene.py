"""The static 2.5D town around a SUMO network: road surface, markings, curbs, buildings, street furniture.

Everything is in the network frame. Ground surfaces are shapely polygons per material (rendered
to a raster by `ground.py`); everything that stands up is a vertical prism (`raycast.Walls`).
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.ops import substring

from agent.sources.sim import materials as mat
from agent.sources.sim.config import SceneConfig
from agent.sources.sim.network import Edge, RoadNetwork
from agent.sources.sim.raycast import Walls, box_walls, polygon_walls, polyline_walls

log = logging.getLogger(__name__)

PARKED_OWNER_BASE = 1_000_000  # owner ids of parked cars; moving vehicles use their frame index
DASH_M, GAP_M = 3.0, 6.0  # dashed lane dividers
PARKED_SIZE_M = (4.4, 1.8, 1.5)


@dataclass(frozen=True, slots=True)
class GroundLayers:
    """Ground polygons, painted in this order over terrain."""

    sidewalk_zone: shapely.Geometry  # road buffered by the sidewalk width (holes are terrain)
    road_parts: tuple[Polygon, ...]  # lane and junction surfaces
    paint_white: tuple[Polygon, ...]
    paint_yellow: tuple[Polygon, ...]


@dataclass(frozen=True, slots=True)
class ParkedCars:
    """Static vehicles along the curbs (they are detected and belong in the static-vehicle layer)."""

    center_xy: np.ndarray  # (P, 2) float64 network frame
    yaw_rad: np.ndarray  # (P,) float64 CCW from +x
    owner: np.ndarray  # (P,) int32, PARKED_OWNER_BASE + i


@dataclass(frozen=True, slots=True)
class Scene:
    """The static world: ground layers, standing walls, parked cars and the drivable area."""

    ground: GroundLayers
    walls: Walls  # buildings, curbs, poles, trees, parked cars
    parked: ParkedCars
    road_area: shapely.Geometry  # union of lane and junction surfaces
    building_count: int


def build_scene(net: RoadNetwork, cfg: SceneConfig, seed: int, buildings_path: Path | None) -> Scene:
    """Lay out the town around `net`; the same seed gives the same town."""
    rng = np.random.default_rng([seed, 11])
    lanes = [shapely.buffer(LineString(ln.shape), ln.width_m / 2, cap_style="flat") for ln in net.lanes.values()]
    junctions = [shapely.make_valid(Polygon(j)) for j in net.junctions]
    # make_valid can return lines or collections for degenerate OSM junction outlines: keep the polygons
    road_parts = tuple(p for g in lanes + junctions for p in polygons(g))
    road = shapely.union_all(road_parts)
    road_prep = shapely.prepared.prep(road.buffer(0.05))
    curb_lines = _boundary_lines(road.simplify(0.05))
    white, yellow = _markings(net, cfg.marking_width_m)
    walls = [polyline_walls(curb_lines, 0.0, cfg.curb_height_m, mat.ID["curb"], -1)]
    if buildings_path is not None:
        footprints = _osm_buildings(buildings_path)
    else:
        footprints = _place_buildings(net, cfg, rng, shapely.prepared.prep(road.buffer(cfg.sidewalk_width_m + 0.5)))
    if footprints:
        heights = rng.uniform(*cfg.building_height_m, len(footprints))
        walls.append(polygon_walls([np.asarray(p.exterior.coords) for p in footprints], np.zeros(len(footprints)),
                                   heights, rng.choice(mat.BUILDINGS, len(footprints)),
                                   np.full(len(footprints), -1, np.int32)))
    furniture, parked = _street_furniture(net, cfg, rng, road_prep)
    walls += furniture
    if buildings_path is not None:
        walls += _osm_furniture(buildings_path, rng, road_prep)
    ground = GroundLayers(road.buffer(cfg.sidewalk_width_m), road_parts, tuple(white), tuple(yellow))
    log.info("scene: %d buildings, %d curb lines, %d parked cars, %d walls", len(footprints), len(curb_lines),
             len(parked.owner), sum(len(w.z_min) for w in walls))
    return Scene(ground, Walls.concat(walls), parked, road, len(footprints))


def polygons(geom: shapely.Geometry) -> list[Polygon]:
    """The non-empty polygons inside any geometry."""
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [geom]
    return [p for g in getattr(geom, "geoms", []) for p in polygons(g)]


def _boundary_lines(geom: shapely.Geometry) -> list[np.ndarray]:
    polys = getattr(geom, "geoms", [geom])
    rings = [r for p in polys if isinstance(p, Polygon) for r in (p.exterior, *p.interiors)]
    return [np.asarray(r.coords) for r in rings]


def _offset(shape: np.ndarray, dist: float) -> LineString | None:
    """The polyline `dist` metres to the left (negative: right) of `shape`."""
    line = LineString(shape).offset_curve(dist, join_style="mitre", mitre_limit=2.0)
    if line.is_empty or line.geom_type != "LineString" or line.length < 1.0:
        return None
    return line


def _dashes(line: LineString) -> list[LineString]:
    starts = np.arange(GAP_M / 2, line.length - 0.5, DASH_M + GAP_M)
    return [substring(line, s, min(s + DASH_M, line.length)) for s in starts]


def _markings(net: RoadNetwork, width: float) -> tuple[list[Polygon], list[Polygon]]:
    """Dashed dividers, solid edge lines, double yellow centre lines and stop lines."""
    white: list[LineString] = []
    yellow: list[LineString] = []
    for edge in net.edges.values():
        lanes = [net.lanes[i] for i in edge.lane_ids]
        if (right := _offset(lanes[0].shape, -lanes[0].width_m / 2)) is not None:
            white.append(right)
        for lane in lanes[:-1]:
            if (divider := _offset(lane.shape, lane.width_m / 2)) is not None:
                white += _dashes(divider)
        left = lanes[-1]
        two_way = edge.id in net.reverse
        inset = 2 * width if two_way else 0.0  # the two yellow lines sit 2 line-widths apart, centred
        if (line := _offset(left.shape, left.width_m / 2 - inset / 2)) is not None:
            (yellow if two_way else white).append(line)
        if edge.stops_at_end:
            white += _stop_lines(lanes)
    polys = [[shapely.buffer(g, width / 2, cap_style="flat") for g in lines if g.length > 0]
             for lines in (white, yellow)]
    return [p for p in polys[0] if not p.is_empty], [p for p in polys[1] if not p.is_empty]


def _stop_lines(lanes: list) -> list[LineString]:
    out = []
    for lane in lanes:
        p, q = lane.shape[-2], lane.shape[-1]
        seg = np.linalg.norm(q - p)
        if seg < 2.0:
            continue
        t = (q - p) / seg
        n = np.array([-t[1], t[0]])
        c = q - t * 1.0  # a stop line 1 m before the junction, 0.4 m wide (drawn as 3 strokes)
        for k in (-1, 0, 1):
            cc = c + t * k * 0.12
            out.append(LineString([cc - n * lane.width_m / 2, cc + n * lane.width_m / 2]))
    return out


def _osm_buildings(path: Path) -> list[Polygon]:
    polys = []
    for el in ET.parse(path).getroot().iter("poly"):
        if not el.get("type", "").startswith("building"):
            continue
        xy = np.array([[float(v) for v in p.split(",")[:2]] for p in el.get("shape", "").split()])
        if len(xy) >= 3 and (poly := shapely.make_valid(Polygon(xy))).geom_type == "Polygon" and poly.area > 4:
            polys.append(shapely.orient_polygons(poly))
    return polys


def _edge_sides(net: RoadNetwork, edge: Edge) -> list[tuple[np.ndarray, float]]:
    """(centreline, signed offset to the road edge) for each kerb side this edge is responsible for."""
    right = net.lanes[edge.lane_ids[0]]
    sides = [(right.shape, -right.width_m / 2)]
    if edge.id not in net.reverse:  # one-way street: nobody else furnishes its left side
        left = net.lanes[edge.lane_ids[-1]]
        sides.append((left.shape, left.width_m / 2))
    return sides


def _place_buildings(net: RoadNetwork, cfg: SceneConfig, rng: np.random.Generator, keep_out) -> list[Polygon]:
    """Rectangular buildings along every street, with gaps and setbacks, never on a road or sidewalk."""
    placed: list[Polygon] = []
    grid: dict[tuple[int, int], list[int]] = {}
    for edge in net.edges.values():
        for shape, off in _edge_sides(net, edge):
            sign = np.sign(off)
            base = _offset(shape, off + sign * (cfg.sidewalk_width_m + rng.uniform(*cfg.building_setback_m)))
            if base is None:
                continue
            s = rng.uniform(0, cfg.building_gap_m[1])
            while s < base.length:
                front, depth = rng.uniform(*cfg.building_frontage_m), rng.uniform(*cfg.building_depth_m)
                rect = _rectangle(base, s, min(front, base.length - s), depth * sign)
                s += front + rng.uniform(*cfg.building_gap_m)
                if rect is None or keep_out.intersects(rect) or _overlaps(rect, placed, grid):
                    continue
                _insert(rect, placed, grid)
    return placed


def _rectangle(line: LineString, s: float, length: float, depth: float) -> Polygon | None:
    if length < 4.0:
        return None
    a, b = np.asarray(line.interpolate(s).coords[0]), np.asarray(line.interpolate(s + length).coords[0])
    t = b - a
    if np.linalg.norm(t) < 3.0:
        return None
    n = np.array([-t[1], t[0]]) / np.linalg.norm(t)
    poly = Polygon([a, b, b + n * depth, a + n * depth])
    return shapely.orient_polygons(poly)


def _cells(poly: Polygon, cell: float = 50.0):
    x0, y0, x1, y1 = poly.bounds
    cols, rows = range(int(x0 // cell), int(x1 // cell) + 1), range(int(y0 // cell), int(y1 // cell) + 1)
    return [(i, j) for i in cols for j in rows]


def _overlaps(poly: Polygon, placed: list[Polygon], grid: dict) -> bool:
    near = {k for c in _cells(poly) for k in grid.get(c, ())}
    return any(placed[k].intersects(poly) for k in near)


def _insert(poly: Polygon, placed: list[Polygon], grid: dict) -> None:
    for c in _cells(poly):
        grid.setdefault(c, []).append(len(placed))
    placed.append(poly)


def _street_furniture(net: RoadNetwork, cfg: SceneConfig, rng: np.random.Generator,
                      road) -> tuple[list[Walls], ParkedCars]:
    """Street lights, trees on some streets, and parked cars half on the kerb."""
    poles, trees, cars = [], [], []
    for edge in net.edges.values():
        leafy = rng.random() < cfg.tree_street_share
        for shape, off in _edge_sides(net, edge):
            sign = np.sign(off)
            poles += _along(shape, off + sign * 0.5, cfg.pole_spacing_m, rng, road, clearance=0.3)
            if leafy:
                trees += _along(shape, off + sign * 0.7 * cfg.sidewalk_width_m, cfg.tree_spacing_m, rng, road, 0.4)
            spacing = 1000.0 / cfg.parked_cars_per_km if cfg.parked_cars_per_km > 0 else np.inf
            cars += _along(shape, off + sign * (PARKED_SIZE_M[1] / 2 + 0.25), spacing, rng, road,
                           clearance=PARKED_SIZE_M[1] / 2, jitter=True)
    walls = []
    if poles:
        walls.append(_pole_walls(np.array([q[0] for q in poles]), 0.25, 7.0))
    if trees:
        walls += _tree_walls(np.array([q[0] for q in trees]), rng)
    cars = _thin(cars, 5.0)
    center = np.array([c[0] for c in cars]).reshape(-1, 2)
    yaw = np.array([c[1] for c in cars], np.float64)
    owner = (PARKED_OWNER_BASE + np.arange(len(cars))).astype(np.int32)
    if len(cars):
        length, width, height = PARKED_SIZE_M
        walls.append(box_walls(center, np.full(len(cars), length), np.full(len(cars), width), yaw,
                               np.zeros(len(cars)), np.full(len(cars), height),
                               rng.choice(mat.VEHICLES, len(cars)), owner))
    return walls, ParkedCars(center, yaw, owner)


def _pole_walls(xy: np.ndarray, width_m: float, height_m: float) -> Walls:
    """Square metal posts at (K, 2) network-frame positions."""
    k = len(xy)
    return box_walls(xy, np.full(k, width_m), np.full(k, width_m), np.zeros(k), np.zeros(k), np.full(k, height_m),
                     np.full(k, mat.ID["pole_metal"]), np.full(k, -1))


def _tree_walls(xy: np.ndarray, rng: np.random.Generator) -> list[Walls]:
    """A trunk and an octagonal canopy prism per tree at (K, 2) network-frame positions."""
    k = len(xy)
    trunks = box_walls(xy, np.full(k, 0.35), np.full(k, 0.35), np.zeros(k), np.zeros(k), np.full(k, 2.6),
                       np.full(k, mat.ID["bark"]), np.full(k, -1))
    radius = rng.uniform(1.6, 2.6, k)
    rings = [c + r * np.c_[np.cos(a), np.sin(a)] for c, r in zip(xy, radius, strict=True)
             for a in [np.linspace(0, 2 * np.pi, 9)[:-1]]]
    canopies = polygon_walls(rings, np.full(k, 2.6), rng.uniform(5.5, 8.5, k), np.full(k, mat.ID["foliage"]),
                             np.full(k, -1, np.int32))
    return [trunks, canopies]


def _osm_furniture(path: Path, rng: np.random.Generator, road) -> list[Walls]:
    """Trees, lamp and signal posts and sign posts that OSM maps as nodes, except those on the road.

    Nodes of the road itself (a traffic_signals or traffic_sign tag on a junction node) would stand
    in the carriageway, so anything within its clearance of the road surface is dropped.
    """
    spots: dict[str, list[np.ndarray]] = {"tree": [], "pole": [], "sign": []}
    clearance = {"tree": 0.4, "pole": 0.3, "sign": 0.1}
    for el in ET.parse(path).getroot().iter("poi"):
        kind = el.get("type", "")
        if kind in spots:
            xy = np.array([float(el.get("x")), float(el.get("y"))])
            if not road.intersects(shapely.Point(xy).buffer(clearance[kind])):
                spots[kind].append(xy)
    # one post per spot: OSM often maps a sign and its lamp on one node, and overlapping prisms of one
    # height would confuse the ray caster's roof test
    spots = {k: [p for p, _ in _thin([(p, 0.0) for p in v], 1.0)] for k, v in spots.items()}
    walls = []
    if spots["pole"]:
        walls.append(_pole_walls(np.array(spots["pole"]), 0.25, 7.0))
    if spots["sign"]:
        walls.append(_pole_walls(np.array(spots["sign"]), 0.1, 2.8))
    if spots["tree"]:
        walls += _tree_walls(np.array(spots["tree"]), rng)
    log.info("OSM street furniture: %d trees, %d poles, %d signs", *(len(v) for v in spots.values()))
    return walls


def _along(shape: np.ndarray, offset: float, spacing: float, rng, road, clearance: float,
           jitter: bool = False) -> list[tuple[np.ndarray, float]]:
    """Points (and the street's heading) every `spacing` m along a line `offset` from a lane centreline."""
    line = _offset(shape, offset)
    if line is None or not np.isfinite(spacing):
        return []
    if jitter:
        s_all = np.cumsum(rng.exponential(spacing, int(line.length / spacing * 2) + 2))
    else:
        s_all = np.arange(rng.uniform(0, spacing), line.length, spacing)
    out = []
    for s in s_all[s_all < line.length - 1.0]:
        p = np.asarray(line.interpolate(s).coords[0])
        q = np.asarray(line.interpolate(min(s + 1.0, line.length)).coords[0])
        if road.intersects(shapely.Point(p).buffer(clearance)):
            continue
        out.append((p, float(np.arctan2(q[1] - p[1], q[0] - p[0]))))
    return out


def _thin(items: list[tuple[np.ndarray, float]], min_dist: float) -> list[tuple[np.ndarray, float]]:
    kept: list[tuple[np.ndarray, float]] = []
    cells: dict[tuple[int, int], list[np.ndarray]] = {}
    for p, yaw in items:
        c = (int(p[0] // min_dist), int(p[1] // min_dist))
        near = [q for i in (-1, 0, 1) for j in (-1, 0, 1) for q in cells.get((c[0] + i, c[1] + j), ())]
        if all(np.hypot(*(p - q)) >= min_dist for q in near):
            kept.append((p, yaw))
            cells.setdefault(c, []).append(p)
    return kept
