"""The agent's publishers on the docs/architecture.md key expressions: pose, lane graph, lane map, field, status.

Pose and field are codec records, lane graph and lane map GeoJSON text in the world frame
(agent/lanes/geojson.py), status JSON. Every publisher drops rather than blocks when a subscriber
is slow (zenoh's default congestion control), so the frame loop never waits on a consumer.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence

import numpy as np
import zenoh

from agent.lanes.geojson import lanes_to_geojson
from agent.lanes.lane_map import MapLane
from agent.live.inference import InferenceResult
from agent.records import Status
from replay.codec import encode
from replay.schema import FIELD, LANE_GRAPH, LANE_MAP, POSE, STATUS, Field, Pose, key, to_unit_u8

log = logging.getLogger(__name__)


class AgentBus:
    """Verbs: `publish_pose`, `publish_inference`, `publish_status`; `close` undeclares."""

    def __init__(self, session: zenoh.Session, robot_id: str, resolution_m: float) -> None:
        self._res = resolution_m
        json_enc, raw = zenoh.Encoding.APPLICATION_JSON, zenoh.Encoding.APPLICATION_OCTET_STREAM
        self._pose = session.declare_publisher(key(POSE, robot=robot_id), encoding=raw)
        self._field = session.declare_publisher(key(FIELD, robot=robot_id), encoding=raw)
        self._graph = session.declare_publisher(key(LANE_GRAPH, robot=robot_id), encoding=json_enc)
        self._map = session.declare_publisher(key(LANE_MAP, robot=robot_id), encoding=json_enc)
        self._status = session.declare_publisher(key(STATUS, robot=robot_id), encoding=json_enc)

    def publish_pose(self, stamp_ns: int, T_world_base: np.ndarray) -> None:
        """The latest optimised pose."""
        self._pose.put(encode(Pose(stamp_ns, T_world_base)))

    def publish_inference(self, result: InferenceResult) -> None:
        """Field and local lane graph of one inference; the lane map when it changed."""
        job = result.job
        self._field.put(encode(Field(job.stamp_ns, job.T_world_base, self._res, result.model_version,
                                     to_unit_u8(result.slp), to_unit_u8(result.dp))))
        self._graph.put(lanes_to_geojson(result.lanes_world))
        if result.lane_map is not None:
            self.publish_lane_map(result.lane_map)

    def publish_lane_map(self, lanes: Sequence[MapLane]) -> str:
        """The global lane map as GeoJSON (also returned)."""
        text = lanes_to_geojson(lanes)
        self._map.put(text)
        return text

    def publish_status(self, status: Status) -> None:
        """The 1 Hz status JSON."""
        self._status.put(json.dumps(status.to_json()))

    def close(self) -> None:
        """Undeclare every publisher."""
        for pub in (self._pose, self._field, self._graph, self._map, self._status):
            pub.undeclare()
