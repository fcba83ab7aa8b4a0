"""Ours: a path the DP does not support, re-traced along its lane by a lateral Viterbi.

One Bezier from border to border (docs/method.md §9) cannot follow a lane that jogs sideways, as the
simulator's lanes do where a turn lane opens 20-30 m before a junction: straight, a 3 m S-bend
over about 8 m, straight again, and often a turn. The best Bezier of such a pair cuts the bend,
its heading goes unsupported there for metres (support.py), and the lane is lost (much of the GT
of a grid drive's multi-lane junctions). Re-tracing gives such a path a second
chance: vertices every `step_m` along the Bezier, each free to move along its normal within
+-`half_width_m` in steps of one pixel, choose the offsets that minimise the path score's two
terms per step (docs/method.md §9, Pairs and paths): -log SLP at the vertex and -log of the DP mass within
+-k bins of the step's heading (the heading test of support.py, so a 10 deg bin edge does not
decide). The lateral step per vertex is at most `_MAX_SLOPE` of the step and changes by at
most one pixel per vertex (a second-order state: offset and last lateral step), and the trace
itself turns by at most step / `MIN_RADIUS_M` per vertex: a radius of 3 m, so it cannot kink from
one lane onto another where they cross (an outer-lane turn of a multi-lane junction riding the
straight lane into a crossing and leaving on the crossing lane; sim jogs bend at about 6 m). A
lane change has no supported heading between the lanes however it is traced, so the support
check still drops it.
"""

from __future__ import annotations

import logging

import numpy as np

from agent.lanes.graph import arc_lengths
from agent.lanes.support import heading_bins, headings, mass_at, window_table

log = logging.getLogger(__name__)

EPS = 1e-24  # as in the path score (docs/method.md §9)
_MAX_SLOPE = 0.8  # lateral metres per metre along the Bezier (39 deg off it); a sim jog is 3 m over ~8 m
_END_PX = 1  # the ends stay within this many offset steps of the entry and exit
MIN_RADIUS_M = 3.0  # the tightest bend of a trace


def trace_paths(
    polylines_rc: list[np.ndarray],
    slp: np.ndarray,
    dp: np.ndarray,
    *,
    step_px: float,
    half_width_px: float,
    min_radius_px: float,
    half_bins: int,
) -> list[np.ndarray]:
    """(V_i, 2) float64 pixel polylines (row, col): each (T_i, 2) input re-traced along its lane.

    `slp` (N, N) float32 is zero outside F; `dp` (M, N, N) float32. Offsets are whole pixels; the
    vertices are `step_px` apart along each input, ends included.
    """
    if not polylines_rc:
        return []
    n = slp.shape[0]
    base, valid = _vertices(polylines_rc, step_px)  # (P, V, 2), (P, V)
    order = np.argsort(-valid.sum(axis=1), kind="stable")  # longest first: the paths still going are a prefix
    base, valid = base[order], valid[order]
    count = valid.sum(axis=1)  # vertices per path, descending
    p_count, v_count = valid.shape
    tangent = np.gradient(base, axis=1)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=2, keepdims=True), 1e-12)
    normal = np.stack([tangent[..., 1], -tangent[..., 0]], axis=2)  # right of travel
    k = int(half_width_px)
    offsets = np.arange(-k, k + 1, dtype=np.float64)  # (O,) px
    d_max = max(1, int(round(_MAX_SLOPE * step_px)))
    steps = np.arange(-d_max, d_max + 1)  # (D,) lateral step per vertex, in offsets
    q = base[:, :, None] + offsets[None, None, :, None] * normal[:, :, None]  # (P, V, O, 2)
    cell = np.clip(np.rint(q).astype(np.int64), 0, n - 1)
    flat = cell[..., 0] * n + cell[..., 1]  # (P, V, O)
    inside = ((q > -0.5) & (q < n - 0.5)).all(axis=-1)
    unary = np.where(inside, -np.log(slp.ravel()[flat] + EPS), -np.log(EPS))  # (P, V, O)
    pair, heading = _step_costs(q, flat, steps, dp, half_bins)  # (P, V - 1, O, D): from offset o by step d
    max_turn = step_px / min_radius_px  # rad per vertex
    # second-order Viterbi over (offset o, last step d); padded vertices keep their state
    o_count, d_count = len(offsets), len(steps)
    src = np.arange(o_count)[:, None] - steps[None, :]  # (O, D): offset the step d came from
    src_ok = (src >= 0) & (src < o_count)
    src = np.clip(src, 0, o_count - 1)
    start = np.where(np.abs(offsets) <= _END_PX, unary[:, 0], np.inf)  # (P, O)
    best = np.repeat(start[:, :, None], d_count, axis=2)  # any first step
    back = np.zeros((p_count, v_count, o_count, d_count), np.int8)  # the previous step's index
    for i in range(v_count - 1):
        g = int(np.count_nonzero(count > i + 1))  # the paths with a vertex i + 1; the others keep their state
        prev = [_shift(best[:g], s) for s in (-1, 0, 1)]  # (G, O, D) each: the previous step was d + s
        if i > 0:  # the step that arrived at o (heading[:, i - 1] from its source offset) vs the next one
            arrived = heading[:g, i - 1][:, src, np.arange(d_count)]  # (G, O, D)
            for j, s in enumerate((-1, 0, 1)):  # where prev is inf, came is filled
                turn = _turn(heading[:g, i], _shift(arrived, s, fill=0.0))
                prev[j] = np.where(turn <= max_turn, prev[j], np.inf)
        low, arg = prev[0], np.zeros(prev[0].shape, np.int8)  # the first lowest of the three, as argmin
        for j in (1, 2):
            lower = prev[j] < low
            low, arg = np.where(lower, prev[j], low), np.where(lower, np.int8(j), arg)
        low = low + pair[:g, i]  # (G, O, D)
        back[:g, i + 1] = arg[:, src, np.arange(d_count)] - 1
        best[:g] = np.where(src_ok, low[:, src, np.arange(d_count)], np.inf) + unary[:g, i + 1, :, None]
    end = np.where((np.abs(offsets) <= _END_PX)[None, :, None], best, np.inf)
    o, d = np.unravel_index(end.reshape(p_count, -1).argmin(axis=1), (o_count, d_count))
    found = np.isfinite(end.reshape(p_count, -1).min(axis=1))  # else no trace within the bounds: keep the input
    chosen = np.zeros((p_count, v_count), np.int64)
    for i in range(v_count - 1, -1, -1):  # backtrack; padded vertices repeat their successor's state
        chosen[:, i] = o
        move = found & valid[:, i] & (i > 0)
        o = np.where(move, o - steps[d], o)
        d = np.where(move, d + back[np.arange(p_count), i, chosen[:, i], d], d)
    traced = np.take_along_axis(q, chosen[:, :, None, None].repeat(2, axis=3), axis=2)[:, :, 0]
    out = [t[m] if ok else b[m] for t, b, m, ok in zip(traced, base, valid, found, strict=True)]
    return [out[k] for k in np.argsort(order)]  # in input order


