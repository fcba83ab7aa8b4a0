"""Benchmark training on CPU: Learner.step samples/s, and the label/augmentation loader samples/s alone.

Synthetic samples (a 512 px canvas at 0.2 m/px with a few random trajectories) go through the same
LabelMaker the learner uses (augmentation on), then through Learner.step at the configured grid:

    OMP_WAIT_POLICY=PASSIVE python -m tools.bench_train --threads 2 --batch 16 --steps 5
"""

from __future__ import annotations

import argparse
import itertools
import math
import time

import numpy as np
import torch

from learner.augment import UNOBSERVED
from learner.config import LearnerConfig
from learner.labels import LabelMaker
from learner.train import Learner, collate
from replay.schema import Sample, Trajectory, to_unit_u8


def synthetic_sample(rng: np.random.Generator, side: int = 512, tracks: int = 8) -> Sample:
    """A stored-canvas sample: observed disc of road-ish cells and `tracks` random curved trajectories."""
    maps = np.tile(UNOBSERVED[:, None, None], (1, side, side)).astype(np.float32)
    rr, cc = np.mgrid[:side, :side]
    observed = np.hypot(rr - side / 2, cc - side / 2) < side * 0.35
    maps[:, observed] = rng.uniform(0, 1, size=(5, observed.sum()))
    maps = to_unit_u8(maps)
    count = (observed * rng.integers(1, 20, size=(side, side))).astype(np.uint8)
    trajectories = []
    for i in range(tracks):
        start, heading = rng.uniform(-40, 40, size=2), rng.uniform(0, 2 * math.pi)
        turn = np.cumsum(rng.normal(0, 0.02, size=60)) + heading
        xy = start + np.cumsum(np.stack([np.cos(turn), np.sin(turn)], axis=1), axis=0)
        trajectories.append(Trajectory(
            track_id=i, label="car", xy_m=xy.astype(np.float32), t_s=np.arange(60, dtype=np.float32),
            heading_rad=np.mod(turn, 2 * math.pi).astype(np.float32),
        ))
    return Sample(
        robot_id="bench", seq=0, stamp_ns=0, region="0_0", resolution_m=0.2, T_world_sample=np.eye(4),
        present=maps, full=maps, present_count=count, full_count=count,
        static_vehicles=np.zeros((side, side), np.uint8), trajectories=tuple(trajectories),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=5, help="timed training steps (after one warm-up)")
    parser.add_argument("--loader-samples", type=int, default=40)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = LearnerConfig()
    rng = np.random.default_rng(0)
    samples = [synthetic_sample(rng) for _ in range(4)]
    maker = LabelMaker(cfg.labels, cfg.augment, train=True)

    times = []
    for s in itertools.islice(itertools.cycle(samples), args.loader_samples):
        t0 = time.perf_counter()
        maker.make(s, rng)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    side = cfg.labels.size_px
    print(f"loader (labels + augmentation, 512 canvas -> {side}^2): median {np.median(ms):.1f} ms, "
          f"{1e3 / np.median(ms):.1f} samples/s on one core")

    batch = collate([maker.make(s, rng) for s in itertools.islice(itertools.cycle(samples), args.batch)])
    learner = Learner(cfg, itertools.repeat(batch))
    learner.step()  # warm-up
    step_s = np.array([learner.step().seconds for _ in range(args.steps)])
    print(f"train step, batch {args.batch} at {cfg.labels.size_px}^2, {args.threads} thread(s): "
          f"median {np.median(step_s):.2f} s, {args.batch / np.median(step_s):.2f} samples/s")


if __name__ == "__main__":
    main()
