"""Lane maps and lane graphs as GeoJSON text: what `dslp/<robot>/lane_map` and `lane_map.geojson` carry.

Directed LineStrings in the run's world frame (ENU metres from the robot's first pose, docs/architecture.md,
"Run directory"), with properties id, successors, nll_per_m, model_version and segment (the run's part between
pose jumps it was mapped in). Coordinates are local metres, not WGS84; the collection says so in its foreign
member `frame`.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence

import numpy as np

from agent.lanes.graph import LaneGraph, Lanes
from agent.lanes.lane_map import MapLane
from agent.lanes.raster import T_world_grid
from core.errors import CodecError

log = logging.getLogger(__name__)

FRAME = "world: ENU metres from the run's first robot pose"


def graph_lanes(graph: LaneGraph, T_world_sample: np.ndarray, model_version: str = "") -> list[MapLane]:
    """A local lane graph's edges as world-frame lanes (for `dslp/<robot>/lane_graph`); edge id = lane id.

    `T_world_sample` is the ego pose at t_s (x ahead) that the graph's field was cropped around.
    """
    T = T_world_grid(T_world_sample)
    R, t = T[:2, :2], T[:2, 3]
    succ = graph.successors()
    return [MapLane(e.id, e.xy_m @ R.T + t, succ[e.id], e.nll_per_m, model_version) for e in graph.edges]


def lanes_to_geojson(lanes: Sequence[MapLane]) -> str:
    """A FeatureCollection of the lanes, one LineString each, rounded to the millimetre."""
    features = [
        {
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": np.round(lane.xy_m, 3).tolist()},
            "properties": {
                "id": lane.id,
                "successors": list(lane.successors),
                "nll_per_m": round(float(lane.nll_per_m), 4),
                "model_version": lane.model_version,
                "segment": lane.segment,
            },
        }
        for lane in lanes
    ]
    return json.dumps({"type": "FeatureCollection", "frame": FRAME, "features": features})


def geojson_to_lanes(text: str) -> Lanes:
    """Directed lanes (and successor indices) from lane-map or ground-truth GeoJSON with id/successors."""
    try:
        features = json.loads(text)["features"]
        ids = [f["properties"]["id"] for f in features]
        index = {lane_id: i for i, lane_id in enumerate(ids)}
        xy = tuple(np.asarray(f["geometry"]["coordinates"], dtype=np.float64)[:, :2] for f in features)
        succ = tuple(tuple(index[s] for s in f["properties"]["successors"] if s in index) for f in features)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise CodecError(f"not a lane GeoJSON (LineStrings with properties id and successors): {e}") from None
    return Lanes(xy, succ)
