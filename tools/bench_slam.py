"""Benchmark the SLAM front end on the synthetic town: stage timings, ATE, loop closures.

The DESIGN.md budget: odometry + pose graph + tracker + BEV update <= 50 ms median per 32-beam sweep.
Sweeps are cast before the clock starts; the loop-closure detector runs in its own process as in the
agent. Usage: python tools/bench_slam.py [--laps 1.4] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from agent.config import AgentSection  # noqa: E402
from agent.frontend import Frontend  # noqa: E402
from replay.codec import encode  # noqa: E402
from replay.schema import Detection  # noqa: E402
from tests.synthetic_town import block_loop, frames_along, make_town  # noqa: E402

SPEED_MPS = 8.0


class CountingSink:
    """Counts samples and keeps every 50th encoded (the replay client is not part of this benchmark)."""

    def __init__(self, out: Path) -> None:
        self.n = 0
        self._out = out

    def put(self, sample) -> None:
        if self.n % 50 == 0:
            (self._out / f"sample_{self.n:04d}.bin").write_bytes(encode(sample))
        self.n += 1


def scripted_cars(pose_at):
    """Two cars on the ego's loop, 15 m and 30 m ahead, as lidar-frame detections."""
    def detections(i: int, T_world_base: np.ndarray) -> tuple[Detection, ...]:
        out = []
        for lead_s in (15.0 / SPEED_MPS, 30.0 / SPEED_MPS):
            T_car = pose_at((i + 1) * 0.1 + lead_s)
            T_lidar_car = np.linalg.inv(T_world_base) @ T_car
            c = T_lidar_car[:3, 3] + [0, 0, 0.8 - 1.9]
            yaw = float(np.arctan2(T_lidar_car[1, 0], T_lidar_car[0, 0]))
            out.append(Detection(c, np.array([4.5, 1.9, 1.6]), yaw, "car", 0.9))
        return tuple(out)
    return detections


def main() -> None:
    """Run the benchmark and print a JSON summary."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--laps", type=float, default=1.4)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    town, pose_at = make_town(seed=11), block_loop(speed_mps=SPEED_MPS)
    n = int(pose_at.length_m * args.laps / SPEED_MPS / 0.1)
    t = time.perf_counter()
    frames = frames_along(town, pose_at, n, detections=scripted_cars(pose_at))
    print(f"cast {n} sweeps in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_slam_"))
    # the synthetic ground truth starts away from the origin: express it in the first pose's frame
    T0 = np.linalg.inv(frames[0].truth.T_world_base)
    frames = [f.__class__(f.seq, f.stamp_ns, f.sweep, f.detections, f.T_base_lidar,
                          f.truth.__class__(T0 @ f.truth.T_world_base, (), np.zeros((0, 3)))) for f in frames]
    out.mkdir(parents=True, exist_ok=True)
    fe = Frontend(AgentSection(), "bench", CountingSink(out), out)
    per_frame = []
    for f in frames:
        st = fe.step(f)
        per_frame.append(sum(st[k] for k in ("odometry", "pose_graph", "tracker", "bev")))
    summary = fe.finish(closure_timeout_s=120.0)
    ms = 1e3 * np.asarray(per_frame)
    summary["budget_ms_median"] = round(float(np.median(ms)), 2)
    summary["budget_ms_p90"] = round(float(np.percentile(ms, 90)), 2)
    summary["points_per_sweep"] = int(np.median([len(f.sweep.points) for f in frames]))
    summary["out"] = str(out)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
