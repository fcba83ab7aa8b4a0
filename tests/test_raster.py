"""The shared rasteriser: one pixel convention, bins, labels and direction targets (docs/method.md §1, 3, 4)."""

import numpy as np
import pytest

from agent.lanes.raster import (
    Grid,
    bin_centres,
    direction_target,
    draw_polylines,
    heading_to_bin,
    metric_to_pixel,
    pixel_to_metric,
    slp_label,
    von_mises_table,
)

GRID = Grid()


def test_metric_pixel_convention_and_round_trip() -> None:
    xy = np.array([[0.0, 0.0], [0.2, 0.0], [0.0, 0.2], [-25.5, 25.5]])
    before = xy.copy()
    rc = metric_to_pixel(xy, GRID)
    np.testing.assert_allclose(rc, [[127.5, 127.5], [127.5, 128.5], [126.5, 127.5], [0.0, 0.0]])
    np.testing.assert_allclose(pixel_to_metric(rc, GRID), xy)
    np.testing.assert_array_equal(xy, before)  # never mutates its input


def test_bins_follow_one_convention() -> None:
    delta = 2 * np.pi / 36
    theta = np.array([0.0, delta - 1e-9, delta, 2 * np.pi - 1e-9, -1e-9, 2 * np.pi, 7 * np.pi])
    np.testing.assert_array_equal(heading_to_bin(theta), [0, 0, 1, 35, 35, 0, 18])
    np.testing.assert_allclose(bin_centres()[[0, 35]], [0.5 * delta, 35.5 * delta])


def test_slp_label_is_three_px_wide_and_cropped_at_the_edge() -> None:
    y = slp_label([np.array([[-40.0, 0.0], [40.0, 0.0]])], GRID)  # y = 0 sits on row 127.5 -> 128
    assert y.dtype == np.uint8 and y.shape == (256, 256)
    np.testing.assert_array_equal(np.flatnonzero(y[:, 10]), [127, 128, 129])
    assert y.sum() == 3 * 256  # crosses the whole frame, nothing drawn outside
    assert slp_label([np.array([[30.0, 30.0], [40.0, 40.0]])], GRID).sum() == 0


def test_draw_polylines_width() -> None:
    p = draw_polylines([np.array([[-40.0, 0.1], [40.0, 0.1]])], GRID, width_px=1)
    assert p.dtype == bool and p.sum() == 256


def test_direction_target_values_of_method_section_4() -> None:
    d = 2 * np.pi / 36
    mid = np.array([[-30.0, 0.0], [30.0, 0.0]])  # heading 0: on the bin edge between 35 and 0
    w, mask = direction_target([mid], GRID)
    assert w.shape == (36, 256, 256) and mask.dtype == bool
    np.testing.assert_allclose(w[[35, 0], 128, 128], [0.467, 0.467], atol=1e-3)
    np.testing.assert_allclose(w[:, mask].sum(axis=0), 1.0, rtol=1e-5)
    assert not w[:, ~mask].any()
    v = von_mises_table()[50]  # 5.0 deg, the centre of bin 0
    np.testing.assert_allclose((v / v.sum())[[35, 0, 1]], [0.171, 0.651, 0.171], atol=1e-3)
    assert d == pytest.approx(np.radians(10))


def test_direction_target_is_multimodal_by_max() -> None:
    east = np.array([[-30.0, 0.0], [30.0, 0.0]])
    w, mask = direction_target([east, east[::-1], east], GRID)
    single, _ = direction_target([east], GRID)

    def entropy(p: np.ndarray) -> float:
        return float(-(p[p > 0] * np.log(p[p > 0])).sum())

    # two opposite modes, each counted once however many polylines carry it: H = H(one mode) + ln 2
    assert entropy(w[:, 128, 128]) == pytest.approx(entropy(single[:, 128, 128]) + np.log(2), abs=1e-5)
    np.testing.assert_allclose(w[[35, 0], 128, 128], w[[17, 18], 128, 128])
