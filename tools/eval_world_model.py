"""Train the world model on CPU on (x_present, x_full) pairs, then score its completions on held-out pairs
(the acceptance scores: road IoU vs x_full road on observed / unobserved cells, diversity of the draws by
region, learner/world_model/diversity.py).

With --replay, pairs come from a run's replay store, split by region exactly as the learner splits
it (learner/dataset.py, `[learner] val_region_share`): the model trains on the training regions and
is scored on the held-out ones. Without it, from disjoint seeds of learner/world_model/synthetic.py.
Pairs are cut once, unaugmented on the --size-px grid (256 px at 0.2 m by default; slow, so --cache keeps
them), and each training batch turns them by a random multiple of 90 degrees. Scores come from
learner/world_model/evaluation.completion_scores. The curve goes to stdout and to --curve as JSON lines:

    OMP_WAIT_POLICY=PASSIVE python -m tools.eval_world_model --replay RUN/replay --cache PAIRS_DIR \
        --minutes 15 --weights WEIGHTS_DIR --curve curve.jsonl --png completions.png
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import torch

from agent.lanes.raster import Grid
from agent.models.world_model.net import (
    MAX_TRIES,
    WorldModelArgs,
    WorldModelNet,
    complete_batch,
    grid_mismatch,
    grid_scale,
)
from learner.config import AugmentConfig, LearnerConfig, WorldModelTrainConfig
from learner.split import split_keys
from learner.weights import WeightsDir
from learner.world_model.data import Pair, PairBatch, PairMaker
from learner.world_model.diversity import diversity_scores
from learner.world_model.evaluation import completion_scores, partial_road
from learner.world_model.synthetic import synthetic_sample
from learner.world_model.train import WorldModelLearner
from replay.store import ReplayReader

HELD_OUT_SEED = 10_000
FIELDS = PairBatch._fields


def replay_pairs(path: Path, grid: Grid, train_every: int, cache: Path | None) -> tuple[list[Pair], list[Pair]]:
    """(training pairs: every `train_every`-th training key, held-out pairs: every held-out key), cached."""
    files = [cache / f"{name}.npz" for name in ("train", "val")] if cache else []
    if files and all(f.exists() for f in files):
        loaded = [[np.load(f)[name] for name in FIELDS] for f in files]  # each field decompressed once
        return tuple([Pair(*(a[i] for a in arrays)) for i in range(len(arrays[0]))] for arrays in loaded)
    reader = ReplayReader(path)
    split = split_keys(reader, LearnerConfig())
    train, val = split.train, split.held_out
    maker = PairMaker(grid, AugmentConfig(), train=False, condition="present")
    rng = np.random.default_rng(0)
    out = [[maker.make(reader.load(*k), rng) for k in keys] for keys in (train[::train_every], val)]
    reader.close()
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
        for f, pairs in zip(files, out, strict=True):
            np.savez_compressed(f, **{name: np.stack([getattr(p, name) for p in pairs]) for name in FIELDS})
    return out[0], out[1]


def synthetic_pairs(grid: Grid, count: int, seed: int) -> list[Pair]:
    """`count` unaugmented synthetic pairs from one seed."""
    rng = np.random.default_rng(seed)
    maker = PairMaker(grid, AugmentConfig(), train=False, condition="present")
    return [maker.make(synthetic_sample(rng, grid, seq=i), np.random.default_rng(0)) for i in range(count)]


def turned_batches(pairs: list[Pair], batch_size: int, rng: np.random.Generator) -> Iterator[PairBatch]:
    """Endless batches of random pairs, each turned by a random multiple of 90 degrees (the grid's own symmetry)."""
    while True:
        chosen = [(pairs[i], int(rng.integers(4))) for i in rng.integers(len(pairs), size=batch_size)]
        yield PairBatch(*(torch.from_numpy(np.stack([np.rot90(getattr(p, f), k, axes=(-2, -1)).copy()
                                                     for p, k in chosen])) for f in FIELDS))


def picture(model: WorldModelNet, pairs: list[Pair], path: Path, draws: int = 3) -> None:
    """Rows of: partial road (+ trajectories in red), x_full road, then `draws` completed roads; white = road."""
    rows = []
    for i, pair in enumerate(pairs):
        rep = [torch.from_numpy(np.repeat(a[None], draws, axis=0)) for a in (pair.present, pair.observed, pair.traj)]
        x_hat, _, _ = complete_batch(model, *rep, tries=MAX_TRIES, generator=torch.Generator().manual_seed(i))
        known = np.where(pair.observed, pair.present[0] > 0.5, 0.5).astype(np.float32)
        full = np.where(pair.full_observed, pair.full[0] > 0.5, 0.5).astype(np.float32)
        tiles = [np.repeat(known[..., None], 3, axis=2), np.repeat(full[..., None], 3, axis=2)]
        tiles[0][pair.traj] = (0, 0, 1)  # BGR red
        tiles += [np.repeat(x[0][..., None], 3, axis=2) for x in x_hat.numpy()]
        rows.append(np.concatenate([np.pad(t, ((1, 1), (1, 1), (0, 0)), constant_values=0.3) for t in tiles], 1))
    cv2.imwrite(str(path), (np.concatenate(rows, 0) * 255).astype(np.uint8))


def train(pairs: list[Pair], cfg: WorldModelTrainConfig, args: argparse.Namespace, grid: Grid) -> WorldModelLearner:
    """Train until --steps or --minutes, printing and recording the curve."""
    torch.manual_seed(0)
    learner = WorldModelLearner(cfg, turned_batches(pairs, cfg.batch_size, np.random.default_rng(1)),
                                model=WorldModelNet(WorldModelArgs(scale=grid_scale(grid.resolution_m))))
    curve = args.curve.open("w") if args.curve else None
    t0 = time.perf_counter()
    for i in itertools.count():
        s = learner.step()
        elapsed = time.perf_counter() - t0
        done = i + 1 >= args.steps or elapsed > 60 * args.minutes
        if i % 25 == 0 or done:
            print(f"step {s.step:5d}  loss {s.loss:.4f}  distortion {s.distortion:.4f}  KL prior {s.kl_prior:.5f}  "
                  f"KL match {s.kl_match:.5f}  road NLL {s.road_nll:.4f}  |g| {s.grad_norm:6.1f}  {elapsed:6.0f} s",
                  flush=True)
            if curve:
                curve.write(json.dumps({"step": s.step, "loss": s.loss, "distortion": s.distortion,
                                        "kl_prior": s.kl_prior, "kl_match": s.kl_match, "road_nll": s.road_nll,
                                        "s": round(elapsed, 1)}) + "\n")
                curve.flush()
        if done:
            return learner


def print_diversity(model: WorldModelNet, held_out: list[Pair], args: argparse.Namespace, grid: Grid) -> None:
    """The region table of learner/world_model/diversity.py."""
    div = diversity_scores(model, held_out, resolution_m=grid.resolution_m, draws=args.draws, tries=args.tries,
                           near_m=args.near_m)
    print(f"diversity of the completions by region ({args.draws} draws; near = within {args.near_m:g} m of the known "
          "road):\n  region            pairs  share  disagreement x_hat  Var_z P(road|z)  E_z p(1-p)")
    for name, r in div.items():
        print(f"  {name:16s} {r.pairs:6d}  {r.share:5.3f}  {r.disagreement:18.4f}  {r.between_z:15.4f}  "
              f"{r.within_z:10.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replay", type=Path, help="a run's replay store (else synthetic pairs)")
    parser.add_argument("--cache", type=Path, help="directory keeping the cut pairs (train.npz, val.npz)")
    parser.add_argument("--size-px", type=int, default=256, help="crop side of the pairs (the fast profile: 128)")
    parser.add_argument("--resolution-m", type=float, default=0.2, help="m/px of the pairs (the fast profile: 0.4); "
                        "the model works on 1.6 m cells")
    parser.add_argument("--train-every", type=int, default=4, help="use every k-th training sample")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--minutes", type=float, default=15.0, help="stop training after this wall time")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--beta2", type=float, default=0.9, help="AdamW beta2 ([learner.world_model] betas)")
    parser.add_argument("--kl-warmup", type=int, default=WorldModelTrainConfig().kl_warmup_steps,
                        help="steps over which the KLs' pull on q_theta ramps up")
    parser.add_argument("--free-nats", type=float, default=WorldModelTrainConfig().free_nats_per_latent,
                        help="free bits: nats per latent dimension of a layer below which it stops pulling on q_theta")
    parser.add_argument("--road-weight", type=float, default=WorldModelTrainConfig().road_weight,
                        help="weight of the road channel's own NLL in the objective (0 = L_WM)")
    parser.add_argument("--ema-decay", type=float, default=0.99)
    parser.add_argument("--eval-samples", type=int, default=64)
    parser.add_argument("--draws", type=int, default=8)
    parser.add_argument("--tries", type=int, default=MAX_TRIES)
    parser.add_argument("--near-m", type=float, default=8.0, help="diversity: 'near' is within this of the known road")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--weights", type=Path, help="save the EMA weights into this weights directory")
    parser.add_argument("--load", type=Path, help="score these world-model weights (wm-vNNNNNN.json) instead")
    parser.add_argument("--curve", type=Path, help="write the training curve here (JSON lines)")
    parser.add_argument("--png", type=Path, help="write a picture of held-out completions here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    grid = Grid(size_px=args.size_px, resolution_m=args.resolution_m)
    if args.replay:
        train_pairs, held_out = replay_pairs(args.replay, grid, args.train_every, args.cache)
    else:
        train_pairs, held_out = synthetic_pairs(grid, 256, 0), synthetic_pairs(grid, args.eval_samples, HELD_OUT_SEED)
    held_out = held_out[:: max(1, len(held_out) // args.eval_samples)][: args.eval_samples]
    print(f"{len(train_pairs)} training pairs, {len(held_out)} held-out pairs", flush=True)
    if args.load:
        model = WeightsDir(args.load.parent, kind="world_model").load(int(args.load.stem.split("v")[-1]))[0]
        if problem := grid_mismatch(model.args, grid.size_px, grid.resolution_m):
            raise SystemExit(f"--load {args.load}: {problem}")
    else:
        cfg = WorldModelTrainConfig(batch_size=args.batch, lr=args.lr, ema_decay=args.ema_decay,
                                    betas=(0.9, args.beta2), kl_warmup_steps=args.kl_warmup,
                                    free_nats_per_latent=args.free_nats, road_weight=args.road_weight)
        learner = train(train_pairs, cfg, args, grid)
        model = learner.inference_model
        if args.weights:
            m = WeightsDir(args.weights, kind="world_model").save(model, parent=None, step=learner.global_step)
            print(f"saved world-model weights v{m.version} in {args.weights}")
    scores = completion_scores(model, held_out, draws=args.draws, tries=args.tries)
    print(f"\nheld-out pairs: {scores.pairs}, {args.draws} completions each, up to {args.tries} tries")
    print("road IoU vs x_full road      observed cells   unobserved cells")
    print(f"  partial observation         {scores.iou_observed_partial:13.3f}   {scores.iou_unobserved_partial:16.3f}")
    print(f"  completion x_hat            {scores.iou_observed_completed:13.3f}   "
          f"{scores.iou_unobserved_completed:16.3f}")
    print(f"  raw sample (no composite)   {scores.iou_observed_sample:13.3f}")
    print(f"diversity of the raw draws: pairwise road disagreement observed {scores.diversity_observed:.3f}, "
          f"unobserved {scores.diversity_unobserved:.3f}; per-cell road std observed {scores.std_observed:.3f}, "
          f"unobserved {scores.std_unobserved:.3f}")
    print_diversity(model, held_out, args, grid)
    print(f"trajectory coverage {scores.coverage:.3f}, accepted within the tries {scores.accepted:.3f}")
    print(f"(partial road covers {np.mean([partial_road(p).mean() for p in held_out]):.3f} of the frame on average)")
    if args.png:
        picture(model, held_out[:6], args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
