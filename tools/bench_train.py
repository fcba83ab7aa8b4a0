"""Benchmark training on CPU: samples per CPU second of the loader (labels + augmentation) and of Learner.step.

Synthetic samples (a 512 px canvas at 0.2 m/px with a few random trajectories) go through the same
LabelMaker the learner uses (augmentation on), then through Learner.step, for the paper's grid
(256 px, 0.2 m/px) and the fast profile (128 px, 0.4 m/px). The trainer as configured (channels_last,
`[learner] keep_heap`) runs beside the variants it replaced: the heap handed back to the OS after every
step, and the net in NCHW as well. The variants with the heap handed back run first, since a
process cannot take keep_heap back; the loader runs with the default heap, as in the learner's loader
workers. Times are CPU seconds of this process (one torch thread), so a busy shared machine changes them
less than wall time; still quote medians and the load average:

    OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1 python -m tools.bench_train --batch 16 --steps 3
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from core.malloc import keep_large_blocks
from learner.augment import UNOBSERVED
from learner.config import LabelConfig, LearnerConfig
from learner.labels import LabelMaker
from learner.train import Batch, Learner, collate, fresh_model
from replay.schema import Sample, Trajectory, to_unit_u8

PROFILES = {"paper": (256, 0.2), "fast": (128, 0.4)}


def synthetic_sample(rng: np.random.Generator, side: int = 512, tracks: int = 8) -> Sample:
    """A stored-canvas sample: observed disc of road-ish cells and `tracks` random curved trajectories."""
    maps = np.tile(UNOBSERVED[:, None, None], (1, side, side)).astype(np.float32)
    rr, cc = np.mgrid[:side, :side]
    observed = np.hypot(rr - side / 2, cc - side / 2) < side * 0.35
    maps[:5, observed] = rng.uniform(0, 1, size=(5, observed.sum()))
    # the lidar's layers from their own generator, so a sample draws from `rng` as with the camera's alone
    maps[5:, observed] = np.random.default_rng(side).uniform(0, 1, size=(len(maps) - 5, observed.sum()))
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


def cpu_s(fn) -> float:
    """CPU seconds of this process spent in `fn()`."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def step_cpu_s(cfg: LearnerConfig, batch: Batch, steps: int, channels_last: bool) -> float:
    """Median CPU seconds of one Learner.step on `batch` (after one warm-up step)."""
    learner = Learner(cfg, itertools.repeat(batch), model=fresh_model(cfg))
    if not channels_last:  # the layout the trainer used before (NCHW), for comparison
        learner.model.to(memory_format=torch.contiguous_format)
        learner.model.forward = _nchw(learner.model.forward)
    learner.step()
    return float(np.median([cpu_s(learner.step) for _ in range(steps)]))


# (report key, label, channels_last, keep_heap): the ones that hand the heap back first
VARIANTS = (("nchw", "NCHW, heap handed back", False, False),
            ("heap_returned", "channels_last, heap handed back", True, False),
            ("channels_last", "channels_last, heap kept (the trainer)", True, True))


def _nchw(forward):
    return lambda x: forward(x.contiguous())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=3, help="timed training steps per variant (after one warm-up)")
    parser.add_argument("--loader-samples", type=int, default=20)
    parser.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=list(PROFILES))
    parser.add_argument("--json", type=Path, help="also write samples per CPU-second per profile here")
    args = parser.parse_args()
    report: dict = {"batch": args.batch, "profiles": {}}
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    samples = [synthetic_sample(rng) for _ in range(4)]
    print(f"load average {os.getloadavg()[0]:.1f}; CPU seconds of one process, one torch thread")
    loaded: dict[str, tuple[float, Batch]] = {}
    for keep_heap in (False, True):
        if keep_heap:  # the trainer's process only: its loader workers keep the default heap (faster for them)
            keep_large_blocks()
        for name in args.profiles:
            side, res = PROFILES[name]
            cfg = LearnerConfig(labels=LabelConfig(size_px=side, resolution_m=res), keep_heap=keep_heap)
            entry = report["profiles"].setdefault(name, {"side": side, "resolution_m": res})
            if name not in loaded:
                maker = LabelMaker(cfg.labels, cfg.augment, train=True)
                loads = [cpu_s(lambda s=s, m=maker: m.make(s, rng))
                         for s in itertools.islice(itertools.cycle(samples), args.loader_samples)]
                batch = collate([maker.make(s, rng) for s in itertools.islice(itertools.cycle(samples), args.batch)])
                loaded[name] = float(np.median(loads)), batch
                print(f"{name} {side}^2 at {res} m/px: loader {1e3 * loaded[name][0]:.1f} ms/sample "
                      f"({1 / loaded[name][0]:.1f} samples/cpu-s)")
                entry["loader_ms"] = round(1e3 * loaded[name][0], 2)
            load_s, batch = loaded[name]
            for key, label, channels_last, keep in VARIANTS:
                if keep != keep_heap:
                    continue
                step = step_cpu_s(cfg, batch, args.steps, channels_last)
                both = args.batch / (step + args.batch * load_s)
                print(f"  {name}, step, batch {args.batch}, {label:39s}: {step:.2f} cpu-s, {args.batch / step:.2f} "
                      f"samples/cpu-s; with the loader in the same process {both:.2f} samples/cpu-s")
                entry[key] = round(both, 2)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
