"""Benchmark the DSLP forward pass, 1x5x256x256 on CPU (docs/architecture.md budget: <= 40 ms median).

Compares eager float32 NCHW (autograd on), inference_mode NCHW, and inference_mode + channels_last
(model and input). Run with OMP_WAIT_POLICY=PASSIVE on a shared machine (docs/libraries.md §7):

    OMP_WAIT_POLICY=PASSIVE python -m tools.bench_model --threads 2 --runs 30
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import numpy as np
import torch

from agent.models.dslp import DslpNet, ModelArgs


def time_forward(net: DslpNet, x: torch.Tensor, runs: int, warmup: int, inference: bool) -> np.ndarray:
    """Wall-clock ms of `runs` forward passes after `warmup` untimed ones."""
    ctx = torch.inference_mode if inference else contextlib.nullcontext
    times = []
    with ctx():
        for i in range(warmup + runs):
            t0 = time.perf_counter()
            net(x)
            if i >= warmup:
                times.append((time.perf_counter() - t0) * 1e3)
    return np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--side", type=int, default=256, help="grid side in px (multiple of 128)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--json", type=Path, help="also write median / p95 per variant here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = DslpNet(ModelArgs()).eval()
    x = torch.randn(1, net.args.in_channels, args.side, args.side).clamp(-1, 1)
    variants = {
        "eager fp32 NCHW, autograd on": (net, x, False),
        "inference_mode, NCHW": (net, x, True),
    }
    net_cl = DslpNet(ModelArgs()).eval().to(memory_format=torch.channels_last)
    net_cl.load_state_dict(net.state_dict())
    variants["inference_mode, channels_last"] = (net_cl, x.to(memory_format=torch.channels_last), True)
    with torch.inference_mode():
        ref, out = net(x), net_cl(variants["inference_mode, channels_last"][1])
    diff = max((ref.slp - out.slp).abs().max().item(), (ref.dp - out.dp).abs().max().item())
    print(f"DSLP forward 1x5x{args.side}x{args.side}, {args.threads} thread(s), {args.runs} runs")
    print(f"max |NCHW - channels_last| over both heads: {diff:.2e}")
    report = {"side": args.side, "threads": args.threads, "variants": {},
              "agent_variant": "inference_mode, channels_last",  # what agent/live/inference.py `predict` runs
              "reference_variant": "eager fp32 NCHW, autograd on"}
    for name, (model, inp, inference) in variants.items():
        ms = time_forward(model, inp, args.runs, args.warmup, inference)
        print(f"{name:32s} median {np.median(ms):7.1f} ms   p95 {np.percentile(ms, 95):7.1f} ms")
        report["variants"][name] = {"median_ms": round(float(np.median(ms)), 2),
                                    "p95_ms": round(float(np.percentile(ms, 95)), 2)}
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
