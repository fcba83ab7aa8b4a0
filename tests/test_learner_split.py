"""The learner's spatial split (learner/split.py) on a real store: places of one run's world frame, a guard band."""

import dataclasses

import numpy as np
import shapely

from agent.lanes.raster import T_world_grid
from learner.config import LearnerConfig
from learner.labels import LabelMaker
from learner.split import SpatialSplit, crop_reach_m, place_score, split_keys
from replay.config import ReplayConfig
from replay.schema import Sample
from replay.store import Encoded, ReplayReader, ReplayWriter
from tests.learner_support import sample_at

CFG = LearnerConfig()  # 100 m places, the 51.2 m training crop, default augmentation


def _store(tmp_path, samples) -> ReplayReader:
    writer = ReplayWriter(tmp_path / "replay", ReplayConfig())
    for i in range(0, len(samples), 64):
        writer.append([Encoded.of(s) for s in samples[i:i + 64]])
    writer.close()
    return ReplayReader(tmp_path / "replay")


def footprint(sample: Sample, maker: LabelMaker, rng: np.random.Generator) -> shapely.Polygon:
    """The world-frame square a crop of `sample` reads, under one draw of `maker` (its real transform)."""
    t = maker.transform(sample, rng)
    n = t.out_size_px
    corners = t.source_of(np.array([[-0.5, -0.5], [-0.5, n - 0.5], [n - 0.5, n - 0.5], [n - 0.5, -0.5]]))
    c = (t.src_size_px - 1) / 2
    xy = np.stack([(corners[:, 1] - c) * t.src_resolution_m, (c - corners[:, 0]) * t.src_resolution_m], axis=1)
    T = T_world_grid(sample.T_world_sample)
    return shapely.Polygon(xy @ T[:2, :2].T + T[:2, 3])


def test_no_held_out_crop_overlaps_a_training_crop_across_two_runs_of_one_robot(tmp_path) -> None:
    # two runs of robot a drive the same coordinates of their own frames, a sample every 4 m over 500 m
    assert [place_score(f"a/run0/{i}_0") < 0.2 for i in range(5)] == [True, True, False, False, False]
    assert [place_score(f"a/run100/{i}_0") < 0.2 for i in range(5)] == [False, False, True, False, False]
    samples = [sample_at("a", first + i, f"run{first}", 4.0 * i, 1.0, heading_rad=0.3 * i)
               for first in (0, 100) for i in range(125)]
    by_key = {(s.robot_id, s.seq): s for s in samples}
    reader = _store(tmp_path, samples)
    split = split_keys(reader, CFG)
    reader.close()
    assert sorted(split.train + split.held_out + split.guard) == sorted(by_key)
    assert all(split.counts().values())
    # cell 0_0 is held out in run 0's frame and trains in run 100's: the same key named two places before
    assert ("a", 0) in split.held_out and ("a", 100) in split.train
    train_maker = LabelMaker(CFG.labels, CFG.augment, train=True)
    eval_maker = LabelMaker(CFG.labels, CFG.augment, train=False)
    rng = np.random.default_rng(0)
    for run in ("run0", "run100"):
        mine = [k for k in by_key if by_key[k].region.startswith(run)]
        held = [footprint(by_key[k], eval_maker, rng) for k in split.held_out if k in mine]
        tree = shapely.STRtree(held)
        for key in (k for k in split.train if k in mine):
            s = by_key[key]
            for _ in range(8):  # augmented draws: rotation, zoom, shift, warp
                crop = footprint(s, train_maker, rng)
                assert not len(tree.query(crop, predicate="intersects")), f"training crop of {key} meets a held-out one"
                reach = shapely.Point(s.T_world_sample[:2, 3]).buffer(crop_reach_m(CFG.labels, CFG.augment) + 1e-6)
                assert reach.contains(crop)


class CountingReader:
    """A real reader that counts the samples it decodes."""

    def __init__(self, reader: ReplayReader) -> None:
        self.reader, self.loads = reader, 0

    def state(self):
        return self.reader.state()

    def region_keys(self, region: str):
        return self.reader.region_keys(region)

    def load(self, robot_id: str, seq: int) -> Sample:
        self.loads += 1
        return self.reader.load(robot_id, seq)


def test_a_daemon_split_decodes_each_sample_once(tmp_path) -> None:
    reader = _store(tmp_path, [sample_at("a", i, "run0", 4.0 * i) for i in range(60)])
    counting, split = CountingReader(reader), SpatialSplit(CFG)
    first = split.split(counting)
    assert split.split(counting) == first and counting.loads == 60  # the second split decodes nothing
    reader.close()


def test_a_robot_with_only_held_out_places_still_trains_on_one(tmp_path) -> None:
    assert place_score("a/run0/0_0") < 0.2
    reader = _store(tmp_path, [sample_at("a", seq, "run0", 10.0 * seq) for seq in range(3)])
    split = split_keys(reader, CFG)
    reader.close()
    assert (split.train, split.held_out, split.guard) == ([("a", 0), ("a", 1), ("a", 2)], [], [])


def test_an_empty_store_splits_into_nothing(tmp_path) -> None:
    reader = _store(tmp_path, [])
    assert split_keys(reader, CFG).counts() == {"train": 0, "held_out": 0, "guard": 0}
    reader.close()


def test_a_robot_with_two_places_validates_on_one_even_above_the_share(tmp_path) -> None:
    # b's two places score above the share; the one of lower score is held out, the other is beyond the guard band
    scores = {x: place_score(f"b/run0/{x // 100}_0") for x in (50, 350)}
    assert 0.2 < min(scores.values())
    held_x = min(scores, key=scores.get)
    reader = _store(tmp_path, [sample_at("b", i, "run0", x) for i, x in enumerate((50, 350, 50))])
    split = split_keys(reader, CFG)
    reader.close()
    assert split.held_out == ([("b", 0), ("b", 2)] if held_x == 50 else [("b", 1)])
    assert split.guard == [] and len(split.train) == 3 - len(split.held_out)


def test_legacy_region_keys_without_a_frame_are_one_frame_per_robot(tmp_path) -> None:
    samples = [dataclasses.replace(sample_at("a", i, "run0", 40.0 * i), region=f"{int(40 * i // 100)}_0")
               for i in range(10)]
    reader = _store(tmp_path, samples)
    split = split_keys(reader, CFG)
    reader.close()
    assert split.held_out and sorted(split.train + split.held_out + split.guard) == [("a", i) for i in range(10)]
