"""Benchmark of the zenoh source: latency from a robot's `put` to the `Frame` the agent gets, and frames/s.

    OMP_NUM_THREADS=1 python tools/bench_zenoh_source.py [--frames 200] [--points 32768] [--repeats 3]

A publisher session and a `ZenohSource` (two sessions, one process, loopback TCP on a free port)
exchange synthetic sweeps of `--points` points (the sim's 32-beam lidar gives ~30,000) with one
detection set each, one frame in flight at a time (lockstep, like tools/publish_sim.py). Prints the
median and p95 latency (encode, transport, decode, checks, pairing) and the message size; the median
of `--repeats` runs is the number to quote.
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time

import numpy as np

from agent.sources.zenoh import ZenohSource, ZenohSourceConfig
from core.bus import open_session
from core.config import BusConfig
from replay.codec import encode
from replay.schema import SENSORS_ALIVE, SENSORS_DETECTIONS, SENSORS_LIDAR, Detection, Detections, Sweep, key


def synthetic_sweep(stamp_ns: int, n: int) -> Sweep:
    """A sweep with the sim's arrays and dtypes."""
    rng = np.random.default_rng(0)
    return Sweep(stamp_ns, rng.normal(0, 20, (n, 3)), np.linspace(0, 0.1, n), np.full(n, 0.4, np.float32),
                 (np.arange(n) % 32).astype(np.uint8), np.zeros((n, 3), np.uint8), np.full(n, 0.5, np.float32))


def free_hub() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def run_once(frames: int, points: int) -> tuple[np.ndarray, int]:
    """Latencies (s) of `frames` frames, one in flight at a time, and the sweep's message size (bytes)."""
    bus = BusConfig(hub_endpoint=free_hub())
    source = ZenohSource(ZenohSourceConfig(), "bench", bus, threading.Event())
    robot = open_session(bus)
    token = robot.liveliness().declare_token(key(SENSORS_ALIVE, robot="bench"))
    det = Detection(np.array([5.0, 1.0, 0.8]), np.array([4.5, 1.8, 1.5]), 0.3, "car", 0.9)
    it = iter(source)
    latencies, size = [], 0
    time.sleep(1.0)  # let the two sessions link
    for k in range(frames):
        stamp_ns = (k + 1) * 100_000_000
        t0 = time.perf_counter()
        robot.put(key(SENSORS_DETECTIONS, robot="bench"), encode(Detections(stamp_ns, (det,) * 10)))
        blob = encode(synthetic_sweep(stamp_ns, points))
        robot.put(key(SENSORS_LIDAR, robot="bench"), blob)
        frame = next(it)
        latencies.append(time.perf_counter() - t0)
        size = len(blob)
        assert frame.stamp_ns == stamp_ns
    token.undeclare()
    robot.close()
    source.close()
    return np.asarray(latencies), size


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--points", type=int, default=32768)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    medians = []
    for r in range(args.repeats):
        lat, size = run_once(args.frames, args.points)
        medians.append(float(np.median(lat)))
        print(json.dumps({"run": r, "frames": args.frames, "points": args.points, "sweep_bytes": size,
                          "latency_median_ms": round(1e3 * float(np.median(lat)), 2),
                          "latency_p95_ms": round(1e3 * float(np.percentile(lat, 95)), 2),
                          "frames_per_s": round(1.0 / float(np.mean(lat)), 1)}))
    print(f"median of {args.repeats} medians: {1e3 * float(np.median(medians)):.2f} ms per frame")


if __name__ == "__main__":
    main()
