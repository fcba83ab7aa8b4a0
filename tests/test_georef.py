"""Geo-referencing the run frame (agent/run_dir.py): the transform round trip on a real projected SUMO net, the
two file forms of the run directory's GeoJSON, and what a GIS reader (GDAL via geopandas) makes of each."""

import json
import subprocess

import numpy as np
import pytest
import shapely

from agent.lanes.geojson import geojson_to_lanes
from agent.run_dir import FRAME_KEY, GEOREF_KEY, Georef, read_run_geojson, to_file_form, to_run_frame, write_georef
from agent.slam.poses import planar_pose

pytest.importorskip("sumolib")

# two crossing residential streets in central Helsinki: netconvert projects them to UTM 35N
NODES = {1: (60.1700, 24.9400), 2: (60.1700, 24.9440), 3: (60.1690, 24.9420), 4: (60.1710, 24.9420),
         5: (60.1700, 24.9420)}
OSM = """<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6" generator="dslp-test">
{nodes}
  <way id="10" version="1"><nd ref="1"/><nd ref="5"/><nd ref="2"/><tag k="highway" v="residential"/></way>
  <way id="11" version="1"><nd ref="3"/><nd ref="5"/><nd ref="4"/><tag k="highway" v="residential"/></way>
</osm>
""".format(nodes="\n".join(f'  <node id="{i}" version="1" lat="{lat}" lon="{lon}"/>'
                           for i, (lat, lon) in NODES.items()))


@pytest.fixture(scope="module")
def projected_net(tmp_path_factory):
    """A tiny SUMO net built by netconvert from an OSM snippet (it carries `<location projParameter>`)."""
    from agent.sources.sim.worlds import sumo_home

    root = tmp_path_factory.mktemp("net")
    (root / "map.osm").write_text(OSM)
    net = root / "net.net.xml"
    typemap = sumo_home() / "data" / "typemap" / "osmNetconvert.typ.xml"
    subprocess.run([str(sumo_home() / "bin" / "netconvert"), "--osm-files", str(root / "map.osm"),
                    "--type-files", str(typemap), "-o", str(net)], check=True, capture_output=True)
    return net


def test_run_frame_round_trips_through_lon_lat_within_a_centimetre(projected_net) -> None:
    import sumolib

    from agent.sources.sim.groundtruth import net_georef

    T_net_base = planar_pose(120.0, 60.0, 2.3)  # the robot's first pose in the net frame
    georef = net_georef("snippet", projected_net, np.linalg.inv(T_net_base))
    assert georef is not None and georef.epsg == 32635
    xy = np.random.default_rng(0).uniform(-300.0, 300.0, (200, 2))
    assert np.abs(georef.from_lonlat(georef.to_lonlat(xy)) - xy).max() < 0.01
    # the OSM junction node, carried through net -> run frame -> WGS84, lands where OSM has it
    net = sumolib.net.readNet(str(projected_net))
    node = np.asarray(net.getNode("5").getCoord()[:2])
    run_xy = (np.linalg.inv(T_net_base) @ np.r_[node, 0.0, 1.0])[:2]
    lon, lat = georef.to_lonlat(run_xy)[0]
    assert abs(lat - NODES[5][0]) * 111_000 < 0.05 and abs(lon - NODES[5][1]) * 55_000 < 0.05
    # and agrees with sumolib's own conversion
    np.testing.assert_allclose((lon, lat), net.convertXY2LonLat(*node), atol=1e-8)
    assert Georef.from_json(json.loads(json.dumps(georef.to_json()))) == georef


def test_a_generated_net_has_no_georef(tmp_path) -> None:
    from agent.sources.sim.groundtruth import net_georef
    from agent.sources.sim.worlds import sumo_home

    net = tmp_path / "grid.net.xml"
    subprocess.run([str(sumo_home() / "bin" / "netgenerate"), "--grid", "--grid.number", "3", "-o", str(net)],
                   check=True, capture_output=True)
    assert net_georef("grid", net, np.eye(4)) is None


def _collection() -> dict:
    line = {"type": "LineString", "coordinates": [[0.0, 0.0], [25.5, 3.25], [40.0, -12.0]]}
    poly = {"type": "Polygon", "coordinates": [[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 0.0]]]}
    return {"type": "FeatureCollection", "frame": "world", "features": [
        {"type": "Feature", "geometry": line, "properties": {"id": "a", "successors": []}},
        {"type": "Feature", "geometry": poly, "properties": {"kind": "drivable"}}]}


GEOREF = Georef("helsinki", "+proj=utm +zone=35 +ellps=WGS84 +datum=WGS84 +units=m +no_defs", 32635,
                (-385424.12, -6671459.42), (500.0, 800.0), 0.7)


