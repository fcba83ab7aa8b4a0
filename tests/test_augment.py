"""Augmentation of docs/method.md §8: one transform for maps (backward) and polylines (forward)."""

import math

import cv2
import numpy as np
import pytest
import shapely
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from learner.augment import (
    UNOBSERVED,
    Transform,
    Warp,
    camera_dropped,
    densify,
    draw_transform,
    drop_camera,
    headings,
    identity,
    jitter,
    simplify,
)
from learner.config import AugmentConfig, LabelConfig
from learner.labels import LabelMaker
from learner.world_model.data import PairMaker
from learner.world_model.synthetic import synthetic_sample
from replay.schema import LAYERS

N = 256
CFG = AugmentConfig()


def random_transforms(count: int, src: int = N, seed: int = 0) -> list[Transform]:
    rng = np.random.default_rng(seed)
    return [draw_transform(rng, CFG, src, 0.2, N, 0.2) for _ in range(count)]


def test_warp_fixes_the_ends_and_moves_the_centre() -> None:
    d_max = 0.15 * N
    for d in (-d_max, -10.0, 5.76, d_max):
        w = Warp.centred_at(N, N / 2 + d)
        assert w.apply(np.array([0.0, N - 1.0, N / 2 + d])) == pytest.approx([0.0, N - 1.0, N / 2])
    # minimum slope ~0.34 at |d| = d_max (docs/method.md §8)
    w = Warp.centred_at(N, N / 2 + d_max)
    slopes = np.diff(w.apply(np.arange(N, dtype=np.float64)))
    assert slopes.min() == pytest.approx(0.34, abs=0.01) and (slopes > 0).all()


def test_warp_inverse_inside_and_outside_the_frame() -> None:
    x = np.linspace(-100.0, N + 100.0, 2001)
    for d in (-38.4, 0.5, 38.4):
        w = Warp.centred_at(N, N / 2 + d)
        assert np.abs(w.invert(w.apply(x)) - x).max() < 1e-9


def test_forward_of_backward_is_identity() -> None:
    rng = np.random.default_rng(1)
    rc_out = rng.uniform(-20, N + 20, size=(5000, 2))
    for t in random_transforms(50, src=512):
        err = np.abs(t.output_of(t.source_of(rc_out)) - rc_out).max()
        assert err < 1e-6  # the requirement is < 0.5 px


def test_identity_remap_and_centre_crop_are_exact() -> None:
    rng = np.random.default_rng(2)
    maps = rng.uniform(size=(2, 512, 512)).astype(np.float32)
    assert np.array_equal(identity(512, 0.2, 512, 0.2).remap(maps, 0.0), maps)
    crop = identity(512, 0.2, N, 0.2).remap(maps, 0.0)
    assert np.array_equal(crop, maps[:, 128:384, 128:384])


def test_rotation_by_90_deg_is_rot90() -> None:
    rng = np.random.default_rng(3)
    maps = rng.uniform(size=(1, N, N)).astype(np.float32)
    t = Transform(N, 0.2, N, 0.2, rotation_rad=math.pi / 2)
    assert np.array_equal(t.remap(maps, 0.0, nearest=True)[0], np.rot90(maps[0]))  # counter-clockwise


def test_shift_and_zoom_move_points_as_metres_say() -> None:
    c = (N - 1) / 2
    t = Transform(N, 0.2, N, 0.2, shift_m=(2.0, -1.0), zoom=2.0)
    # the source point 2 m right and 1 m down of the pose is the output centre; 10 m further right is 25 px
    rc_src = np.array([[c + 5.0, c + 10.0], [c + 5.0, c + 60.0]])
    assert t.output_of(rc_src) == pytest.approx(np.array([[c, c], [c, c + 25.0]]))


