"""SUMO traffic stepped in-process with libsumo: the ego on a closed loop, and a steady crowd around it.

Positions are the vehicle centres in the network frame with a smooth lateral wander inside the lane
added on top of SUMO's centreline driving (SUMO trajectories lie exactly on centrelines,
docs/libraries.md §8, which would make the learning task trivial). Headings come from each
vehicle's rear dragged behind its front bumper, not from SUMO's lane angle: that angle jumps where a
joined OSM junction's lanes kink (a jump of tens of degrees, the centre metres sideways, within one step), a
motion no car makes and no odometry can follow.

Demand is sized to the network (`vehicles_per_lane_km`, at most `vehicles`): a fixed crowd that flows
in a generated town jams a small real city. Other vehicles are rerouted around jams and SUMO's
junction-deadlock remedies are on; one stuck too long is removed (`--time-to-teleport.remove`), never
set down elsewhere, so no box jumps in the lidar. The ego is never teleported: its safety driver
(agent/sources/sim/driver.py) resolves its stops first.
"""

from __future__ import annotations

import contextlib
import io
import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import networkx as nx
import numpy as np

from agent.sources.sim.config import TrafficConfig
from agent.sources.sim.driver import EGO, DrivingStats, SafetyDriver
from agent.sources.sim.materials import VEHICLES
from agent.sources.sim.network import RoadNetwork
from agent.sources.sim.signals import repair_signals
from agent.sources.sim.worlds import World
from core.errors import SensorError

log = logging.getLogger(__name__)

# length, width, height (m), max speed (m/s)
CLASSES = {"car": (4.5, 1.8, 1.5, 50.0), "truck": (8.5, 2.5, 3.4, 25.0), "bus": (12.0, 2.55, 3.1, 20.0),
           "motorcycle": (2.2, 0.8, 1.4, 40.0)}
_MAX_INSERT_PER_STEP = 4
_EGO_LAPS = 2  # laps in the ego's first route; its safety driver appends one lap at a time after


@dataclass(frozen=True, slots=True)
class Vehicles:
    """The other vehicles at one instant, network frame."""

    ids: tuple[str, ...]
    label: tuple[str, ...]  # "car" | "truck" | "bus" | "motorcycle"
    center_xy: np.ndarray  # (K, 2) float64, box centre on the ground
    yaw_rad: np.ndarray  # (K,) float64, CCW from +x
    size_m: np.ndarray  # (K, 3) float64 length, width, height
    material: np.ndarray  # (K,) uint8 paint


def _import_libsumo():
    with contextlib.redirect_stdout(io.StringIO()):  # libsumo prints a pyarrow version note on import
        import libsumo
    return libsumo


