"""Benchmark of the replay store with 256 x 256 samples (issue 4): inserts/s and random reads/s.

    python tools/bench_replay.py [--runs 3] [--inserts 640] [--readers 2] [--e2e 300]

1. Compression: codec bytes of one realistic sample raw vs zlib (levels 1 and 6), and the cost.
2. Store: one writer process appends pre-encoded samples exactly as the daemon does (copy out of the
   payload, decode to check, CRC, then LMDB, 32 per transaction, fsync each; the store starts with 64
   samples and reaches its capacity of 400 after 336 inserts, evicting from then on) while `--readers` reader
   processes do random `ReplayReader.get(i)` (decode included). Twice: readers flat out (three busy
   processes on two cores: the writer gets about a third of the CPU), and readers paced to the read
   budget (`--read-rate` per reader, 1,050/s each = 2,100/s) to show that both budgets hold at once.
   Medians over `--runs`.
3. End to end: a `ReplayClient` sends samples to a real `dslp-replay serve` child over loopback
   zenoh; the rate at which they are acked.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from replay import codec  # noqa: E402
from replay.config import BusConfig, ReplayConfig, ReplaySettings, dump_toml  # noqa: E402
from replay.schema import Sample, Trajectory, to_unit_u8  # noqa: E402
from replay.store import Encoded, ReplayReader, ReplayWriter  # noqa: E402

N_PX = 256


def bev_sample(seq: int, rng: np.random.Generator, n_traj: int = 10) -> Sample:
    """A 256 x 256 sample like a BEV crop: a curved road, ~60 % of a disc observed, noisy values."""
    yy, xx = np.mgrid[0:N_PX, 0:N_PX]
    road = np.abs(xx - N_PX / 2 - 10 * np.sin(yy / 40 + seq)) < 25
    disc = (xx - N_PX / 2) ** 2 + (yy - N_PX / 2) ** 2 < (0.45 * N_PX) ** 2
    seen = disc & (rng.random((N_PX, N_PX)) < 0.6)

    def bev(mask: np.ndarray) -> np.ndarray:
        b = np.zeros((5, N_PX, N_PX), np.float32)
        b[0] = np.where(mask, np.clip(0.8 * road + 0.1 + rng.normal(0, 0.05, mask.shape), 0, 1), 0.5)
        b[1] = np.where(mask, 0.3 * rng.random(mask.shape) + 0.2 * road, 0)
        b[2:] = np.where(mask, np.clip(0.4 + rng.normal(0, 0.05, (3, *mask.shape)), 0, 1), 0)
        return to_unit_u8(b)

    count = np.where(seen, rng.integers(1, 20, seen.shape), 0).astype(np.uint8)
    trajs = tuple(Trajectory(i, "car", rng.random((40, 2), dtype=np.float32), np.arange(40, dtype=np.float32),
                             np.zeros(40, np.float32)) for i in range(n_traj))
    return Sample("r1", seq, seq * 100_000_000, f"g{seq % 7}", 0.2, np.eye(4), bev(seen), bev(seen | road),
                  count, count, np.zeros((N_PX, N_PX), np.uint8), trajs)


def median_ms(fn, reps: int = 20) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def bench_compression(blob: bytes) -> None:
    print(f"\n1. compression of one sample ({len(blob) / 2**20:.2f} MiB raw codec bytes)")
    print(f"   raw   decode {median_ms(lambda: codec.decode(blob, Sample)):.2f} ms")
    for level in (1, 6):
        packed = zlib.compress(blob, level)
        comp = median_ms(lambda level=level: zlib.compress(blob, level), 5)
        dec = median_ms(lambda packed=packed: zlib.decompress(packed), 10)
        print(f"   zlib-{level} {len(packed) / 2**20:.2f} MiB (x{len(blob) / len(packed):.2f}), "
              f"compress {comp:.1f} ms, decompress {dec:.1f} ms")


def _reader(path: str, rate: float, ready, start, stop, out) -> None:
    reader = ReplayReader(Path(path))  # opened in this process, as a DataLoader worker would
    rng = np.random.default_rng()
    ready.put(True)
    start.wait()
    n, t, cpu = 0, time.perf_counter(), time.process_time()
    size = len(reader)
    while not stop.is_set():
        s = reader.get(int(rng.integers(size)))
        n += s.present.shape[0] > 0
        if n % 100 == 0:
            size = len(reader)  # eviction keeps it at capacity; a learner reads it once per epoch
        if rate and n % 10 == 0:  # paced in bursts of 10: sleep until the schedule catches up
            time.sleep(max(0.0, t + n / rate - time.perf_counter()))
    out.put((n / (time.perf_counter() - t), n / (time.process_time() - cpu)))


def _writer(path: str, samples: list[Sample], n: int, ready, start, out) -> None:
    writer = ReplayWriter(Path(path), ReplayConfig(capacity_samples=400))
    blobs = [codec.encode(dataclasses.replace(samples[i % len(samples)], seq=1000 + i)) for i in range(n)]
    ready.put(True)
    start.wait()
    t, cpu = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(1) as pool:  # as the daemon does: check batch k+1 while batch k commits
        storing = None
        for i in range(0, n, 32):
            batch = [Encoded.parse(memoryview(b)) for b in blobs[i : i + 32]]  # copied once, as payload.to_bytes()
            if storing is not None:
                storing.result()
            storing = pool.submit(writer.append, batch)
        storing.result()
    out.put((n / (time.perf_counter() - t), n / (time.process_time() - cpu)))
    writer.close()


def bench_store(samples: list[Sample], inserts: int, readers: int, runs: int, rate: float) -> dict:
    pace = f"paced to {rate:.0f}/s each" if rate else "flat out"
    print(f"\n2. store: 1 writer ({inserts} inserts, capacity 400, eviction on) + {readers} random readers, {pace}")
    ctx = mp.get_context("spawn")
    ins, reads, ins_cpu, reads_cpu = [], [], [], []
    for run in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            writer = ReplayWriter(Path(tmp), ReplayConfig(capacity_samples=400))
            writer.append([Encoded.of(s) for s in samples])  # something to read from the start
            writer.close()
            ready, start, stop, out_w, out_r = ctx.Queue(), ctx.Event(), ctx.Event(), ctx.Queue(), ctx.Queue()
            args = (tmp, rate, ready, start, stop, out_r)
            procs = [ctx.Process(target=_reader, args=args) for _ in range(readers)]
            procs.append(ctx.Process(target=_writer, args=(tmp, samples, inserts, ready, start, out_w)))
            for p in procs:
                p.start()
            for _ in procs:
                ready.get()  # all imported, opened, encoded
            start.set()
            wall, cpu = out_w.get()
            ins.append(wall)
            ins_cpu.append(cpu)
            stop.set()
            rates = [out_r.get() for _ in range(readers)]
            reads.append(sum(r[0] for r in rates))
            reads_cpu.append(statistics.mean(r[1] for r in rates))
            for p in procs:
                p.join()
            print(f"   run {run + 1}: {ins[-1]:.0f} inserts/s, {reads[-1]:.0f} reads/s (all readers); "
                  f"CPU {1e3 / ins_cpu[-1]:.2f} ms per insert, {1e3 / reads_cpu[-1]:.2f} ms per read")
    ok = statistics.median(ins) >= 300 and statistics.median(reads) >= 2000
    print(f"   median: {statistics.median(ins):.0f} inserts/s, {statistics.median(reads):.0f} reads/s "
          f"(budget 300 / 2,000: {'met' if ok else 'MISSED'}); CPU {1e3 / statistics.median(ins_cpu):.2f} ms per "
          f"insert, {1e3 / statistics.median(reads_cpu):.2f} ms per read; load average {os.getloadavg()[0]:.1f}")
    return {"inserts_per_s": round(statistics.median(ins), 1), "reads_per_s": round(statistics.median(reads), 1),
            "cpu_ms_per_insert": round(1e3 / statistics.median(ins_cpu), 3),
            "cpu_ms_per_read": round(1e3 / statistics.median(reads_cpu), 3)}


def bench_end_to_end(samples: list[Sample], n: int) -> dict:
    import socket

    from replay.bus import open_session
    from replay.client import ReplayClient

    print(f"\n3. end to end: ReplayClient -> zenoh loopback -> dslp-replay serve, {n} samples")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        bus = BusConfig(hub_endpoint=f"tcp/127.0.0.1:{sock.getsockname()[1]}")
    cfg = ReplayConfig(resend_after_s=1.0, spool_max_samples=n)
    with tempfile.TemporaryDirectory() as tmp, open_session(bus) as session:
        conf = Path(tmp) / "c.toml"
        conf.write_text(dump_toml(ReplaySettings(replay=cfg, bus=bus)))
        child = subprocess.Popen([sys.executable, "-m", "replay.cli", "serve", "--path", f"{tmp}/store",
                                  "--config", str(conf)], cwd=Path(__file__).resolve().parents[1])
        client = ReplayClient(session, "r1", Path(tmp) / "spool.lmdb", cfg)
        while not client.daemon_up:
            time.sleep(0.05)
        paced = []
        for i in range(40):  # as an agent does: one sample every 50 ms
            t = time.perf_counter()
            client.send(dataclasses.replace(samples[i % len(samples)], seq=n + i))
            paced.append(time.perf_counter() - t)
            time.sleep(0.05)
        print(f"   paced at 20/s: send() median {1e3 * statistics.median(paced):.2f} ms, "
              f"max {1e3 * max(paced):.1f} ms")
        t = time.perf_counter()
        for i in range(n):
            client.send(dataclasses.replace(samples[i % len(samples)], seq=i))
        sent = time.perf_counter() - t
        while client.pending:
            time.sleep(0.01)
        total = time.perf_counter() - t
        print(f"   burst: send() {1e3 * sent / n:.2f} ms each; all acked after {total:.1f} s = "
              f"{n / total:.0f} samples/s ({client.resent} re-sends)")
        client.close()
        child.terminate()
        child.wait()
    return {"send_ms_median": round(1e3 * statistics.median(paced), 2), "acked_per_s": round(n / total, 1)}


def main() -> None:
    """Run the three benchmarks and print their numbers."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--inserts", type=int, default=640)
    ap.add_argument("--readers", type=int, default=2)
    ap.add_argument("--read-rate", type=float, default=1050.0,
                    help="reads/s per paced reader (5 %% over the budget, so that meeting it is no rounding artefact)")
    ap.add_argument("--e2e", type=int, default=300, help="samples for the end-to-end run (0 = skip)")
    ap.add_argument("--trajectories", type=int, default=10, help="vehicle tracks per sample")
    ap.add_argument("--json", type=Path, help="also write the medians here")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    samples = [bev_sample(i, rng, args.trajectories) for i in range(64)]
    blob = codec.encode(samples[0])
    encode_ms = median_ms(lambda: codec.encode(samples[0]))
    print(f"encode one sample ({args.trajectories} tracks): {encode_ms:.2f} ms")
    bench_compression(blob)
    result = {"sample_bytes": len(blob), "readers": args.readers,
              "flat_out": bench_store(samples, args.inserts, args.readers, args.runs, rate=0.0),
              "paced": bench_store(samples, args.inserts, args.readers, args.runs, rate=args.read_rate)
              | {"read_rate_per_reader": args.read_rate}}
    if args.e2e:
        result["end_to_end"] = bench_end_to_end(samples, args.e2e)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
