"""Eviction on synthetic streams through the real store: recent tier, uniform reservoir, protected regions."""

import numpy as np
from replay_support import make_sample
from scipy import stats

from replay.config import ReplayConfig
from replay.store import Encoded, ReplayReader, ReplayWriter
from replay.verify import verify


def stream(path, regions: list[str], seed: int = 0, **cfg) -> list[int]:
    """Append one sample per entry of `regions` (seq = position); return the stored seqs, oldest first."""
    writer = ReplayWriter(path, ReplayConfig(**cfg), rng=np.random.default_rng(seed))
    items = [Encoded.of(make_sample("r1", i, region=r, n=2)) for i, r in enumerate(regions)]
    writer.append(items)
    writer.close()
    reader = ReplayReader(path)
    seqs = [seq for _, seq in reversed(reader.newest_keys(len(reader)))]
    reader.close()
    return seqs


def test_the_reservoir_is_a_uniform_sample_of_history_and_the_newest_are_kept(tmp_path) -> None:
    n, capacity = 4000, 500
    pooled = []
    for seed in range(2):
        seqs = stream(tmp_path / str(seed), ["a"] * n, seed=seed, capacity_samples=capacity, recent_share=0.2,
                      region_floor_samples=0)
        assert len(seqs) == capacity
        assert seqs[-100:] == list(range(n - 100, n))  # the recent tier: the newest 20 %, all of them
        reservoir = np.array(seqs[:-100])
        assert reservoir.max() < n - 100
        assert stats.kstest(reservoir, stats.uniform(0, n - 100).cdf).pvalue > 0.01
        pooled.append(reservoir)
        assert verify(tmp_path / str(seed)) == []
    # quarters of history are equally represented within sampling noise (binomial sd ~ 12 of 200)
    counts = np.histogram(np.concatenate(pooled), bins=4, range=(0, n - 100))[0]
    assert np.all(np.abs(counts - 200) < 50), counts


def test_regions_are_never_emptied_while_others_have_many(tmp_path) -> None:
    regions = ["rare"] * 20 + ["mid"] * 100 + ["busy"] * 2880
    path = tmp_path / "protected"
    seqs = stream(path, regions, capacity_samples=300, region_floor_samples=32)
    kept = [regions[s] for s in seqs]
    assert len(kept) == 300
    assert kept.count("rare") == 20  # at or under the floor: untouched
    assert kept.count("mid") >= 32  # thinned down to the floor, never below
    assert verify(path) == []
    # the same stream without protection all but forgets them
    seqs = stream(tmp_path / "plain", regions, capacity_samples=300, region_floor_samples=0)
    kept = [regions[s] for s in seqs]
    assert kept.count("rare") + kept.count("mid") < 30


def test_when_every_region_is_at_its_floor_the_oldest_history_still_gives_way(tmp_path) -> None:
    regions = [f"g{i}" for i in range(400)]  # 400 regions of one sample, capacity 100
    seqs = stream(tmp_path, regions, capacity_samples=100, region_floor_samples=1)
    assert len(seqs) == 100 and seqs[-20:] == list(range(380, 400))
    assert verify(tmp_path) == []


def test_the_byte_capacity_binds_before_the_sample_capacity(tmp_path) -> None:
    size = len(Encoded.of(make_sample("r1", 0, n=2)).blob)
    seqs = stream(tmp_path, ["a"] * 300, capacity_samples=1000, capacity_gib=50.5 * size / 2**30)
    assert len(seqs) == 50 and seqs[-10:] == list(range(290, 300))
    reader = ReplayReader(tmp_path)
    state = reader.state()
    assert state.evicted == 250 and state.inserted == 300 and state.bytes <= 50.5 * size
    reader.close()
    assert verify(tmp_path) == []


def test_without_the_reservoir_the_store_is_fifo(tmp_path) -> None:
    # the continual-learning ablation: town A, then town B; FIFO forgets A entirely
    regions = ["a"] * 300 + ["b"] * 200
    seqs = stream(tmp_path / "fifo", regions, capacity_samples=150, reservoir=False)
    assert seqs == list(range(350, 500))
    assert verify(tmp_path / "fifo") == []
    kept = [regions[s] for s in stream(tmp_path / "reservoir", regions, capacity_samples=150)]
    assert kept.count("a") >= 32  # the default keeps town A's region at its floor
