"""Check a geo-referenced run directory against OpenStreetMap: do its WGS84 lanes lie on the OSM streets?

    python tools/georef_check.py RUN_DIR [--osm PATH.osm.pbf] [--max-median-m 3] [--gate-lane-map] [--json out.json]

Reads the run's `lane_map.geojson` and `gt/lanes.geojson` as a GIS user does (geopandas, WGS84; docs/architecture.md,
"Run directory"), and the ground-truth ego path `gt/poses.tum` taken to WGS84 through `georef.json`; reads the
drivable OSM ways of the extract the world was built from (pyrosm; the world named in `georef.json`, e.g.
helsinki: pyrosm's shipped Helsinki.osm.pbf), projects all to the world's metric projection and reports the
distance from every vertex to the nearest way centreline. A lane lies half a lane (or more, on multi-lane
streets) beside its way's centreline, so a correct geo-reference gives a median of one to two metres; a wrong
one gives tens or thousands. Exits 1 when the gt lanes' or the ego path's median is over `--max-median-m`
(and the lane map's, with `--gate-lane-map`: an untrained net's lane map lies wherever its noise put it).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import shapely

from agent.run_dir import read_georef
from core.errors import ConfigError, DslpError

log = logging.getLogger(__name__)


def osm_extract(world: str, given: Path | None) -> Path:
    """The .osm.pbf the world was built from: `--osm`, a named world's shipped file, or the world's own path."""
    from agent.sources.sim.worlds import named_worlds

    path = given or named_worlds().get(world) or Path(world)
    if not path.name.endswith(".pbf") or not path.is_file():
        raise ConfigError(f"world {world!r}: no OSM .pbf extract to compare with ({path}); give --osm PATH.osm.pbf")
    return path


def osm_ways(pbf: Path, epsg: int):
    """The extract's drivable ways (pyrosm's "driving" network) as centrelines in EPSG:`epsg`."""
    from pyrosm import OSM

    ways = OSM(str(pbf)).get_network(network_type="driving")
    return ways.set_crs(4326, allow_override=True).to_crs(epsg).geometry.values


def read_lanes_wgs84(path: Path, epsg: int):
    """A run GeoJSON as a GIS tool reads it, in WGS84, projected to EPSG:`epsg`; None when the file is missing."""
    import geopandas as gpd

    if not path.is_file():
        return None
    frame = gpd.read_file(path)
    if frame.crs is None or frame.crs.to_epsg() != 4326:
        raise ConfigError(f"{path}: read as {frame.crs}, not WGS84: the run's world is not geo-referenced "
                          "(no georef.json), or the file predates geo-referencing")
    return frame.to_crs(epsg).geometry.values


def ego_path(run_dir: Path, georef, epsg: int):
    """gt/poses.tum's positions taken to WGS84 by `georef`, projected to EPSG:`epsg`; None without the file."""
    import geopandas as gpd

    path = run_dir / "gt" / "poses.tum"
    if not path.is_file() or not path.stat().st_size:
        return None
    lonlat = georef.to_lonlat(np.loadtxt(path, ndmin=2)[:, 1:3])
    return gpd.GeoSeries(gpd.points_from_xy(lonlat[:, 0], lonlat[:, 1]), crs=4326).to_crs(epsg).values


def vertex_distances_m(lines, ways) -> np.ndarray:
    """(N,) distance (m) from every vertex of `lines` to the nearest way."""
    points = shapely.points(shapely.get_coordinates(lines))
    if not len(points):
        return np.zeros(0)
    tree = shapely.STRtree(ways)
    _, dist = tree.query_nearest(points, return_distance=True, all_matches=False)
    return dist


def summary(dist: np.ndarray | None) -> dict:
    """Vertex count and median / p90 / max distance (m); missing when there were no lanes."""
    if dist is None or not len(dist):
        return {"vertices": 0}
    return {"vertices": int(len(dist)), "median_m": round(float(np.median(dist)), 3),
            "p90_m": round(float(np.percentile(dist, 90)), 3), "max_m": round(float(dist.max()), 3)}


def check(run_dir: Path, osm: Path | None) -> dict:
    """The distances of the run's lane map and its gt lanes to the OSM ways."""
    georef = read_georef(run_dir)
    if georef is None:
        raise ConfigError(f"{run_dir}: no georef.json: the run's world has no map projection (a generated town, "
                          "KITTI, a bag); run a geo-referenced world (helsinki, finland, an OSM file)")
    epsg = georef.epsg or 3067  # ETRS-TM35FIN where pyproj finds no code for the projection
    ways = osm_ways(osm_extract(georef.world, osm), epsg)
    out = {"run_dir": str(run_dir), "world": georef.world, "metric_epsg": epsg, "osm_ways": int(len(ways))}
    lane_map = read_lanes_wgs84(run_dir / "lane_map.geojson", epsg)
    gt = read_lanes_wgs84(run_dir / "gt" / "lanes.geojson", epsg)
    out["lane_map"] = summary(None if lane_map is None else vertex_distances_m(lane_map, ways))
    out["gt_lanes"] = summary(None if gt is None else vertex_distances_m(gt, ways))
    # the model's own error, both files read in WGS84: what the lane map's distance to OSM is made of
    out["lane_map_to_gt_lanes"] = summary(None if lane_map is None or gt is None else vertex_distances_m(lane_map, gt))
    path = ego_path(run_dir, georef, epsg)
    out["gt_ego_path"] = summary(None if path is None else vertex_distances_m(path, ways))
    return out


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, help="a run directory with georef.json")
    parser.add_argument("--osm", type=Path, help="the OSM .pbf the world was built from (default: from georef.json)")
    parser.add_argument("--max-median-m", type=float, default=3.0, help="fail above this median distance")
    parser.add_argument("--gate-lane-map", action="store_true", help="also fail on the lane map's median")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args()
    try:
        out = check(args.run_dir, args.osm)
    except DslpError as e:
        sys.exit(f"georef_check: {e}")
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    gated = ("gt_lanes", "gt_ego_path", *(("lane_map",) if args.gate_lane_map else ()))
    medians = [out[k]["median_m"] for k in gated if "median_m" in out[k]]
    if not medians or max(medians) > args.max_median_m:
        log.error("median vertex distance %s m over %.1f m (or no lanes)", medians, args.max_median_m)
        sys.exit(1)


if __name__ == "__main__":
    main()
