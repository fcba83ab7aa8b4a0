"""The safety driver of the simulated ego: it keeps the car moving, on its loop, and never lets SUMO teleport it.

SUMO teleports a vehicle that waited longer than `--time-to-teleport` and cannot exempt one vehicle
from that (its teleport options are global), so the driver acts first, as a test driver would: an ego
that stood still for `ego_stuck_s` outside a red light has the vehicles standing in its way cleared,
and if it still stands, it is routed around the blocked street back onto its loop. The loop's route is
extended a lap at a time before it ends. Any ego teleport that happens anyway is seen in libsumo's
teleport lists and counted (docs/libraries.md §8).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import networkx as nx
import numpy as np

from agent.sources.sim.config import TrafficConfig
from agent.sources.sim.network import RoadNetwork

log = logging.getLogger(__name__)

EGO = "ego"
MOVING_MPS = 0.1  # SUMO's own threshold for a waiting vehicle
RED = set("rRyYu")  # signal states the ego waits at lawfully (red, yellow, red-yellow)
RED_REACH_M = 120.0  # a red light this far ahead still explains a stop (the ego queues behind others)
AHEAD_DEG = 75.0  # a standing vehicle within this angle of the ego's heading can block it
CHECK_ROUTE_S = 1.0  # how often the route's remaining length is checked
STOP_LINE_M = 5.0  # the ego is first at a light this close to it
DEFAULT_SPEED_MODE = 31  # SUMO's: safe speed, acceleration and deceleration limits, right of way, red lights
RED_PASSING_SPEED_MODE = 7  # limits kept, red lights and right of way not regarded (TraCI speed mode bits)
PASS_S = 5.0  # seconds of driving with that mode, enough to clear the junction


@dataclass(frozen=True, slots=True)
class DrivingStats:
    """How the ego drove: distance, standstills and what the driver did about them."""

    distance_m: float = 0.0
    still_max_s: float = 0.0  # the longest standstill, red lights included
    still_total_s: float = 0.0
    stops_resolved: int = 0  # standstills outside a red light that the driver ended
    blockers_removed: int = 0  # vehicles cleared from the ego's way
    reroutes: int = 0  # routes around a blocked street back onto the loop
    route_extensions: int = 0  # laps appended before the route ended
    red_lights_passed: int = 0  # lights that stayed red at the ego's stop line for a third of the teleport time
    ego_teleports: int = 0  # SUMO teleported the ego anyway (must stay 0)
    others_teleported: int = 0  # other vehicles SUMO teleported (removed) out of a jam

    def rounded(self) -> DrivingStats:
        """The same, metres and seconds to 0.1 (for summary.json)."""
        return replace(self, distance_m=round(self.distance_m, 1), still_max_s=round(self.still_max_s, 1),
                       still_total_s=round(self.still_total_s, 1))


class SafetyDriver:
    """Verb: `watch` the ego once per simulation step and step in when it is stuck."""

    def __init__(self, sumo, net: RoadNetwork, graph: nx.DiGraph, loop_edges: list[str], cfg: TrafficConfig,
                 step_s: float) -> None:
        """`graph`: the network's edge graph (agent/sources/sim/traffic.py `edge_graph`); `loop_edges`: the closed
        loop the ego drives, first edge == last edge."""
        self._sumo, self._net, self._graph, self._loop = sumo, net, graph, loop_edges
        self._cfg, self._dt = cfg, step_s
        self._still_s = 0.0  # this standstill so far
        self._unexplained_s = 0.0  # of it, the time not spent at a red light
        self._acted = 0  # interventions in this standstill
        self._last_act_s = 0.0  # `_unexplained_s` at the last intervention
        self._last_act_still_s = 0.0  # `_still_s` at the last intervention
        self._since_route_check_s = 0.0
        self._removed: set[str] = set()  # vehicles the driver removed this step (not teleports)
        self._last_speed: dict[str, float] = {}  # every vehicle's speed at the last step, m/s
        self._passing = False  # the ego passes a light stuck at red (speed mode off for PASS_S of driving)
        self._passing_s = 0.0
        self.stats = DrivingStats()

    def watch(self, states: dict[str, dict]) -> None:
        """One step: count teleports and distance, track a standstill, resolve it, extend the route."""
        self._count_teleports(states)
        if EGO not in states:
            return
        speed = float(states[EGO][self._sumo.constants.VAR_SPEED])
        self._bump(distance_m=self.stats.distance_m + speed * self._dt)
        if speed >= MOVING_MPS:
            self._moved_on()
            self._passing_s = max(self._passing_s - self._dt, 0.0)
            if self._passing_s == 0.0 and self._passing:
                self._sumo.vehicle.setSpeedMode(EGO, DEFAULT_SPEED_MODE)
                self._passing = False
        else:
            self._stand(states)
        self._since_route_check_s += self._dt
        if self._since_route_check_s >= CHECK_ROUTE_S:
            self._since_route_check_s = 0.0
            self._extend_route()

    def _count_teleports(self, states: dict[str, dict]) -> None:
        """Teleports this step: SUMO's teleport list, and (with `--time-to-teleport.remove`) vehicles that left the
        road standing, which only a removal does (a vehicle arriving at its destination drives off its route)."""
        sim, speed = self._sumo.simulation, self._sumo.constants.VAR_SPEED
        teleported = set(sim.getStartingTeleportIDList())
        teleported |= {v for v in sim.getArrivedIDList()
                       if v not in self._removed and self._last_speed.get(v, np.inf) < MOVING_MPS}
        self._removed.clear()
        self._last_speed = {v: st[speed] for v, st in states.items()}
        if EGO in teleported:
            log.error("SUMO teleported the ego despite its safety driver; raise [agent.sim.traffic] "
                      "time_to_teleport_s or lower ego_stuck_s")
        s = self.stats
        self._bump(ego_teleports=s.ego_teleports + (EGO in teleported),
                   others_teleported=s.others_teleported + len(teleported - {EGO}))

    def _bump(self, **changes) -> None:
        self.stats = replace(self.stats, **changes)

    def _moved_on(self) -> None:
        if self._acted:
            self._bump(stops_resolved=self.stats.stops_resolved + 1)
            log.info("ego moving again after %.0f s still (%d interventions)", self._still_s, self._acted)
        self._still_s = self._unexplained_s = self._last_act_s = self._last_act_still_s = 0.0
        self._acted = 0

    def _stand(self, states: dict[str, dict]) -> None:
        self._still_s += self._dt
        self._bump(still_total_s=self.stats.still_total_s + self._dt,
                   still_max_s=max(self.stats.still_max_s, self._still_s))
        if not self._at_red_light():
            self._unexplained_s += self._dt
        # a try is due after ego_stuck_s outside a red light (half that for the next tries), and after a
        # third of the teleport time in any case: a red light that long is a jam at the light as well
        wait_s = self._cfg.ego_stuck_s * (0.5 if self._acted else 1.0)
        if (self._unexplained_s - self._last_act_s >= wait_s
                or self._still_s - self._last_act_still_s >= self._cfg.time_to_teleport_s / 3):
            self._last_act_s, self._last_act_still_s = self._unexplained_s, self._still_s
            self._resolve(states)

    def _at_red_light(self, reach_m: float = RED_REACH_M) -> bool:
        ahead = self._sumo.vehicle.getNextTLS(EGO)
        return bool(ahead) and ahead[0][2] <= reach_m and ahead[0][3] in RED

    def _resolve(self, states: dict[str, dict]) -> None:
        """Clear the standing vehicles in the ego's way; from the second try on, also route around the street;
        at the stop line of a light that stayed red for a third of the teleport time, pass it."""
        self._acted += 1
        radius_m = 30.0 * min(self._acted, 3)
        removed = self._clear_ahead(states, radius_m)
        rerouted = self._acted > 1 and self._reroute()
        # some real nets' signal programmes never give a link green (guessed lights on a motorway junction)
        passing = (not rerouted and self._still_s >= self._cfg.time_to_teleport_s / 3 - self._dt
                   and self._at_red_light(STOP_LINE_M))
        if passing:
            self._sumo.vehicle.setSpeedMode(EGO, RED_PASSING_SPEED_MODE)
            self._passing, self._passing_s = True, PASS_S
            self._bump(red_lights_passed=self.stats.red_lights_passed + 1)
        log.info("ego still for %.0f s (%.0f s outside a red light): cleared %d vehicles within %.0f m%s",
                 self._still_s, self._unexplained_s, removed, radius_m,
                 ", rerouted" if rerouted else ", passing the red light" if passing else "")

    def _clear_ahead(self, states: dict[str, dict], radius_m: float) -> int:
        """Remove the slow vehicles ahead of the ego within `radius_m`, and its leader however far."""
        sumo, c = self._sumo, self._sumo.constants
        ego_xy = np.asarray(states[EGO][c.VAR_POSITION])
        heading = np.radians(90.0 - states[EGO][c.VAR_ANGLE])  # compass, clockwise from +y
        forward = np.array([np.cos(heading), np.sin(heading)])
        blockers = set()
        leader = sumo.vehicle.getLeader(EGO, 200.0)
        if leader and leader[0]:
            blockers.add(leader[0])
        for vid, st in states.items():
            d = np.asarray(st[c.VAR_POSITION]) - ego_xy
            dist = float(np.linalg.norm(d))
            if vid == EGO or dist > radius_m or st[c.VAR_SPEED] > 1.0:
                continue
            if dist < 1e-6 or d @ forward / dist >= np.cos(np.radians(AHEAD_DEG)):
                blockers.add(vid)
        self._removed |= blockers
        for vid in blockers:
            sumo.vehicle.unsubscribe(vid)  # a subscription outliving its vehicle fails the next step
            sumo.vehicle.remove(vid, c.REMOVE_VAPORIZED)
        self._bump(blockers_removed=self.stats.blockers_removed + len(blockers))
        return len(blockers)

    def _reroute(self) -> bool:
        """Take a street the ego's lane leads to, other than the blocked next one, and find back to a later
        edge of the route; False if there is none (or the ego is on a junction)."""
        route = list(self._sumo.vehicle.getRoute(EGO))
        i = self._sumo.vehicle.getRouteIndex(EGO)
        lane = self._sumo.vehicle.getLaneID(EGO)
        if i + 1 >= len(route) or lane not in self._net.lanes or self._net.lanes[lane].internal:
            return False
        here, blocked = route[i], route[i + 1]
        around = nx.restricted_view(self._graph, [blocked] if blocked != here else [], [])
        for turn in [e for e in self._leads_to(lane) if e != blocked and e in around]:
            for j in range(i + 2, min(len(route), i + 40)):
                if route[j] in around and nx.has_path(around, turn, route[j]):
                    path = nx.shortest_path(around, turn, route[j], weight="weight")
                    if self._set_route([here, *path, *route[j + 1:]]):
                        self._bump(reroutes=self.stats.reroutes + 1)
                        return True
        return False

    def _leads_to(self, lane_id: str) -> list[str]:
        """The normal edges a lane continues into, through junction lanes."""
        lanes, out, stack, seen = self._net.lanes, [], list(self._net.lanes[lane_id].successors), set()
        while stack:
            nxt = lanes[stack.pop()]
            if nxt.id not in seen:
                seen.add(nxt.id)
                if nxt.internal:
                    stack += nxt.successors
                elif nxt.edge_id not in out:
                    out.append(nxt.edge_id)
        return out

    def _extend_route(self) -> None:
        """Append a lap of the loop once less than a lap of the route is left."""
        route = list(self._sumo.vehicle.getRoute(EGO))
        i = self._sumo.vehicle.getRouteIndex(EGO)
        if len(route) - i > len(self._loop):
            return
        back = [] if route[-1] == self._loop[0] else nx.shortest_path(self._graph, route[-1], self._loop[0],
                                                                     weight="weight")[1:-1]
        if self._set_route(route[i:] + back + self._loop):
            self._bump(route_extensions=self.stats.route_extensions + 1)

    def _set_route(self, edges: list[str]) -> bool:
        """Replace the ego's route (starting at its current edge, without repeated neighbours); False if refused."""
        edges = [e for k, e in enumerate(edges) if k == 0 or e != edges[k - 1]]
        try:
            self._sumo.vehicle.setRoute(EGO, edges)
        except self._sumo.TraCIException as e:  # on a junction: tried again at the next check
            log.debug("route replacement refused: %s", e)
            return False
        return True