def test_headings_rotate_with_the_map() -> None:
    poly = np.array([[128.0, 100.0], [100.0, 120.0], [90.0, 160.0], [120.0, 170.0]])
    for phi in (0.3, math.pi / 2, 2.5, 5.9):
        t = Transform(N, 0.2, N, 0.2, rotation_rad=phi, shift_m=(3.0, 4.0), zoom=1.07)
        diff = np.angle(np.exp(1j * (headings(t.polyline(poly)) - headings(poly) - phi)))
        assert np.abs(diff).max() < 1e-9


def test_densify_keeps_the_vertices_and_the_spacing() -> None:
    poly = np.array([[0.0, 0.0], [0.0, 3.0], [0.0, 3.0], [4.0, 3.0]])
    dense = densify(poly, 0.5)
    assert np.hypot(*np.diff(dense, axis=0).T).max() <= 0.5 + 1e-12
    for v in poly:
        assert np.isclose(dense, v).all(axis=1).any()
    assert np.array_equal(dense[[0, -1]], poly[[0, -1]])


def draw(rc: np.ndarray, size: int, thickness: int) -> np.ndarray:
    """A polyline drawn with cv2 at 1/256 px precision, (row, col) -> (size, size) uint8 {0, 1}."""
    img = np.zeros((size, size), np.uint8)
    pts = np.round(rc[:, ::-1] * 256).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], False, 1, thickness=thickness, shift=8)
    return img


