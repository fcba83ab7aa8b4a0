"""The lane fit's cheaper forms equal the plain ones bit for bit, so a fit is the same whichever runs."""

import numpy as np

from agent.eval import synthetic
from agent.eval.baselines import gt_field
from agent.lanes.config import LaneGraphConfig, PixelParams
from agent.lanes.entries import find_border_points
from agent.lanes.graph import arc_lengths, pointwise, resample
from agent.lanes.paths import FieldCosts, PathSearch
from agent.lanes.raster import Grid, heading_to_bin, metric_to_pixel, pixel_heading
from agent.lanes.support import heading_bins, headings, mass_at, window_mass, window_table
from agent.lanes.trace import _turn

RNG = np.random.default_rng(0)
_EDGES = np.array([0.0, -0.0, 1e-300, -1e-300, 1e-17, -1e-17, 1.0, -1.0, 3.0])


def _increments() -> list[np.ndarray]:
    """(K, 2) pixel increments: random, on the integer lattice, and every pair of signed zeros and tiny values."""
    return [
        RNG.normal(size=(100_000, 2)),
        RNG.integers(-3, 4, (10_000, 2)).astype(np.float64),
        np.stack(np.meshgrid(_EDGES, _EDGES), axis=-1).reshape(-1, 2),
    ]


def test_headings_and_their_bins_equal_the_raster_conventions() -> None:
    for d in _increments():
        want = pixel_heading(d)
        got = headings(d[:, 0], d[:, 1])
        assert got.tobytes() == want.tobytes()  # -0.0 included
        np.testing.assert_array_equal(heading_bins(got, 36), heading_to_bin(want, 36))
    at_edges = np.array([0.0, 2 * np.pi, np.nextafter(2 * np.pi, 0), np.pi])  # pixel_heading can round to 2 pi
    np.testing.assert_array_equal(heading_bins(at_edges, 36), heading_to_bin(at_edges, 36))


def test_the_trace_turn_equals_the_wrapped_difference() -> None:
    h = np.concatenate([RNG.uniform(0, 2 * np.pi, 200_000), [0.0, 2 * np.pi, np.pi, np.nextafter(2 * np.pi, 0)]])
    c = np.concatenate([RNG.uniform(0, 2 * np.pi, 200_000), [2 * np.pi, 0.0, np.pi, 0.0]])
    for came in (c, np.zeros_like(c)):  # where no step arrived, came is filled with 0
        want = np.abs((h - came + np.pi) % (2 * np.pi) - np.pi)
        np.testing.assert_array_equal(_turn(h, came), want)


def test_window_mass_lookups_equal_the_gathered_sums() -> None:
    n, bins = 16, 36
    dp = RNG.dirichlet(np.ones(bins), size=(n, n)).transpose(2, 0, 1).astype(np.float32)  # (M, N, N) pmf
    b = RNG.integers(0, bins, 5000)
    cells = RNG.integers(0, n * n, 5000)
    for k in (0, 1, 2):
        gathered = mass_at(dp, k, b, cells, None)
        table = window_table(dp, k, lookups=dp.size + 1)  # enough lookups: the table is built
        assert table is not None and window_table(dp, k, lookups=1) is None
        np.testing.assert_array_equal(mass_at(dp, k, b, cells, table), gathered)
        np.testing.assert_array_equal(window_mass(dp, k).reshape(bins, -1)[b, cells], gathered)
        flat = dp.ravel()  # the plain form: each window bin gathered, summed from b - k up
        plain = sum(flat[(b + j) % bins * (n * n) + cells] for j in range(-k, k + 1))
        np.testing.assert_array_equal(gathered, plain)


def test_arc_lengths_and_resampling_equal_the_plain_forms() -> None:
    lines = [np.cumsum(RNG.normal(size=(int(RNG.integers(1, 300)), 2)), axis=0) for _ in range(100)]
    lines += [np.zeros((3, 2)), np.array([[1.0, 2.0]]), np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])]
    lines += [p.astype(np.float32) for p in lines[:10]]
    for xy in lines:
        plain = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        got = arc_lengths(xy)
        assert got.dtype == plain.dtype and np.array_equal(got, plain)
        s = plain
        if s[-1] > 0:
            t = np.arange(0.0, s[-1], 0.5)
            t = np.append(t, s[-1]) if s[-1] - t[-1] > 1e-9 else t
            plain = np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)
            np.testing.assert_array_equal(resample(xy, 0.5), plain)


def test_a_field_feasible_everywhere_searches_as_one_with_f_gathered() -> None:
    grid, cfg = Grid(128, 0.4), LaneGraphConfig()
    f = gt_field(synthetic.t_junction(), grid)
    feasible = np.ones_like(f.feasible)
    slp = f.slp.astype(np.float32)
    border = find_border_points(slp, f.dp, cfg, PixelParams.of(cfg, grid))
    ei, xi = np.meshgrid(np.arange(len(border.entries_rc)), np.arange(len(border.exits_rc)), indexing="ij")
    p0, p3 = border.entries_rc[ei.ravel()], border.exits_rc[xi.ravel()]
    p0, p3 = p0[np.linalg.norm(p3 - p0, axis=1) > 0], p3[np.linalg.norm(p3 - p0, axis=1) > 0]
    u = (p3 - p0) / np.linalg.norm(p3 - p0, axis=1, keepdims=True)
    search = PathSearch(cfg, grid)
    dp = np.ascontiguousarray(f.dp, dtype=np.float32).ravel()
    found = [
        search.search(p0, p3, u, u, FieldCosts(slp.ravel(), dp, feasible.ravel(), grid.size_px, 36, everywhere))
        for everywhere in (True, False)
    ]
    np.testing.assert_array_equal(found[0].nll, found[1].nll)
    np.testing.assert_array_equal(found[0].controls_rc, found[1].controls_rc)
    assert np.isfinite(found[0].nll).any()


def test_pointwise_conversions_equal_one_call_per_line() -> None:
    grid = Grid(128, 0.4)
    lines = [RNG.normal(0, 20, (int(RNG.integers(1, 50)), 2)) for _ in range(20)]
    got = pointwise(lambda xy: metric_to_pixel(xy, grid), lines)
    assert len(got) == len(lines) and all(
        np.array_equal(g, metric_to_pixel(xy, grid)) for g, xy in zip(got, lines, strict=True)
    )
    assert pointwise(lambda xy: metric_to_pixel(xy, grid), []) == []
