"""Benchmark world-model inference on CPU, 256 x 256 (budget: <= 100 ms per sample on 2 cores).

One try = the reduction to the model grid and the q_phi encoder once, one top-down pass, the mixture
head, one draw, the upsampling and the composite with the observation; each further rejection try
repeats all but the reduction and the encoder. Prints parameters (all, and the inference path), GMAC
(convolutions only) and median / p95 wall-clock ms per thread count, and the load average. Run with
OMP_WAIT_POLICY=PASSIVE on a shared machine (docs/libraries.md §7):

    OMP_WAIT_POLICY=PASSIVE python -m tools.bench_world_model --threads 1 2 --runs 20
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agent.live.completion import load_world_model
from agent.models.world_model.net import (
    WorldModelArgs,
    WorldModelNet,
    complete_batch,
    composite,
    condition,
    count_parameters,
)


def conv_macs(model: nn.Module, run: Callable[[], object]) -> int:
    """Multiply-accumulates of every Conv2d that `run` calls."""
    total = [0]

    def hook(mod: nn.Conv2d, _inp: object, out: torch.Tensor) -> None:
        total[0] += out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    return total[0]


def time_ms(fn: Callable[[], object], runs: int, warmup: int) -> np.ndarray:
    """Wall-clock ms of `runs` calls after `warmup` untimed ones."""
    times = []
    for i in range(warmup + runs):
        t0 = time.perf_counter()
        fn()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--side", type=int, default=256, help="grid side in px (a multiple of 64)")
    parser.add_argument("--weights", type=Path, help="time these world-model weights (wm-vNNNNNN.json) instead")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch intra-op thread counts")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--json", type=Path, help="also write one try's median / p95 per thread count here")
    args = parser.parse_args()
    torch.manual_seed(0)
    report: dict = {"side": args.side, "threads": {}}
    net = load_world_model(args.weights)[0].eval() if args.weights else WorldModelNet(WorldModelArgs()).eval()
    n = args.side
    bev = torch.rand(1, net.args.map_channels, n, n)
    observed = torch.zeros(1, n, n, dtype=torch.bool)
    observed[:, n // 2 :] = True
    traj = torch.zeros(1, n, n, dtype=torch.bool)
    traj[:, n // 2 :, n // 2] = True
    x_cond = condition(bev, observed, traj, net.args.scale)
    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        acts = net.encode(x_cond)
        enc = conv_macs(net, lambda: net.encode(x_cond))
        dec = conv_macs(net, lambda: net.sample(acts, gen))
    print(f"world model {n}x{n}: {count_parameters(net):,} parameters, {count_parameters(net, True):,} on the "
          f"inference path; {enc / 1e9:.3f} GMAC encoder + {dec / 1e9:.3f} GMAC per top-down try "
          f"= {(enc + dec) / 1e9:.3f} GMAC for one try")
    for threads in args.threads:
        torch.set_num_threads(threads)
        with torch.inference_mode():
            one_try = time_ms(lambda: complete_batch(net, bev, observed, traj, tries=1, generator=gen),
                              args.runs, args.warmup)
            encoder = time_ms(lambda: net.encode(condition(bev, observed, traj, net.args.scale)), args.runs,
                              args.warmup)
            per_try = time_ms(lambda: composite(net.sample(acts, gen), bev, observed, traj), args.runs, args.warmup)
        for name, ms in (("one try (encode + top-down + draw)", one_try), ("encoder alone", encoder),
                         ("each further try (top-down + draw)", per_try)):
            p50, p95 = np.median(ms), np.percentile(ms, 95)
            print(f"{threads} thread(s)  {name:36s} median {p50:7.1f} ms   p95 {p95:7.1f} ms")
        report["threads"][str(threads)] = {"median_ms": round(float(np.median(one_try)), 2),
                                           "p95_ms": round(float(np.percentile(one_try, 95)), 2),
                                           "further_try_median_ms": round(float(np.median(per_try)), 2)}
    print("load average (1, 5, 15 min): {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