class Traffic:
    """One libsumo simulation (one per process: libsumo is a singleton)."""

    def __init__(self, world: World, net: RoadNetwork, cfg: TrafficConfig, step_s: float, seed: int) -> None:
        self._sumo = _import_libsumo()
        self._net, self._cfg, self._dt, self._seed = net, cfg, step_s, seed
        self._rng = np.random.default_rng([seed, 21])
        self._t = 0.0
        self._n_added = 0
        self._wander: dict[str, np.ndarray] = {}  # vehicle id -> (3, 3) amplitude, angular rate, phase
        self._label: dict[str, str] = {}
        self._paint: dict[str, int] = {}
        self._states: dict[str, tuple] = {}
        self._rear: dict[str, np.ndarray] = {}  # vehicle id -> (2,) rear bumper, network frame
        shares = np.array([cfg.car_share, cfg.truck_share, cfg.bus_share, cfg.motorcycle_share])
        self._mix = shares / shares.sum() if shares.sum() > 0 else np.array([1.0, 0, 0, 0])
        self._sumo.start(["sumo", "-n", str(world.net_path), "--step-length", f"{step_s:.6f}", "--seed", str(seed),
                          "--no-step-log", "true", "--no-warnings", "true", "--time-to-teleport",
                          str(cfg.time_to_teleport_s), "--time-to-teleport.remove", "true",
                          "--ignore-junction-blocker", str(cfg.ignore_junction_blocker_s),
                          "--device.rerouting.probability", "1", "--device.rerouting.period",
                          str(cfg.reroute_period_s), "--lanechange.duration", "2.5",
                          "--collision.action", "warn", "--default.speeddev", "0.1"])
        repair_signals(self._sumo)
        self._define_types()
        self._routes = self._load_routes(world)
        self.vehicles = demand(net, cfg)
        self._graph = edge_graph(net)
        self.ego_route_m = self._add_ego()
        self._driver = SafetyDriver(self._sumo, net, self._graph, list(self.ego_edges), cfg, step_s)
        self._fill(self.vehicles)
        self.step()  # the ego is on the road after the first step

    def step(self) -> None:
        """Advance the simulation by one step."""
        sumo = self._sumo
        sumo.simulationStep()
        self._t += self._dt
        for vid in sumo.simulation.getDepartedIDList():
            sumo.vehicle.subscribe(vid, [sumo.constants.VAR_POSITION, sumo.constants.VAR_ANGLE,
                                         sumo.constants.VAR_LANE_ID, sumo.constants.VAR_SPEED])
        self._states = sumo.vehicle.getAllSubscriptionResults()
        self._driver.watch(self._states)
        if EGO not in self._states:
            raise SensorError("the ego vehicle left the simulation (SUMO removed it from a jam its safety "
                              "driver could not resolve); lower [agent.sim.traffic] ego_stuck_s or "
                              "vehicles_per_lane_km")
        self._drag_rears()
        self._fill(self.vehicles - len(self._states) + 1 - len(sumo.simulation.getPendingVehicles()))

    @property
    def driving(self) -> DrivingStats:
        """The ego's distance, standstills and the safety driver's interventions so far."""
        return self._driver.stats

    def ego_pose(self) -> tuple[float, float, float]:
        """Ego centre x, y (m) and yaw (rad, CCW from +x), network frame."""
        centre, yaw = self._poses((EGO,))
        return float(centre[0, 0]), float(centre[0, 1]), float(yaw[0])

    def others(self) -> Vehicles:
        """Every other vehicle on the road now."""
        ids = tuple(v for v in self._states if v != EGO)
        centers, yaws = self._poses(ids)
        labels = tuple(self._label[v] for v in ids)
        size = np.array([CLASSES[lb][:3] for lb in labels], np.float64).reshape(-1, 3)
        paint = np.array([self._paint[v] for v in ids], np.uint8)
        return Vehicles(ids, labels, centers, yaws, size, paint)

    def close(self) -> None:
        """End the libsumo simulation (a new Traffic may start afterwards)."""
        self._sumo.close()

    def _drag_rears(self) -> None:
        """Move every rear bumper after its front bumper (`drag_rear`); new or teleported vehicles start
        one body length behind along SUMO's angle."""
        c = self._sumo.constants
        ids = list(self._states)
        front = np.array([self._states[v][c.VAR_POSITION] for v in ids], np.float64).reshape(-1, 2)
        length = np.array([CLASSES[self._label[v]][0] for v in ids], np.float64)
        yaw = np.radians(90.0 - np.array([self._states[v][c.VAR_ANGLE] for v in ids], np.float64))  # compass, cw
        start = front - length[:, None] * np.c_[np.cos(yaw), np.sin(yaw)]
        rear = np.array([self._rear.get(v, start[i]) for i, v in enumerate(ids)], np.float64).reshape(-1, 2)
        jumped = np.linalg.norm(front - rear, axis=1) > 2 * length
        rear[jumped] = start[jumped]
        self._rear = dict(zip(ids, drag_rear(front, rear, length), strict=True))

    def _poses(self, ids: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) centres and (K,) yaws of `ids`, wander included, vectorised over vehicles."""
        c = self._sumo.constants
        states = [self._states[v] for v in ids]
        xy = np.array([s[c.VAR_POSITION] for s in states], np.float64).reshape(-1, 2)
        body = xy - np.array([self._rear[v] for v in ids], np.float64).reshape(-1, 2)
        yaw = np.arctan2(body[:, 1], body[:, 0])
        speed = np.array([s[c.VAR_SPEED] for s in states], np.float64)
        dims = np.array([CLASSES[self._label[v]][:2] for v in ids], np.float64).reshape(-1, 2)
        lane_w = np.array([getattr(self._net.lanes.get(s[c.VAR_LANE_ID]), "width_m", np.inf) for s in states])
        amp, rate, phase = np.stack([self._wander[v] for v in ids], axis=1) if ids else np.zeros((3, 0, 3))
        arg = rate * self._t + phase  # (K, 3)
        limit = np.maximum(0.0, (lane_w - dims[:, 1]) / 2 - 0.1)
        off = np.clip(np.sum(amp * np.sin(arg), axis=1), -limit, limit)
        d_off = np.sum(amp * rate * np.cos(arg), axis=1)
        heading = np.c_[np.cos(yaw), np.sin(yaw)]
        normal = np.c_[-heading[:, 1], heading[:, 0]]
        centre = xy - heading * dims[:, :1] / 2 + normal * off[:, None]  # SUMO reports the front bumper
        return centre, yaw + np.arctan2(d_off, np.maximum(speed, 2.0))

    def _define_types(self) -> None:
        vt = self._sumo.vehicletype
        for name, (length, width, height, vmax) in CLASSES.items():
            vt.copy("DEFAULT_VEHTYPE", name)
            vt.setLength(name, length)
            vt.setWidth(name, width)
            vt.setHeight(name, height)
            vt.setMaxSpeed(name, vmax)
            vt.setMinGap(name, 2.0 if name in ("truck", "bus") else 2.5 - 0.5 * (name == "motorcycle"))
        vt.copy("car", "ego_type")
        vt.setParameter("ego_type", "has.rerouting.device", "false")  # a reroute would cut its loop short

    def _load_routes(self, world: World) -> list[str]:
        routes = []
        for k, el in enumerate(ET.parse(world.routes_path).getroot().iter("route")):
            edges = el.get("edges", "").split()
            if len(edges) >= 2 and all(e in self._net.edges for e in edges):
                self._sumo.route.add(f"pool{k}", edges)
                routes.append(f"pool{k}")
        if not routes:
            raise SensorError(f"world {world.name}: no drivable routes; is the network connected for cars?")
        return routes

    def _add_ego(self) -> float:
        edges, length = plan_ego_loop(self._net, self._cfg.ego_loop_length_m, self._rng, self._graph)
        self.ego_edges = tuple(edges)
        self._sumo.route.add("ego_route", edges + [e for _ in range(_EGO_LAPS - 1) for e in edges[1:]])
        self._sumo.vehicle.add(EGO, "ego_route", typeID="ego_type", departLane="best", departSpeed="0")
        self._sumo.vehicle.setSpeedFactor(EGO, self._cfg.ego_speed_factor)
        self._sumo.vehicle.setColor(EGO, (255, 0, 255, 255))
        self._label[EGO] = "car"
        self._paint[EGO] = int(VEHICLES[0])
        self._wander[EGO] = self._wander_params()
        log.info("ego loop: %d edges, %.0f m per lap", len(edges), length)
        return length

    def _fill(self, missing: int) -> None:
        for _ in range(min(max(missing, 0), _MAX_INSERT_PER_STEP if self._t > 0 else missing)):
            vid = f"v{self._n_added}"
            self._n_added += 1
            label = str(self._rng.choice(list(CLASSES), p=self._mix))
            route = self._routes[int(self._rng.integers(len(self._routes)))]
            depart_pos = "random" if self._t == 0 else "base"
            self._sumo.vehicle.add(vid, route, typeID=label, departLane="best", departPos=depart_pos,
                                   departSpeed="max")
            self._label[vid] = label
            self._paint[vid] = int(self._rng.choice(VEHICLES))
            self._wander[vid] = self._wander_params()

    def _wander_params(self) -> np.ndarray:
        """Three slow sinusoids with random periods and phases; their sum has std lateral_wander_m."""
        tau = self._cfg.lateral_wander_tau_s
        amp = np.full(3, self._cfg.lateral_wander_m * np.sqrt(2 / 3))
        rate = 2 * np.pi / self._rng.uniform(2 * tau, 8 * tau, 3)
        phase = self._rng.uniform(0, 2 * np.pi, 3)
        return np.stack([amp, rate, phase])


def drag_rear(front: np.ndarray, rear: np.ndarray, length_m: np.ndarray) -> np.ndarray:
    """New (K, 2) rear bumpers: one body length behind the (K, 2) fronts, on the line to the old rears.

    A rigid car's rear axle trails its front this way, so the heading turns gradually through a kink in
    the path (over about one body length) instead of jumping with the lane's angle.
    """
    body = front - rear
    gap = np.linalg.norm(body, axis=1, keepdims=True)
    return front - length_m[:, None] * body / np.maximum(gap, 1e-9)


def edge_graph(net: RoadNetwork) -> nx.DiGraph:
    """Normal edges joined where a lane continues (through junction lanes) into the next edge."""
    graph = nx.DiGraph()
    for edge in net.edges.values():
        length = float(np.sum(np.linalg.norm(np.diff(net.lanes[edge.lane_ids[0]].shape, axis=0), axis=1)))
        graph.add_node(edge.id, length=length)
    for edge in net.edges.values():
        for lane_id in edge.lane_ids:
            stack, seen = list(net.lanes[lane_id].successors), set()
            while stack:
                nxt = net.lanes[stack.pop()]
                if nxt.id in seen:
                    continue
                seen.add(nxt.id)
                if nxt.internal:
                    stack += nxt.successors
                elif nxt.edge_id != edge.id:
                    graph.add_edge(edge.id, nxt.edge_id, weight=graph.nodes[nxt.edge_id]["length"])
    return graph


def demand(net: RoadNetwork, cfg: TrafficConfig) -> int:
    """Other vehicles to keep on the road: `vehicles_per_lane_km` of the drivable lanes, at most `vehicles`."""
    lane_km = sum(float(np.sum(np.linalg.norm(np.diff(ln.shape, axis=0), axis=1)))
                  for ln in net.lanes.values() if not ln.internal) / 1e3
    n = min(cfg.vehicles, int(round(cfg.vehicles_per_lane_km * lane_km)))
    log.info("traffic: %d vehicles on %.1f lane-km", n, lane_km)
    return n


def plan_ego_loop(net: RoadNetwork, target_m: float, rng: np.random.Generator,
                  graph: nx.DiGraph | None = None) -> tuple[list[str], float]:
    """A figure-eight of about `target_m`: two petals of two waypoints each, joined at a start near the centre.

    Each lap passes the start street twice and the whole loop once more on the next lap, so the
    robot keeps revisiting what it mapped (loop closures) well within a kilometre.
    """
    graph = edge_graph(net) if graph is None else graph
    core = max(nx.strongly_connected_components(graph), key=len)
    ids = sorted(core)
    mid = np.array([net.lanes[net.edges[e].lane_ids[0]].shape.mean(axis=0) for e in ids])
    centre = mid.mean(axis=0)
    long_enough = np.array([graph.nodes[e]["length"] > 25 for e in ids])
    dist = np.linalg.norm(mid - centre, axis=1) + np.where(long_enough, 0, 1e9)
    start = ids[int(np.argmin(dist + rng.uniform(0, 50, len(ids))))]
    theta = rng.uniform(0, 2 * np.pi)
    angles = theta + np.radians([-35.0, 35.0, 145.0, 215.0])  # petal one, then petal two opposite it
    best: tuple[list[str], float] | None = None
    radius = target_m / 8.0
    for _ in range(6):
        targets = mid[ids.index(start)] + radius * np.c_[np.cos(angles), np.sin(angles)]
        # never the start itself: on a net of long edges (a motorway junction) every target is nearest to
        # it, and the "loop" was the start edge alone, driven to its end in seconds
        not_start = np.where(np.asarray(ids) == start, np.inf, 0.0)
        near = [ids[int(np.argmin(np.linalg.norm(mid - t, axis=1) + not_start))] for t in targets]
        waypoints = [start, near[0], near[1], start, near[2], near[3], start]
        route = [start]
        for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
            if a != b:
                route += nx.shortest_path(graph, a, b, weight="weight")[1:]
        length = sum(graph.nodes[e]["length"] for e in route[1:]) + graph.nodes[start]["length"]
        if best is None or abs(length - target_m) < abs(best[1] - target_m):
            best = (route, length)
        radius *= (target_m / length) ** 0.8 if length > 0 else 1.5
    if best is None or len(best[0]) < 3:
        raise SensorError("the network has no loop for the ego to drive (its largest strongly connected part "
                          f"has {len(core)} edges); give a larger or better connected --world")
    return best
