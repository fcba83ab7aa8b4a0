"""Benchmark the SLAM front end on real simulated sweeps: per-stage median / p95 timings.

The docs/architecture.md budget: odometry + pose graph + tracker + BEV update <= 50 ms median per 32-beam sweep.
Frames come from SimSource in lockstep and are cached (codec-encoded) on the first run, so the clock
only ever sees the front end; the loop-closure detector runs in its own process as in the agent.
Usage: python tools/bench_slam.py [--world grid] [--seed 2] [--frames 200] [--repeats 3] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import json
import os
import pstats
import struct
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from agent.config import AgentSettings  # noqa: E402
from agent.mapping import STAGES, Mapping  # noqa: E402
from agent.sources.sim.config import default_cache_dir  # noqa: E402
from agent.sources.sim.source import SimSource  # noqa: E402
from agent.sources.sim.worlds import build_world  # noqa: E402
from core.config import load  # noqa: E402
from replay.codec import CODEC_VERSION, decode, encode  # noqa: E402
from replay.schema import SCHEMA_VERSION, Frame  # noqa: E402

BUDGET_STAGES = ("odometry", "pose_graph", "tracker", "bev")
SIM_SOURCE = Path(__file__).resolve().parents[1] / "agent" / "sources" / "sim"


class CountingSink:
    """Counts finalised samples and drops them (the benchmark measures the front end, not the replay)."""

    def __init__(self) -> None:
        self.count = 0

    def put(self, sample) -> None:
        """Count one sample."""
        self.count += 1


def frames_file(settings: AgentSettings, n: int, cache_dir: Path) -> Path:
    """The file holding the first n lockstep frames of the configured world, cast on first use."""
    sim = settings.agent.sim
    # the world's content key, the simulator's source and the codec versions name the file: a rebuilt
    # world, a changed simulator or a new schema casts anew
    world_key = build_world(sim.world, sim.seed, sim.netgen, default_cache_dir(sim.cache_dir)).key
    code = hashlib.sha256(b"".join(f.read_bytes() for f in sorted(SIM_SOURCE.glob("*.py")))).hexdigest()[:8]
    path = cache_dir / f"frames-{world_key}-{code}-s{SCHEMA_VERSION}c{CODEC_VERSION}-{sim.seed}-{n}.bin"
    if not path.is_file():
        cache_dir.mkdir(parents=True, exist_ok=True)
        source = SimSource(sim, default_cache_dir(sim.cache_dir))
        t = time.perf_counter()
        tmp = path.with_suffix(".part")
        with tmp.open("wb") as f:
            for i, frame in zip(range(n), source, strict=False):
                blob = encode(frame)
                f.write(struct.pack("<Q", len(blob)) + blob)
                if i % 500 == 499:
                    print(f"cast {i + 1}/{n} frames, {time.perf_counter() - t:.0f} s", file=sys.stderr)
        source.close()
        tmp.replace(path)
        print(f"cast {n} frames in {time.perf_counter() - t:.1f} s -> {path}", file=sys.stderr)
    return path


def iter_frames(path: Path) -> Iterator[Frame]:
    """Decode the frames of a cache file one at a time (a 5-minute drive is ~4 GB decoded)."""
    with path.open("rb") as f:
        while head := f.read(8):
            (size,) = struct.unpack("<Q", head)
            yield decode(f.read(size), expect=Frame)


def cached_frames(settings: AgentSettings, n: int, cache_dir: Path) -> list[Frame]:
    """The first n lockstep frames of the configured world, cast once and kept codec-encoded on disk."""
    return list(iter_frames(frames_file(settings, n, cache_dir)))


def run_once(settings: AgentSettings, frames: list[Frame], profile: cProfile.Profile | None) -> dict:
    """One pass of the front end over the frames; per-stage and budget timings in ms."""
    out = Path(tempfile.mkdtemp(prefix="bench_slam_"))
    fe = Mapping(settings.agent, "bench", CountingSink(), out)
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    budget, cpu = [], []
    for f in frames:
        if profile is not None:
            profile.enable()
        c0 = time.process_time()
        st = fe.step(f)
        cpu.append(1e3 * (time.process_time() - c0))
        if profile is not None:
            profile.disable()
        for s in STAGES:
            per_stage[s].append(1e3 * st[s])
        budget.append(1e3 * sum(st[s] for s in BUDGET_STAGES))
    summary = fe.finish(closure_timeout_s=60.0)
    stats = {s: {"median_ms": round(float(np.median(v)), 2), "p95_ms": round(float(np.percentile(v, 95)), 2)}
             for s, v in per_stage.items()}
    stats["budget"] = {"median_ms": round(float(np.median(budget)), 2),
                       "p95_ms": round(float(np.percentile(budget, 95)), 2)}
    # CPU time of the whole step (all stages, samples included): on a loaded machine wall time also
    # counts the waits for a core, CPU time does not
    stats["step_cpu"] = {"median_ms": round(float(np.median(cpu)), 2),
                         "p95_ms": round(float(np.percentile(cpu, 95)), 2)}
    stats["ate_rmse_m"] = summary.truth.ate_rmse_m if summary.truth is not None else None
    stats["samples_finalised"] = summary.samples
    return stats


def main() -> None:
    """Cast (or load) the frames, run the front end `--repeats` times, print JSON medians over runs."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="grid")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "dslp" / "bench")
    ap.add_argument("--profile", action="store_true", help="cProfile the front end, print the top 25")
    ap.add_argument("--json", type=Path, help="also write the report here")
    args = ap.parse_args()
    settings = load(AgentSettings, None, {"agent.sim.world": args.world, "agent.sim.seed": args.seed,
                                          "agent.sim.pace": "lockstep"})
    frames = cached_frames(settings, args.frames, args.cache)
    profile = cProfile.Profile() if args.profile else None
    runs = [run_once(settings, frames, profile) for _ in range(args.repeats)]
    report = {"load_avg_1m": round(os.getloadavg()[0], 2), "world": args.world, "seed": args.seed,
              "frames": len(frames), "repeats": args.repeats,
              "points_per_sweep": int(np.median([len(f.sweep.points) for f in frames])), "runs": runs}
    for key in (*STAGES, "budget", "step_cpu"):
        report[key] = {m: round(float(np.median([r[key][m] for r in runs])), 2) for m in ("median_ms", "p95_ms")}
    print(json.dumps(report, indent=2))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    if profile is not None:
        pstats.Stats(profile, stream=sys.stderr).sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()
