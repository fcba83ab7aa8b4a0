"""Sample -> training example: labels drawn after the transform (docs/method.md §3, 4, 8)."""

import itertools
import math

import numpy as np
import torch

from agent.lanes.raster import Grid, bin_centres, direction_target, slp_label
from agent.models.dslp import DslpNet, ModelArgs
from agent.perception.bev.input import road_evidence
from learner.augment import UNOBSERVED
from learner.config import AugmentConfig, LabelConfig, LearnerConfig, OptimConfig
from learner.labels import LabelMaker
from learner.train import Learner, sample_batches
from replay.schema import Sample, Trajectory, from_unit_u8, to_unit_u8

torch.set_num_threads(1)
GRID = Grid(size_px=128, resolution_m=0.2)
LABELS = LabelConfig(size_px=128, resolution_m=0.2)
FAST = OptimConfig(lr=0.01)  # a visible drop in a few steps
ROTATE_ONLY = AugmentConfig(translation_max_m=0.0, zoom_sigma=0.0, warp_max_ratio=0.0, photometric=False)


def lane(xy: list[tuple[float, float]], track_id: int) -> Trajectory:
    xy_m = np.array(xy, np.float32)
    d = np.diff(xy_m, axis=0)
    heading = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * math.pi)
    return Trajectory(
        track_id=track_id, label="car", xy_m=xy_m, t_s=np.arange(len(xy_m), dtype=np.float32),
        heading_rad=np.append(heading, heading[-1]).astype(np.float32),
    )


def synthetic_sample(side: int = 128, seed: int = 0) -> Sample:
    """A crossroads seen around the ego: an eastbound lane at y = -2.1 m and a northbound one at x = 2.1 m."""
    rng = np.random.default_rng(seed)
    maps = np.tile(UNOBSERVED[:, None, None], (1, side, side)).astype(np.float32)
    count = np.zeros((side, side), np.uint8)
    c = side // 2
    count[c - 40 : c + 40, c - 40 : c + 40] = 3  # observed square, 16 m wide
    obs = count > 0
    maps[0][obs] = 0.2
    maps[0][c : c + 25, :][obs[c : c + 25, :]] = 0.9  # road rows south of the ego
    maps[0][:, c : c + 25][obs[:, c : c + 25]] = 0.9  # road columns east of the ego
    maps[1:5][:, obs] = rng.uniform(0, 1, size=(4, obs.sum()))
    maps[5:][:, obs] = np.array([0.9, 0.3, 0.02, 0.6])[:, None]  # the lidar's: flat ground, returns in every cell
    maps = to_unit_u8(maps)
    return Sample(
        robot_id="r1", seq=seed, stamp_ns=0, region="0_0", resolution_m=0.2, T_world_sample=np.eye(4),
        present=maps, full=maps.copy(), present_count=count, full_count=count.copy(),
        static_vehicles=np.zeros((side, side), np.uint8),
        trajectories=(
            lane([(-30.0, -2.1), (0.0, -2.1), (30.0, -2.1)], 1),
            lane([(2.1, -30.0), (2.1, 30.0)], -1),
        ),
    )


def test_unaugmented_labels_are_the_rasteriser_of_the_stored_polylines() -> None:
    sample = synthetic_sample()
    ex = LabelMaker(LABELS, AugmentConfig(), train=False).make(sample, np.random.default_rng(0))
    polylines = [t.xy_m.astype(np.float64) for t in sample.trajectories]
    assert np.array_equal(ex.slp_label, slp_label(polylines, GRID))
    w, mask = direction_target(polylines, GRID)
    assert np.array_equal(ex.dp_mask, mask) and np.allclose(ex.dp_target, w, atol=1e-6)
    stored = from_unit_u8(sample.present)
    stored[:, sample.present_count == 0] = UNOBSERVED[:, None]
    assert np.array_equal(ex.bev, stored)
    observed = sample.present_count > 0
    assert np.array_equal(ex.drivable, observed & (stored[0] > 0.5))
    # row of y = -2.1 m: 63.5 + 10.5 = 74; its cells point east, bins 35 | 0 (docs/method.md §4)
    assert ex.slp_label[74, 10] == 1 and ex.slp_label[70, 10] == 0
    assert ex.dp_target[:, 74, 10].argmax() in (35, 0)


