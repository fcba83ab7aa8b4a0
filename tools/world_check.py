"""Drive a world and say whether it drives like a city: distance, standstills, the safety driver's work, jumps.

    python tools/world_check.py --world helsinki --duration 10m [--seed 1] [--full] [--json out.json]

By default only the traffic runs (SUMO through libsumo, no lidar, no SLAM: a 10-minute drive takes
well under a minute): the ego's distance, its longest standstill (red lights included), the stops its
safety driver resolved (agent/sources/sim/driver.py), other vehicles SUMO teleported out of jams, ego
teleports, and jumps of the ego's ground-truth pose against `[agent.continuity]`. Samples per minute
are then an estimate: one sample per `[agent.samples] spacing_m` of distance driven, which is what the
sample builder opens on a continuous pose. `--full` runs the whole agent for the duration instead
(lockstep, slow) and reports the samples it finalised and the pose jumps its frame loop counted.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

from agent.cli import parse_duration_s
from agent.config import AgentSettings, load_agent_settings
from agent.slam.continuity import PoseLimits
from agent.slam.poses import planar_pose
from agent.sources.sim.config import default_cache_dir
from agent.sources.sim.network import RoadNetwork
from agent.sources.sim.traffic import Traffic
from agent.sources.sim.worlds import build_world
from core.config import default_config
from core.errors import DslpError

log = logging.getLogger(__name__)


def drive_traffic(settings: AgentSettings, duration_s: float) -> dict[str, object]:
    """The traffic alone for `duration_s` of simulated time; the check's numbers."""
    sim = settings.agent.sim
    world = build_world(sim.world, sim.seed, sim.netgen, default_cache_dir(sim.cache_dir))
    net = RoadNetwork.load(world.net_path)
    dt = 1.0 / sim.lidar.rate_hz
    t0 = time.monotonic()
    traffic = Traffic(world, net, sim.traffic, dt, sim.seed)
    limits = PoseLimits(settings.agent.continuity)
    jumps, error, steps = 0, None, 0
    try:
        for steps in range(1, int(round(duration_s / dt)) + 1):
            traffic.step()
            jumps += limits.check(int(round(steps * dt * 1e9)), planar_pose(*traffic.ego_pose())) is not None
    except DslpError as e:  # the ego left the simulation: reported, not raised
        error = str(e)
    finally:
        driving = traffic.driving
        traffic.close()
    minutes = steps * dt / 60
    return {"world": sim.world, "mode": "traffic", "sim_s": round(steps * dt, 1),
            "wall_s": round(time.monotonic() - t0, 1), "vehicles": traffic.vehicles,
            "distance_m": round(driving.distance_m, 1), "still_max_s": round(driving.still_max_s, 1),
            "still_total_s": round(driving.still_total_s, 1), "stops_resolved": driving.stops_resolved,
            "blockers_removed": driving.blockers_removed, "reroutes": driving.reroutes,
            "route_extensions": driving.route_extensions, "red_lights_passed": driving.red_lights_passed,
            "ego_teleports": driving.ego_teleports,
            "others_teleported": driving.others_teleported, "pose_jumps": jumps,
            "samples_per_min_est": round(driving.distance_m / settings.agent.samples.spacing_m / max(minutes, 1e-9), 1),
            "error": error}


def drive_agent(settings: AgentSettings, duration_s: float, out: Path) -> dict[str, object]:
    """The whole agent (lockstep) for `duration_s`; the check's numbers from its summary.json."""
    from agent.pipeline import run_agent

    _, summary = run_agent(settings, out=out, duration_s=duration_s)
    s = summary.to_json()  # flat: the source's entries, then each stage's
    minutes = s["sim_time_s"] / 60
    return {"world": settings.agent.sim.world, "mode": "agent", "sim_s": s["sim_time_s"], "wall_s": s["wall_time_s"],
            **s["driving"], "pose_jumps": s.get("pose_jumps"), "segments": s.get("segments"),
            "ate_rmse_m": s.get("ate_rmse_m"), "loop_closures_accepted": s.get("loop_closures_accepted"),
            "samples_per_min": round(s.get("samples", 0) / max(minutes, 1e-9), 1), "error": s["error"]}


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", required=True, help="a world name (grid, helsinki, ...) or a .net.xml/.osm path")
    ap.add_argument("--duration", default="10m", help="simulated time, e.g. 10m or 90s")
    ap.add_argument("--seed", type=int, help="default: [agent.sim] seed")
    ap.add_argument("--config", type=Path, help="config.toml (default: ./config.toml if present)")
    ap.add_argument("--full", action="store_true", help="run the whole agent (lockstep) instead of the traffic")
    ap.add_argument("--json", type=Path, help="also write the result here")
    ap.add_argument("--verbose", "-v", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    overrides = {k: v for k, v in {"agent.sim.world": args.world, "agent.sim.seed": args.seed,
                                   "agent.sim.pace": "lockstep" if args.full else None}.items() if v is not None}
    try:
        settings = load_agent_settings(default_config(args.config), overrides)
        duration_s = parse_duration_s(args.duration)
        if args.full:
            with tempfile.TemporaryDirectory() as tmp:
                result = drive_agent(settings, duration_s, Path(tmp) / "run")
        else:
            result = drive_traffic(settings, duration_s)
    except DslpError as e:
        raise SystemExit(f"world_check: {e}") from None
    line = json.dumps(result)
    print(line)
    if args.json:
        args.json.write_text(line + "\n")
    if result["error"]:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
