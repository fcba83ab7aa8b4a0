"""The learner's spatial split (learner/dataset.py split_keys) on a real store: by place, one robot's region."""

from learner.dataset import region_score, split_keys
from replay.config import ReplayConfig
from replay.store import Encoded, ReplayReader, ReplayWriter
from tests.replay_support import make_sample


def _store(tmp_path, samples) -> ReplayReader:
    writer = ReplayWriter(tmp_path / "replay", ReplayConfig())
    writer.append([Encoded.of(s) for s in samples])
    writer.close()
    return ReplayReader(tmp_path / "replay")


def test_the_same_cell_of_two_robots_is_two_places(tmp_path) -> None:
    # each run's world frame is its robot's first pose (DESIGN.md), so cell names are per robot
    assert region_score("a/0_0") < 0.2 < region_score("a/1_0")
    assert region_score("b/1_0") < 0.2 < region_score("b/0_0")
    samples = [make_sample(robot, seq, region=cell)
               for seq, (robot, cell) in enumerate([("a", "0_0"), ("a", "1_0"), ("b", "0_0"), ("b", "1_0")] * 2)]
    reader = _store(tmp_path, samples)
    train, val = split_keys(reader, 0.2)
    reader.close()
    assert sorted(val) == [("a", 0), ("a", 4), ("b", 3), ("b", 7)]
    assert sorted(train) == [("a", 1), ("a", 5), ("b", 2), ("b", 6)]


def test_a_robot_with_only_held_out_places_still_trains_on_one(tmp_path) -> None:
    samples = [make_sample("a", seq, region="0_0") for seq in range(3)]  # a/0_0 scores under the share
    reader = _store(tmp_path, samples)
    train, val = split_keys(reader, 0.2)
    reader.close()
    assert (sorted(train), val) == ([("a", 0), ("a", 1), ("a", 2)], [])


def test_an_empty_store_splits_into_nothing(tmp_path) -> None:
    reader = _store(tmp_path, [])
    assert split_keys(reader, 0.2) == ([], [])
    reader.close()


def test_a_robot_with_two_places_validates_on_one_even_above_the_share(tmp_path) -> None:
    assert 0.2 < region_score("a/0_1") < region_score("a/1_0")
    samples = [make_sample("a", seq, region=cell) for seq, cell in enumerate(["0_1", "1_0", "0_1"])]
    reader = _store(tmp_path, samples)
    train, val = split_keys(reader, 0.2)
    reader.close()
    assert (sorted(train), sorted(val)) == ([("a", 1)], [("a", 0), ("a", 2)])