def test_labels_rotate_with_the_map() -> None:
    sample = synthetic_sample()
    maker = LabelMaker(LABELS, ROTATE_ONLY, train=True)
    for seed in range(4):
        phi = maker.transform(sample, np.random.default_rng(seed)).rotation_rad
        ex = maker.make(sample, np.random.default_rng(seed))
        cells = ex.dp_mask & (ex.dp_target.max(axis=0) > 0.4)  # cells with one clear mode
        peaks = bin_centres(36)[ex.dp_target[:, cells].argmax(axis=0)]
        lanes = np.array([0.0, math.pi / 2]) + phi  # eastbound and northbound, rotated by phi
        off = np.abs(np.angle(np.exp(1j * (peaks[:, None] - lanes[None, :])))).min(axis=1)
        assert cells.sum() > 100 and off.max() <= 0.6 * 2 * math.pi / 36, (phi, off.max())
        assert ex.slp_label.sum() > 0 and ex.dp_mask.sum() > 0
        # the unobserved corners rotated in from outside the stored crop are unobserved
        assert not ex.drivable[~(road_evidence(ex.bev) > 0.5)].any()


def test_augmented_examples_are_consistent() -> None:
    sample = synthetic_sample(side=256)
    maker = LabelMaker(LABELS, AugmentConfig(), train=True)
    rng = np.random.default_rng(3)
    for _ in range(5):
        ex = maker.make(sample, rng)
        assert ex.bev.shape == (9, 128, 128) and ex.dp_target.shape == (36, 128, 128)
        assert ex.bev.min() >= 0 and ex.bev.max() <= 1
        sums = ex.dp_target.sum(axis=0)
        assert np.allclose(sums[ex.dp_mask], 1, atol=1e-5) and (sums[~ex.dp_mask] == 0).all()
        assert set(np.unique(ex.slp_label)) <= {0, 1}


def test_training_on_samples_lowers_the_loss() -> None:
    torch.manual_seed(0)
    cfg = LearnerConfig(labels=LABELS, augment=AugmentConfig(geometric=False, photometric=False), optim=FAST)
    samples = itertools.cycle([synthetic_sample(seed=0), synthetic_sample(seed=1)])
    maker = LabelMaker(cfg.labels, cfg.augment, train=True)
    batches = sample_batches(samples, maker, 2, np.random.default_rng(0))
    small = ModelArgs(encoder="1x8,1x8,1x16", decoder="1x8,1x8,1x8", features=8, grid_px=LABELS.size_px,
                      resolution_m=LABELS.resolution_m)
    stats = Learner(cfg, batches, model=DslpNet(small)).run(8)
    assert np.mean([s.loss for s in stats[-3:]]) < 0.95 * stats[0].loss


def test_the_supervised_twin_draws_its_labels_from_the_gt_lanes_and_full_obs_reads_the_full_crop() -> None:
    from dataclasses import replace

    from replay.schema import LanePolyline

    sample = synthetic_sample()
    gt = LanePolyline(lane_id="e0", xy_m=np.array([[-30.0, 4.1], [30.0, 4.1]], np.float32))
    full = sample.full.copy()
    full[0] = 255  # the future saw road everywhere
    sample = replace(sample, gt_lanes=(gt,), full=full, full_count=np.full_like(sample.full_count, 2))
    twin = LabelConfig(size_px=128, resolution_m=0.2, target="gt_lanes", input_crop="full")
    ex = LabelMaker(twin, AugmentConfig(), train=False).make(sample, np.random.default_rng(0))
    assert np.array_equal(ex.slp_label, slp_label([gt.xy_m.astype(np.float64)], GRID))
    assert np.all(ex.bev[0] == 1.0) and ex.drivable.all()
    plain = LabelMaker(LABELS, AugmentConfig(), train=False).make(sample, np.random.default_rng(0))
    assert not np.array_equal(plain.slp_label, ex.slp_label) and not plain.drivable.all()