def test_file_forms_convert_back_to_metres(tmp_path) -> None:
    wgs84 = to_file_form(_collection(), GEOREF)
    assert wgs84[FRAME_KEY] == "wgs84" and "crs" not in wgs84 and wgs84[GEOREF_KEY]["epsg"] == 32635
    lon, lat = np.asarray(wgs84["features"][0]["geometry"]["coordinates"]).T
    assert (24.9 < lon).all() and (lon < 25.0).all() and (60.1 < lat).all() and (lat < 60.2).all()
    back = to_run_frame(json.loads(json.dumps(wgs84)))
    np.testing.assert_allclose(back["features"][0]["geometry"]["coordinates"],
                               _collection()["features"][0]["geometry"]["coordinates"], atol=0.01)
    local = to_file_form(_collection(), None)
    assert local[FRAME_KEY] == "local" and "ENGCRS" in local["crs"]["properties"]["name"]
    assert to_run_frame(local)["features"] == _collection()["features"]
    path = tmp_path / "lanes.geojson"
    path.write_text(json.dumps(wgs84 | {"features": wgs84["features"][:1]}))  # lanes only
    lanes = geojson_to_lanes(read_run_geojson(path))
    np.testing.assert_allclose(lanes.xy_m[0], [[0.0, 0.0], [25.5, 3.25], [40.0, -12.0]], atol=0.01)


def test_gis_readers_see_degrees_or_a_local_crs(tmp_path) -> None:
    gpd = pytest.importorskip("geopandas")
    write_georef(tmp_path, GEOREF)
    (tmp_path / "wgs84.geojson").write_text(json.dumps(to_file_form(_collection(), GEOREF)))
    (tmp_path / "local.geojson").write_text(json.dumps(to_file_form(_collection(), None)))
    wgs84 = gpd.read_file(tmp_path / "wgs84.geojson")
    assert wgs84.crs.to_epsg() == 4326
    local = gpd.read_file(tmp_path / "local.geojson")
    assert not local.crs.is_geographic and local.crs.type_name == "Engineering CRS"
    metric = wgs84.to_crs(GEOREF.epsg)  # a length measured in the projection matches the run frame's
    assert metric.geometry.iloc[0].length == pytest.approx(local.geometry.iloc[0].length, abs=0.05)


def _agent_run(tmp_path, world: str, duration: str):
    """A real `dslp-agent run` (lockstep, no learner); its run directory."""
    import os
    import sys

    from tests.support import private_bus_toml

    config = tmp_path / "config.toml"
    config.write_text(private_bus_toml())
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", "from agent.cli import main; main()", "run", "--config", str(config), "--world",
           world, "--seed", "1", "--duration", duration, "--pace", "lockstep", "--out", str(out), "--no-learner"]
    env = dict(os.environ, OMP_NUM_THREADS="1", HOME=str(tmp_path / "home"))
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.mark.timeout(300)
def test_a_run_on_an_osm_world_writes_wgs84_geojson_and_its_georef(tmp_path) -> None:
    run = _agent_run(tmp_path, "finland", "2s")  # pyrosm's bundled test extract, in Kouvola
    georef = json.loads((run / "georef.json").read_text())
    assert georef["world"] == "finland" and georef["epsg"] == 32635 and "+proj=utm" in georef["proj"]
    for rel in ("lane_map.geojson", "gt/lanes.geojson", "gt/drivable.geojson"):
        doc = json.loads((run / rel).read_text())
        assert doc[FRAME_KEY] == "wgs84" and doc[GEOREF_KEY] == georef and "crs" not in doc, rel
    gt = json.loads((run / "gt" / "lanes.geojson").read_text())
    lon, lat = np.concatenate([f["geometry"]["coordinates"] for f in gt["features"]]).T
    assert (26.92 < lon).all() and (lon < 26.98).all() and (60.51 < lat).all() and (lat < 60.55).all()
    # back in metres the ego starts on a lane: the run frame's origin is its first pose
    lanes = geojson_to_lanes(read_run_geojson(run / "gt" / "lanes.geojson"))
    assert min(shapely.distance(shapely.Point(0.0, 0.0), shapely.LineString(xy)) for xy in lanes.xy_m) < 1.0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["lane_map_by_version"]  # scored in metres against the WGS84 gt file read back


def test_a_generated_town_writes_local_frame_geojson(sim_run) -> None:
    assert not (sim_run / "georef.json").exists()
    for rel in ("lane_map.geojson", "gt/lanes.geojson", "gt/drivable.geojson"):
        doc = json.loads((sim_run / rel).read_text())
        assert doc[FRAME_KEY] == "local" and "ENGCRS" in doc["crs"]["properties"]["name"], rel
