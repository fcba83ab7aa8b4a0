"""Ground truth for evaluation (never for training): lanes with successors and the drivable area.

Everything is exported in the run's world frame (the robot's first pose), docs/architecture.md, "Run directory";
where the net has a map projection the files are written in WGS84 with georef.json beside them (agent/run_dir.py).
"""

from __future__ import annotations

import json
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import mapping

from agent.run_dir import Georef, to_file_form, write_georef
from agent.sources.sim.network import Lane, RoadNetwork


def net_georef(world: str, net_path: Path, T_world_net: np.ndarray) -> Georef | None:
    """The run frame's georef from the net's `<location>`, or None for a net without a projection (generated towns)."""
    for _, elem in ElementTree.iterparse(net_path, events=("start",)):  # <location> precedes the first edge
        if elem.tag == "location":
            proj = elem.get("projParameter", "!")
            if proj == "!":
                return None
            offset = tuple(float(v) for v in elem.get("netOffset", "0,0").split(","))
            return Georef.from_net(world, proj, offset, np.linalg.inv(T_world_net))
        if elem.tag in ("edge", "junction"):
            break
    return None


def to_world(xy: np.ndarray, T_world_net: np.ndarray) -> np.ndarray:
    """(K, 2) network-frame points -> (K, 2) world frame."""
    return xy @ T_world_net[:2, :2].T + T_world_net[:2, 3]


def lanes_geojson(net: RoadNetwork, T_world_net: np.ndarray, decimals: int | None = 3) -> dict:
    """Every drivable lane and junction connection as a directed LineString with id, successors, width.

    `decimals=None` keeps full precision (what tools/publish_sim.py serves, so gt lanes match in-process ones).
    """
    features = []
    for lane in net.lanes.values():
        xy = to_world(lane.shape, T_world_net)
        coords = (xy if decimals is None else np.round(xy, decimals)).tolist()
        features.append({
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": coords},
            "properties": {"id": lane.id, "successors": list(lane.successors), "width": lane.width_m,
                           "edge": lane.edge_id, "internal": lane.internal, "speed_mps": lane.speed_mps},
        })
    return {"type": "FeatureCollection", "features": features}


def network_from_geojson(text: str) -> RoadNetwork:
    """The lanes of a `lanes_geojson` text as a lanes-only network (what a simulated robot serves on zenoh)."""
    lanes = {}
    for f in json.loads(text)["features"]:
        p = f["properties"]
        shape = np.asarray(f["geometry"]["coordinates"], np.float64)[:, :2]
        lanes[p["id"]] = Lane(id=p["id"], edge_id=p["edge"], index=0, internal=bool(p["internal"]), shape=shape,
                              width_m=float(p["width"]), speed_mps=float(p["speed_mps"]),
                              successors=tuple(p["successors"]))
    xy = np.concatenate([lane.shape for lane in lanes.values()]) if lanes else np.zeros((1, 2))
    return RoadNetwork(lanes=lanes, edges={}, reverse={}, junctions=(), bounds=(*xy.min(0), *xy.max(0)))


def drivable_geojson(road_area: shapely.Geometry, T_world_net: np.ndarray) -> dict:
    """The road surface (lanes and junctions) as one (Multi)Polygon."""
    a, b, c, d = T_world_net[0, 0], T_world_net[0, 1], T_world_net[1, 0], T_world_net[1, 1]
    world = affinity.affine_transform(road_area, [a, b, c, d, T_world_net[0, 3], T_world_net[1, 3]])
    return {"type": "FeatureCollection",
            "features": [{"type": "Feature", "geometry": mapping(world), "properties": {"kind": "drivable"}}]}


def write_ground_truth(gt_dir: Path, net: RoadNetwork, road_area: shapely.Geometry, T_world_net: np.ndarray,
                       georef: Georef | None) -> None:
    """Write gt/lanes.geojson and gt/drivable.geojson, and georef.json beside gt/ where the world has one."""
    gt_dir.mkdir(parents=True, exist_ok=True)
    if georef is not None:
        write_georef(gt_dir.parent, georef)  # first: a reader of the run directory finds it with the files
    (gt_dir / "lanes.geojson").write_text(json.dumps(to_file_form(lanes_geojson(net, T_world_net), georef)))
    (gt_dir / "drivable.geojson").write_text(json.dumps(to_file_form(drivable_geojson(road_area, T_world_net),
                                                                     georef)))