def signed_distance(rc: np.ndarray, size: int) -> np.ndarray:
    """(size, size) float32: signed distance (px) of each cell centre from the polyline, smooth across it."""
    fine = densify(rc, 0.02)
    tangent = np.gradient(fine, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    rr, cc = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    cells = np.stack([rr.ravel(), cc.ravel()], axis=1).astype(np.float64)
    out = np.full(len(cells), 100.0)  # cells farther than 8 px never neighbour a curve point
    _, k = cKDTree(fine).query(cells, distance_upper_bound=8.0)
    near = k < len(fine)
    d, tk = cells[near] - fine[k[near]], tangent[k[near]]
    out[near] = tk[:, 0] * d[:, 1] - tk[:, 1] * d[:, 0]
    return out.reshape(size, size).astype(np.float32)


def test_polyline_drawn_then_warped_overlays_the_warped_polyline_drawn() -> None:
    # a curve through a 512 canvas, warped onto the 256 crop (docs/method.md §8: same T, same index axes)
    s = np.linspace(0, 1, 60)
    poly = np.stack([256 + 120 * np.sin(3 * s) - 60, 150 + 220 * s], axis=1)
    field = signed_distance(poly, 512)[None]  # zero exactly on the curve, linear across it
    stroke = draw(poly, 512, 3)[None].astype(np.float32)
    checked = 0
    for t in random_transforms(20, src=512, seed=4):
        line = densify(t.polyline(poly), 0.5)
        inside = (line >= 1).all(axis=1) & (line <= N - 2).all(axis=1)
        if inside.sum() < 50:
            continue
        checked += 1
        # the remapped field vanishes on the forward-mapped polyline: they overlay within 0.5 px
        warped_field = t.remap(field, 100.0)[0]
        offset = map_coordinates(warped_field, line[inside].T, order=1)
        assert np.abs(offset).max() < 0.5 and np.abs(offset).mean() < 0.1
        # and the drawn stroke, remapped, covers every point of the forward-mapped polyline
        warped_stroke = t.remap(stroke, 0.0, nearest=True)[0] > 0.5
        r, c = np.round(line[inside]).astype(int).T
        assert warped_stroke[r, c].mean() > 0.99
    assert checked >= 10


def test_draws_follow_the_method() -> None:
    ts = random_transforms(3000, seed=5)
    zooms = np.array([t.zoom for t in ts])
    assert zooms.min() >= 0.9 and zooms.max() <= 1.1
    assert max(math.hypot(*t.shift_m) for t in ts) <= 10.0
    d_max = 0.15 * N
    centres = []
    for t in ts:
        for w in (t.warp_row, t.warp_col):
            # recover d from f(w) = N/2: the positive root of b w^2 + a w - N/2 = 0
            centres.append(w.invert(np.array([N / 2]))[0] - N / 2 if w else 0.0)
    d = np.abs(np.array(centres))
    assert d.max() <= d_max + 1e-6
    assert 0.28 < np.mean(np.isclose(d, d_max)) < 0.36  # ~32 % of draws land on +-d_max
    off = AugmentConfig(rotation=False, translation_max_m=0.0, zoom_sigma=0.0, warp_max_ratio=0.0)
    t = draw_transform(np.random.default_rng(0), off, N, 0.2, N, 0.2)
    assert t == identity(N, 0.2, N, 0.2)


def test_jitter_leaves_road_alone_and_refills_unobserved_cells() -> None:
    rng = np.random.default_rng(6)
    bev = rng.uniform(size=(9, 64, 64)).astype(np.float32)
    observed = rng.uniform(size=(64, 64)) > 0.3
    kept = [LAYERS.index(k) for k in ("r", "ground", "height", "density")]  # never jittered
    for _ in range(20):
        out = jitter(bev, observed, rng, CFG)
        assert np.array_equal(out[kept][:, observed], bev[kept][:, observed])
        assert (out >= 0).all() and (out <= 1).all()
        assert np.array_equal(out[:, ~observed], np.repeat(UNOBSERVED[:, None], (~observed).sum(), axis=1))
    for k in ("eps", "R", "G", "B", "intensity"):
        assert not np.array_equal(out[LAYERS.index(k), observed], bev[LAYERS.index(k), observed])


def test_eps_and_the_lidar_intensity_share_one_draw() -> None:
    bev = np.random.default_rng(1).uniform(size=(9, 32, 32)).astype(np.float32)
    bev[6] = bev[1]
    out = jitter(bev, np.ones((32, 32), bool), np.random.default_rng(2), CFG)
    assert np.array_equal(out[1], out[6]) and not np.array_equal(out[1], bev[1])


def test_camera_dropout_sets_exactly_the_camera_layers_to_their_fill() -> None:
    bev = np.random.default_rng(3).uniform(size=(9, 16, 16)).astype(np.float32)
    out = drop_camera(bev)
    np.testing.assert_array_equal(out[:5], np.broadcast_to(UNOBSERVED[:5, None, None], (5, 16, 16)))
    np.testing.assert_array_equal(out[5:], bev[5:])
    assert UNOBSERVED[:5].tolist() == pytest.approx([0.5, 0.0266, 0.0, 0.0, 0.0], abs=1e-4)
    rng = np.random.default_rng(0)
    assert not any(camera_dropped(rng, CFG) for _ in range(100))  # off by default ...
    assert rng.random() == np.random.default_rng(0).random()  # ... and then it draws nothing
    always = AugmentConfig(camera_dropout=1.0, geometric=False, photometric=False)
    labels = LabelConfig(size_px=128, resolution_m=0.4)
    grid = LabelMaker(labels, always, train=False).grid
    sample = synthetic_sample(np.random.default_rng(4), grid)
    for train in (True, False):  # training examples only
        ex = LabelMaker(labels, always, train=train).make(sample, np.random.default_rng(5))
        assert np.all(ex.bev[:5] == UNOBSERVED[:5, None, None]) == train
        assert np.any(ex.bev[5:] != UNOBSERVED[5:, None, None])  # the lidar's layers stay
    pair = PairMaker(grid, always, train=True, condition="present").make(sample, np.random.default_rng(5))
    for x in (pair.present, pair.full):  # present and full alike
        np.testing.assert_array_equal(x[:5], np.broadcast_to(UNOBSERVED[:5, None, None], x[:5].shape))
    untouched = PairMaker(grid, always, train=False, condition="present").make(sample, np.random.default_rng(5))
    np.testing.assert_array_equal(untouched.present[5:], pair.present[5:])


def test_intensity_scale_is_symmetric() -> None:
    # on a constant intensity only the scale operation changes anything
    rng = np.random.default_rng(7)
    bev = np.full((9, 8, 8), 0.5, np.float32)
    observed = np.ones((8, 8), bool)
    values = np.array([jitter(bev, observed, rng, CFG)[1, 4, 4] for _ in range(2000)])
    scaled = values[~np.isclose(values, 0.5, atol=1e-6)] / 0.5
    assert 0.3 < len(scaled) / len(values) < 0.8
    assert scaled.min() >= 0.6**3 - 1e-6 and scaled.max() <= 1.0 / 0.5 + 1e-6  # <= 3 factors, then clip
    assert np.mean(scaled > 1) == pytest.approx(0.5, abs=0.08)  # the reference always darkened


def test_warped_polyline_keeps_its_vertices_and_follows_the_curve() -> None:
    warps = {"warp_row": Warp.centred_at(N, N / 2 + 38.4), "warp_col": Warp.centred_at(N, N / 2 - 20)}
    t = Transform(N, 0.2, N, 0.2, **warps)
    poly = np.array([[10.0, 10.0], [240.0, 200.0], [240.0, 205.0]])  # one long segment, one short
    out = t.polyline(poly)
    exact = t.output_of(densify(poly, 0.05))
    assert all(np.isclose(out, v).all(axis=1).any() for v in t.output_of(poly))
    assert shapely.distance(shapely.points(exact), shapely.LineString(out)).max() < 0.1 + 1e-9
    assert len(out) < 40  # not a vertex every half pixel for the rasteriser


def test_windowed_remap_reads_what_the_whole_canvas_gave() -> None:
    """Decoding only the window a draw reads changes no cell: bilinear and nearest, shifted or not."""
    rng = np.random.default_rng(1)
    maps = rng.uniform(0, 1, size=(2, 512, 512)).astype(np.float32)
    for t in [draw_transform(rng, CFG, 512, 0.2, n, res) for n, res in ((128, 0.4), (256, 0.2)) for _ in range(40)]:
        src = t.source_of(np.stack(np.meshgrid(np.arange(t.out_size_px), np.arange(t.out_size_px),
                                               indexing="ij"), axis=-1).reshape(-1, 2).astype(np.float64))
        row, col = (src[:, i].reshape(t.out_size_px, t.out_size_px).astype(np.float32) for i in (0, 1))
        at = t.sampling()
        for interp, nearest in ((cv2.INTER_LINEAR, False), (cv2.INTER_NEAREST, True)):
            whole = np.stack([cv2.remap(m, col, row, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0.3)
                              for m in maps])
            assert np.array_equal(at.remap(at.crop(maps), 0.3, nearest=nearest), whole)


def test_flat_lines_skip_geos_with_its_result() -> None:
    """simplify() equals GEOS's topology-preserving simplify on warped segments, flat and bent alike."""
    t = random_transforms(1, seed=5)[0]
    rng = np.random.default_rng(2)
    lines = [t.output_of(densify(rng.uniform(0, N, size=(2, 2)), 0.5)) for _ in range(300)]
    lines += [np.array([[0.0, 0.0], [1.0, 0.15], [2.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.05], [2.0, 0.0]])]
    points, owner = np.concatenate(lines), np.repeat(np.arange(len(lines)), [len(x) for x in lines])
    got, got_of = simplify(points, owner, 0.1)
    want, want_of = shapely.get_coordinates(shapely.simplify(shapely.linestrings(points, indices=owner), 0.1),
                                            return_index=True)
    assert np.array_equal(got, want) and np.array_equal(got_of, want_of)


def test_polylines_at_once_equal_one_by_one() -> None:
    polys = [np.array([[10.0, 10.0], [240.0, 200.0], [240.0, 205.0]]), np.zeros((1, 2)),
             np.array([[3.0, 4.0], [3.0, 4.0], [90.0, 100.0]]), np.array([[50.0, 20.0], [20.0, 60.0]])]
    for t in random_transforms(10, seed=3):
        for one, many in zip([t.polyline(p) for p in polys], t.polylines(polys), strict=True):
            assert np.array_equal(one, many)
