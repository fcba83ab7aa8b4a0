"""The simulated ego keeps driving: a jam made around it is resolved by its safety driver, never by a teleport."""

import numpy as np
import pytest

from agent.slam.continuity import ContinuityConfig, PoseLimits
from agent.slam.poses import planar_pose
from agent.sources.sim.config import NetgenConfig, TrafficConfig
from agent.sources.sim.driver import EGO
from agent.sources.sim.network import RoadNetwork
from agent.sources.sim.traffic import Traffic, demand
from agent.sources.sim.worlds import build_world

STEP_S = 0.1
# one lane per street: nothing gets round a vehicle that stopped in front of the ego
SMALL_TOWN = NetgenConfig(max_lanes=1, turn_lanes=0, grid_junctions=4, grid_block_m=150.0, block_jitter_m=0.0)
# SUMO would teleport the ego after 40 s of waiting; its safety driver acts after 10 s
JAM = TrafficConfig(vehicles=12, vehicles_per_lane_km=3.0, time_to_teleport_s=40.0, ego_stuck_s=10.0,
                    ego_loop_length_m=800.0)


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    world = build_world("grid", 3, SMALL_TOWN, tmp_path_factory.mktemp("worlds"))
    return world, RoadNetwork.load(world.net_path)


def test_a_jam_around_the_ego_is_resolved_without_a_teleport(town) -> None:
    world, net = town
    traffic = Traffic(world, net, JAM, STEP_S, seed=3)
    sumo = traffic._sumo  # the test makes the jam through libsumo itself, as a broken-down car would
    limits = PoseLimits(ContinuityConfig())
    try:
        blocker = None
        for i in range(3000):
            traffic.step()
            assert limits.check(int(i * STEP_S * 1e9), planar_pose(*traffic.ego_pose())) is None
            leader = sumo.vehicle.getLeader(EGO, 60.0)
            if blocker is None and leader and leader[0] and sumo.vehicle.getSpeed(EGO) > 3.0:
                blocker = leader[0]
                sumo.vehicle.setSpeed(blocker, 0.0)  # it stops in the ego's lane and stays there
                jammed_at_m = traffic.driving.distance_m
            if blocker is not None and traffic.driving.distance_m > jammed_at_m + 200.0:
                break
        driving = traffic.driving
    finally:
        traffic.close()
    assert blocker is not None, "no vehicle came to drive in front of the ego"
    assert driving.stops_resolved >= 1 and driving.blockers_removed >= 1
    assert driving.ego_teleports == 0
    assert driving.still_max_s < JAM.time_to_teleport_s  # it stood, and it was moving again well before SUMO acts
    assert driving.distance_m > jammed_at_m + 200.0  # and drove on


def test_the_ego_route_is_extended_before_it_ends(town) -> None:
    world, net = town
    traffic = Traffic(world, net, TrafficConfig(vehicles=0, ego_loop_length_m=400.0), STEP_S, seed=1)
    try:
        for _ in range(int(3 * traffic.ego_route_m / 5.0 / STEP_S)):  # three laps' time at >= 5 m/s
            traffic.step()
        driving = traffic.driving
    finally:
        traffic.close()
    assert driving.route_extensions >= 1 and driving.distance_m > 2 * traffic.ego_route_m


def test_demand_is_sized_to_the_network(town) -> None:
    _, net = town
    lane_km = sum(np.linalg.norm(np.diff(ln.shape, axis=0), axis=1).sum() for ln in net.lanes.values()
                  if not ln.internal) / 1e3
    assert demand(net, TrafficConfig(vehicles=1000, vehicles_per_lane_km=2.0)) == round(2.0 * lane_km)
    assert demand(net, TrafficConfig(vehicles=5, vehicles_per_lane_km=2.0)) == 5