def _vertices(polylines_rc: list[np.ndarray], step_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(P, V, 2) points every ~step_px along each polyline, ends included, padded with the end; (P, V) valid."""
    out = []
    for rc in polylines_rc:
        s = arc_lengths(rc)
        t = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step_px)) + 1))
        out.append(np.stack([np.interp(t, s, rc[:, 0]), np.interp(t, s, rc[:, 1])], axis=1))
    v = max(len(p) for p in out)
    valid = np.arange(v)[None, :] < np.array([len(p) for p in out])[:, None]
    pad = np.stack([np.concatenate([p, np.repeat(p[-1:], v - len(p), axis=0)]) for p in out])
    return pad, valid


def _step_costs(
    q: np.ndarray, flat: np.ndarray, steps: np.ndarray, dp: np.ndarray, half_bins: int
) -> tuple[np.ndarray, np.ndarray]:
    """(P, V - 1, O, D) -log DP mass within +-half_bins of the heading from q[:, i, o] to q[:, i + 1, o + d],
    and that heading (rad)."""
    o_count = q.shape[2]
    dst = np.clip(np.arange(o_count)[:, None] + steps[None, :], 0, o_count - 1)  # (O, D)
    qr, qc = np.ascontiguousarray(q[..., 0]), np.ascontiguousarray(q[..., 1])  # gathers of 8-byte items
    theta = headings(qr[:, 1:, dst] - qr[:, :-1, :, None], qc[:, 1:, dst] - qc[:, :-1, :, None])
    b = heading_bins(theta, dp.shape[0])
    cells = flat[:, :-1, :, None]
    mass = mass_at(dp, half_bins, b, cells, window_table(dp, half_bins, b.size))
    return -np.log(mass + EPS), theta  # steps off the offset range are clipped here and never chosen


def _turn(heading: np.ndarray, came: np.ndarray) -> np.ndarray:
    """|(heading - came + pi) mod 2 pi - pi| of headings in [0, 2 pi], bit for bit, without np.mod's fmod:
    x = heading - came + pi lies in [-pi, 3 pi], where x - 2 pi is exact (Sterbenz) and x + 2 pi is
    what np.mod rounds to."""
    x = heading - came + np.pi
    x = np.where(x >= 2 * np.pi, x - 2 * np.pi, x)
    return np.abs(np.where(x < 0, x + 2 * np.pi, x) - np.pi)


def _shift(a: np.ndarray, s: int, fill: float = np.inf) -> np.ndarray:
    """a[..., j + s] along the last axis, `fill` where that falls off it."""
    if s == 0:
        return a
    out = np.full_like(a, fill)
    if s > 0:
        out[..., :-s] = a[..., s:]
    else:
        out[..., -s:] = a[..., :s]
    return out
