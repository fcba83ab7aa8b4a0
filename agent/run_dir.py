"""The run directory (docs/architecture.md, "Run directory"): created at start, with the resolved config in it.

It also places the run frame on the Earth: where the world has a map projection (a SUMO net with a `<location
projParameter>`, i.e. every OSM world) `georef.json` records the run frame -> WGS84 transform, and the GeoJSON
files a person opens in a GIS tool are WGS84 lon/lat (RFC 7946) carrying that record in the foreign member
`dslp:georef`; elsewhere they stay in local metres of the run frame, marked by `dslp:frame: local` and a `crs`
member naming a local engineering CRS, which GDAL (QGIS, geopandas) reads instead of assuming degrees. Metrics
work in metres: readers go through `read_run_geojson`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from datetime import datetime
from functools import lru_cache
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from pydantic import BaseModel
from pyproj import CRS, Transformer

from core.config import dump_toml
from core.errors import CodecError, ConfigError

GEOREF = "georef.json"  # in the run directory, beside lane_map.geojson
FORMAT = "dslp-georef/1"
LONLAT_DECIMALS = 8  # 1e-8 degree is about 1 mm
METRE_DECIMALS = 3
FRAME_KEY = "dslp:frame"  # "wgs84" or "local"
GEOREF_KEY = "dslp:georef"
DESCRIPTION = ("run frame (x, y metres from the robot's first pose, x ahead) -> SUMO net frame: "
               "net = R(heading_rad) @ run + origin_net_m; net frame -> projection: projected = net - net_offset_m; "
               "projection -> WGS84 lon/lat: the inverse of `proj`")
LOCAL_CRS = {"type": "name", "properties": {"name": (
    'ENGCRS["dslp run frame (local metres, not geo-referenced)",EDATUM["the robot\'s first pose"],'
    'CS[Cartesian,2],AXIS["x (ahead at start)",east,ORDER[1],LENGTHUNIT["metre",1]],'
    'AXIS["y (left at start)",north,ORDER[2],LENGTHUNIT["metre",1]]]')}}


def create_run_dir(out: Path | None, settings: BaseModel) -> Path:
    """Make the run directory (default runs/<timestamp>) and write config.toml into it."""
    run_dir = out if out is not None else Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ConfigError(f"--out {run_dir} exists and is not empty: choose a new directory")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.toml").write_text(dump_toml(settings))
    return run_dir


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically (temp file, then rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


class MetricsLog:
    """metrics.jsonl: one JSON object per wall-clock second, written when the second is over."""

    def __init__(self, path: Path, period_s: float = 1.0) -> None:
        self._file: TextIO = path.open("w")
        self._period = period_s
        self._next = time.monotonic() + period_s

    def due(self) -> bool:
        """True once a period has passed since the last line."""
        return time.monotonic() >= self._next

    def write(self, record: dict[str, Any]) -> None:
        """Append one line and start the next period."""
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        self._next = time.monotonic() + self._period

    def close(self) -> None:
        """Close the file."""
        self._file.close()


@dataclass(frozen=True, slots=True)
class Georef:
    """How the run frame maps onto the world's map projection, and through it onto WGS84."""

    world: str  # the world as asked for ("helsinki", a path)
    proj: str  # PROJ string of the projection (SUMO's projParameter)
    epsg: int | None  # the projection's EPSG code where pyproj finds one
    net_offset_m: tuple[float, float]  # SUMO netOffset: net = projected + offset
    origin_net_m: tuple[float, float]  # the run frame's origin in the net frame
    heading_rad: float  # the run frame's x axis, counter-clockwise from the net frame's x (grid east)

    @staticmethod
    def from_net(world: str, proj: str, net_offset_m: tuple[float, float], T_net_world: np.ndarray) -> Georef:
        """The record for a run whose frame sits at `T_net_world` (4, 4) in a net projected with `proj`."""
        epsg = CRS.from_user_input(proj).to_epsg()
        return Georef(world, proj, epsg, (float(net_offset_m[0]), float(net_offset_m[1])),
                      (float(T_net_world[0, 3]), float(T_net_world[1, 3])),
                      math.atan2(T_net_world[1, 0], T_net_world[0, 0]))

    def _rotation(self) -> np.ndarray:
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        return np.array([[c, -s], [s, c]])

    def to_lonlat(self, xy: np.ndarray) -> np.ndarray:
        """(K, 2) run-frame metres -> (K, 2) WGS84 lon, lat degrees."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        projected = xy @ self._rotation().T + np.subtract(self.origin_net_m, self.net_offset_m)
        return _transform(self.proj, projected, "FORWARD")

    def from_lonlat(self, lonlat: np.ndarray) -> np.ndarray:
        """(K, 2) WGS84 lon, lat degrees -> (K, 2) run-frame metres."""
        lonlat = np.asarray(lonlat, np.float64).reshape(-1, 2)
        net = _transform(self.proj, lonlat, "INVERSE") + np.asarray(self.net_offset_m)
        return (net - np.asarray(self.origin_net_m)) @ self._rotation()

    def to_json(self) -> dict[str, Any]:
        """The georef.json record (and a GeoJSON file's `dslp:georef` member)."""
        return {"format": FORMAT, "description": DESCRIPTION, "world": self.world, "proj": self.proj,
                "epsg": self.epsg, "net_offset_m": list(self.net_offset_m), "origin_net_m": list(self.origin_net_m),
                "heading_rad": self.heading_rad,
                "origin_lonlat_deg": np.round(self.to_lonlat(np.zeros((1, 2)))[0], LONLAT_DECIMALS).tolist()}

    @staticmethod
    def from_json(data: dict[str, Any]) -> Georef:
        """Read a `to_json` record."""
        if data.get("format") != FORMAT:
            raise CodecError(f"georef record format {data.get('format')!r}, expected {FORMAT!r}: "
                             "written by another dslp version; rerun the agent to rewrite it")
        return Georef(data["world"], data["proj"], data["epsg"], tuple(data["net_offset_m"]),
                      tuple(data["origin_net_m"]), float(data["heading_rad"]))


@lru_cache(maxsize=8)
def _to_wgs84(proj: str) -> Transformer:
    return Transformer.from_crs(CRS.from_user_input(proj), "EPSG:4326", always_xy=True)


def _transform(proj: str, xy: np.ndarray, direction: str) -> np.ndarray:
    """(K, 2) projected metres <-> (K, 2) lon, lat degrees."""
    transformer = _to_wgs84(proj)
    if len(xy) == 1:  # pyproj reads a 1-element array as a point, through numpy's deprecated scalar conversion
        return np.array([transformer.transform(float(xy[0, 0]), float(xy[0, 1]), direction=direction)])
    return np.column_stack(transformer.transform(xy[:, 0], xy[:, 1], direction=direction))


def write_georef(run_dir: Path, georef: Georef) -> None:
    """Write run_dir/georef.json."""
    (run_dir / GEOREF).write_text(json.dumps(georef.to_json(), indent=2) + "\n")


def read_georef(run_dir: Path) -> Georef | None:
    """run_dir/georef.json, or None where the run's world is not geo-referenced."""
    path = run_dir / GEOREF
    return Georef.from_json(json.loads(path.read_text())) if path.exists() else None


def _map_geometry(geometry: dict, fn, decimals: int) -> dict:
    """A GeoJSON geometry with every (x, y) mapped by `fn` ((K, 2) -> (K, 2)) and rounded (any nesting, any count)."""
    return geometry | {"coordinates": _map_coordinates(geometry["coordinates"], fn, decimals)}


def _map_coordinates(coords: list, fn, decimals: int) -> list:
    if coords and isinstance(coords[0], int | float):  # one position
        return np.round(fn(np.asarray([coords[:2]], np.float64)), decimals)[0].tolist()
    if coords and isinstance(coords[0][0], int | float):  # a line or ring: one call for all its positions
        return np.round(fn(np.asarray(coords, np.float64)[:, :2]), decimals).tolist()
    return [_map_coordinates(c, fn, decimals) for c in coords]


def to_file_form(collection: dict, georef: Georef | None) -> dict:
    """A run-frame FeatureCollection as the run directory holds it: WGS84 with its georef, or marked local."""
    out = {k: v for k, v in collection.items() if k not in ("features", "crs", FRAME_KEY, GEOREF_KEY)}
    if georef is None:
        return out | {FRAME_KEY: "local", "crs": LOCAL_CRS, "features": collection["features"]}
    out.pop("frame", None)  # the run-frame description (agent/lanes/geojson.py) no longer holds
    features = [f | {"geometry": _map_geometry(f["geometry"], georef.to_lonlat, LONLAT_DECIMALS)}
                for f in collection["features"]]
    return out | {FRAME_KEY: "wgs84", GEOREF_KEY: georef.to_json(), "features": features}


def to_run_frame(collection: dict) -> dict:
    """A run-directory FeatureCollection in run-frame metres, whichever form the file is in."""
    if collection.get(FRAME_KEY) != "wgs84":
        return collection  # local (or written before georeferencing): already metres
    if GEOREF_KEY not in collection:
        raise CodecError(f"a WGS84 run GeoJSON without its {GEOREF_KEY!r} member (edited by another tool?): "
                         "put the run's georef.json back into it under that key")
    georef = Georef.from_json(collection[GEOREF_KEY])
    features = [f | {"geometry": _map_geometry(f["geometry"], georef.from_lonlat, METRE_DECIMALS)}
                for f in collection["features"]]
    out = {k: v for k, v in collection.items() if k not in ("features", FRAME_KEY, GEOREF_KEY)}
    return out | {FRAME_KEY: "local", "features": features}


def write_run_geojson(path: Path, collection: dict | str, run_dir: Path) -> None:
    """Write a run-frame FeatureCollection (dict or text) into the run directory in its file form."""
    data = json.loads(collection) if isinstance(collection, str) else collection
    path.write_text(json.dumps(to_file_form(data, read_georef(run_dir))))


def read_run_geojson(path: Path) -> str:
    """A run directory's GeoJSON file as run-frame text (what agent.lanes.geojson.geojson_to_lanes reads)."""
    return json.dumps(to_run_frame(json.loads(path.read_text())))
