"""Train the world model briefly on synthetic (x_present, x_full) pairs on CPU, then score its completions
on held-out synthetic samples (issue 8 acceptance: road IoU vs x_full on observed / unobserved cells, diversity).

Training and held-out samples come from disjoint seeds of `learner/world_model_synthetic.py`; the
scores come from `learner/world_model_eval.completion_scores`, which takes any pairs, so the same
measurement runs on replay samples once the agent produces them:

    OMP_WAIT_POLICY=PASSIVE python -m tools.eval_world_model --steps 600 --png /tmp/wm.png
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import torch

from agent.lanes.raster import Grid
from agent.world_model import WorldModelArgs, WorldModelNet, complete_batch
from learner.config import AugmentConfig, WorldModelTrainConfig
from learner.weights import WeightsDir
from learner.world_model_data import Pair, PairMaker, pair_batches
from learner.world_model_eval import completion_scores, partial_road
from learner.world_model_synthetic import synthetic_sample
from learner.world_model_train import WorldModelLearner

HELD_OUT_SEED = 10_000


def stream(seed: int, grid: Grid) -> Iterator:
    """Endless synthetic samples from one seed."""
    rng = np.random.default_rng(seed)
    for i in itertools.count():
        yield synthetic_sample(rng, grid, seq=i)


def picture(model: WorldModelNet, pairs: list[Pair], path: Path, draws: int = 3) -> None:
    """Rows of: partial road (+ trajectories in red), x_full road, then `draws` completed roads; white = road."""
    rows = []
    for i, pair in enumerate(pairs):
        rep = [torch.from_numpy(np.repeat(a[None], draws, axis=0)) for a in (pair.present, pair.observed, pair.traj)]
        x_hat, _, _ = complete_batch(model, *rep, tries=10, generator=torch.Generator().manual_seed(i))
        known = np.where(pair.observed, pair.present[0], 0.5)
        tiles = [np.repeat(known[..., None], 3, axis=2), np.repeat(pair.full[0][..., None], 3, axis=2)]
        tiles[0][pair.traj] = (0, 0, 1)  # BGR red
        tiles += [np.repeat(x[0][..., None], 3, axis=2) for x in x_hat.numpy()]
        rows.append(np.concatenate([np.pad(t, ((1, 1), (1, 1), (0, 0)), constant_values=0.3) for t in tiles], 1))
    img = (np.concatenate(rows, 0) * 255).astype(np.uint8)
    cv2.imwrite(str(path), cv2.resize(img, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--size-px", type=int, default=64, help="grid side (a multiple of 64)")
    parser.add_argument("--resolution-m", type=float, default=0.8, help="m/px; 64 x 0.8 = the 51.2 m frame")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--ema-decay", type=float, default=0.99)
    parser.add_argument("--augment", action="store_true", help="geometric augmentation of the training pairs")
    parser.add_argument("--eval-samples", type=int, default=32)
    parser.add_argument("--draws", type=int, default=4)
    parser.add_argument("--tries", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--weights", type=Path, help="save the EMA weights into this weights directory")
    parser.add_argument("--png", type=Path, help="write a picture of held-out completions here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    grid = Grid(size_px=args.size_px, resolution_m=args.resolution_m)
    cfg = WorldModelTrainConfig(batch_size=args.batch, lr=args.lr, ema_decay=args.ema_decay)
    train_maker = PairMaker(grid, AugmentConfig(geometric=args.augment), train=True, condition="present")
    batches = pair_batches(stream(0, grid), train_maker, cfg.batch_size, np.random.default_rng(1))
    torch.manual_seed(0)
    learner = WorldModelLearner(cfg, batches, model=WorldModelNet(WorldModelArgs()))
    t0 = time.perf_counter()
    for i in range(args.steps):
        s = learner.step()
        if i % 50 == 0 or i == args.steps - 1:
            print(f"step {s.step:5d}  loss {s.loss:.4f}  distortion {s.distortion:.4f}  KL prior {s.kl_prior:.5f}  "
                  f"KL match {s.kl_match:.5f}  |g| {s.grad_norm:6.1f}  {time.perf_counter() - t0:6.0f} s", flush=True)
    model = learner.inference_model
    if args.weights:
        m = WeightsDir(args.weights, kind="world_model").save(model, parent=None, step=learner.global_step)
        print(f"saved world-model weights v{m.version} in {args.weights}")
    eval_maker = PairMaker(grid, AugmentConfig(), train=False, condition="present")
    held_out = [eval_maker.make(s, np.random.default_rng(0))
                for s in itertools.islice(stream(HELD_OUT_SEED, grid), args.eval_samples)]
    scores = completion_scores(model, held_out, draws=args.draws, tries=args.tries)
    print(f"\nheld-out synthetic samples: {scores.pairs}, {args.draws} completions each, up to {args.tries} tries")
    print("road IoU vs x_full road      observed cells   unobserved cells")
    print(f"  partial observation         {scores.iou_observed_partial:13.3f}   {scores.iou_unobserved_partial:16.3f}")
    print(f"  completion x_hat            {scores.iou_observed_completed:13.3f}   "
          f"{scores.iou_unobserved_completed:16.3f}")
    print(f"diversity (pairwise road disagreement): observed {scores.diversity_observed:.3f}, "
          f"unobserved {scores.diversity_unobserved:.3f}")
    print(f"trajectory coverage {scores.coverage:.3f}, accepted within the tries {scores.accepted:.3f}")
    road_share = np.mean([partial_road(p).mean() for p in held_out])
    print(f"(partial road covers {road_share:.3f} of the frame on average)")
    if args.png:
        picture(model, held_out[:6], args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
