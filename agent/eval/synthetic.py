"""Synthetic road scenes with exact ground-truth lanes, for tests and benchmarks of the graph fit.

Two-way roads with right-hand traffic, `lanes_per_dir` lanes of `lane_width_m` each way; junction
connections are quadratic Beziers whose control point is where the two lane lines cross. Lanes
reach 40 m from the centre, beyond the 25.6 m half-frame, so every crop cuts them at the border.
"""

from __future__ import annotations

import numpy as np

from agent.lanes.graph import Lanes

REACH_M = 40.0
LANE_WIDTH_M = 3.2
STEP_M = 1.0  # GT centrelines are discretised at 1 m (docs/method.md §3, Ground-truth lanes)


def _line(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / STEP_M)) + 1)
    return a + np.linspace(0, 1, n)[:, None] * (b - a)


def _turn(a: np.ndarray, da: np.ndarray, b: np.ndarray, db: np.ndarray) -> np.ndarray:
    """Connection from lane end a (heading da) to lane start b (heading db)."""
    m = np.array([da, -db]).T
    if abs(np.linalg.det(m)) < 1e-9:
        return _line(a, b)
    s = np.linalg.solve(m, b - a)[0]
    c = a + s * da
    length = np.linalg.norm(c - a) + np.linalg.norm(b - c)
    t = np.linspace(0, 1, max(3, int(np.ceil(length / STEP_M)) + 1))[:, None]
    return (1 - t) ** 2 * a + 2 * t * (1 - t) * c + t**2 * b


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def straight(*, lanes_per_dir: int = 1, lane_width_m: float = LANE_WIDTH_M, angle_deg: float = 0.0) -> Lanes:
    """A straight two-way road through the ego, at `angle_deg` CCW from +x."""
    d = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    lines = []
    for sign in (1.0, -1.0):
        for k in range(lanes_per_dir):
            off = (k + 0.5) * lane_width_m * _right(sign * d)
            lines.append(_line(-sign * REACH_M * d + off, sign * REACH_M * d + off))
    return Lanes(tuple(lines), tuple(() for _ in lines))


def curve(*, radius_m: float = 30.0, lanes_per_dir: int = 1, lane_width_m: float = LANE_WIDTH_M) -> Lanes:
    """A two-way road bending left through the ego: an arc of `radius_m` centred on (-radius_m, 0)."""
    centre = np.array([-radius_m, 0.0])
    span = REACH_M / radius_m
    lines = []
    for sign in (1.0, -1.0):  # +1: counter-clockwise about the centre (northbound at the ego)
        for k in range(lanes_per_dir):
            r = radius_m + sign * (k + 0.5) * lane_width_m
            phi = np.linspace(-span, span, int(np.ceil(2 * span * r / STEP_M)) + 1)[:: int(sign)]
            lines.append(centre + r * np.stack([np.cos(phi), np.sin(phi)], axis=1))
    return Lanes(tuple(lines), tuple(() for _ in lines))


def junction(arms_deg: tuple[float, ...], *, lanes_per_dir: int = 1, lane_width_m: float = LANE_WIDTH_M) -> Lanes:
    """Roads from the ego outwards at `arms_deg`, joined by straight, left- and right-turn connections."""
    half = lanes_per_dir * lane_width_m + 2.0  # junction box half-size
    units = [np.array([np.cos(np.radians(a)), np.sin(np.radians(a))]) for a in arms_deg]
    lines: list[np.ndarray] = []
    succ: list[list[int]] = []
    incoming, outgoing = {}, {}
    for i, u in enumerate(units):
        for k in range(lanes_per_dir):
            off_in = (k + 0.5) * lane_width_m * _right(-u)
            incoming[i, k] = len(lines)
            lines.append(_line(REACH_M * u + off_in, half * u + off_in))
            succ.append([])
            off_out = (k + 0.5) * lane_width_m * _right(u)
            outgoing[i, k] = len(lines)
            lines.append(_line(half * u + off_out, REACH_M * u + off_out))
            succ.append([])
    for i, u in enumerate(units):
        for j, v in enumerate(units):
            turn = np.degrees(np.angle(complex(*v) / complex(*-u)))  # heading change, CCW positive
            if i == j or abs(abs(turn) - 180) < 1:
                continue
            lanes = range(lanes_per_dir) if abs(turn) < 30 else [0 if turn > 0 else lanes_per_dir - 1]
            for k in lanes:
                a, b = lines[incoming[i, k]][-1], lines[outgoing[j, k]][0]
                succ[incoming[i, k]].append(len(lines))
                lines.append(_turn(a, -u, b, v))
                succ.append([outgoing[j, k]])
    return Lanes(tuple(lines), tuple(tuple(s) for s in succ))


def four_way(**kw) -> Lanes:
    """A four-way intersection of two two-way roads."""
    return junction((0.0, 90.0, 180.0, 270.0), **kw)


def t_junction(**kw) -> Lanes:
    """A T-junction: a through road east-west and a side road to the south."""
    return junction((0.0, 180.0, 270.0), **kw)


SCENES = {
    "straight": straight,
    "straight_2lane": lambda: straight(lanes_per_dir=2),
    "straight_30deg": lambda: straight(angle_deg=30.0),
    "curve": curve,
    "four_way": four_way,
    "four_way_2lane": lambda: four_way(lanes_per_dir=2),
    "t_junction": t_junction,
}
