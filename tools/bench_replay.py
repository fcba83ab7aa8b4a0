"""Benchmark of the replay store with 256 x 256 samples: inserts/s and random reads/s.

    python tools/bench_replay.py [--runs 3] [--inserts 640] [--readers 2] [--codec both] [--from-store P] [--e2e 300]

1. Compression: codec bytes of one sample raw, as LZ4 arrays (what the agents send, replay/codec.py) and
   zlib (levels 1 and 6) for comparison, and what each costs to pack and unpack.
2. Store: one writer process appends encoded samples exactly as the daemon does (copy out of the
   payload, decode to check, CRC, then LMDB, 32 per transaction, fsync each; the store starts with 64
   samples and reaches its capacity of 400 after 336 inserts, evicting from then on) while `--readers` reader
   processes do random `ReplayReader.get(i)` (decode included). Twice per codec: readers flat out (three busy
   processes on two cores), and readers paced to the read budget (`--read-rate` per reader, 1,050/s each =
   2,100/s) to show that both budgets hold at once. Medians over `--runs`; the insert rate is also given for
   the first half of the inserts (the file grows) and the second (the store fills, then evicts and LMDB reuses
   freed pages).
   Each run waits `--settle-s` first: on this machine memory freed seconds ago (the previous run's store in the
   page cache) is cheap to touch again and memory free for longer is not (new page-cache pages cost CPU per
   MiB written; step 4 measures it), and a daemon whose store grows always writes into new pages.
3. End to end: a `ReplayClient` sends samples to a real `dslp-replay serve` child over loopback
   zenoh; the rate at which they are acked.
4. Why a growing store is slower: CPU per MiB to write a transaction's worth of bytes (26 MiB) plus fdatasync
   into new pages of a file in the temp dir, then again into the same, cached pages (what LMDB does once the
   store is full and reuses freed pages).

The synthetic samples (`bev_sample`) compress about as 256 px centre crops of real sim samples do, with LZ4 and
with zlib (docs/measurements.md); `--from-store P` runs everything on such crops of the samples in the store at P
instead.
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
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.config import BusConfig, dump_toml  # noqa: E402
from replay import codec  # noqa: E402
from replay.config import ReplayConfig, ReplaySettings
from replay.schema import LAYERS, Sample, Trajectory, to_unit_u8  # noqa: E402
from replay.store import Encoded, ReplayReader, ReplayWriter  # noqa: E402

N_PX = 256
CAPACITY = 400  # samples; the bench store starts with 64 and is full after 336 inserts


def bev_sample(seq: int, rng: np.random.Generator, n_traj: int = 10) -> Sample:
    """A 256 x 256 sample like a BEV crop: a curved road, ~60 % of a disc observed, noisy values."""
    yy, xx = np.mgrid[0:N_PX, 0:N_PX]
    road = np.abs(xx - N_PX / 2 - 10 * np.sin(yy / 40 + seq)) < 25
    disc = (xx - N_PX / 2) ** 2 + (yy - N_PX / 2) ** 2 < (0.45 * N_PX) ** 2
    seen = disc & (rng.random((N_PX, N_PX)) < 0.6)

    def bev(mask: np.ndarray) -> np.ndarray:
        b = np.zeros((len(LAYERS), N_PX, N_PX), np.float32)
        b[0] = np.where(mask, np.clip(0.8 * road + 0.1 + rng.normal(0, 0.05, mask.shape), 0, 1), 0.5)
        b[1] = np.where(mask, 0.3 * rng.random(mask.shape) + 0.2 * road, 0)
        b[2:5] = np.where(mask, np.clip(0.4 + rng.normal(0, 0.05, (3, *mask.shape)), 0, 1), 0)
        b[5:] = np.where(mask, rng.random((4, *mask.shape)), 0)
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


def bench_compression(sample: Sample) -> None:
    blob = codec.encode(sample, compress=False)
    print(f"\n1. compression of one sample ({len(blob) / 2**20:.2f} MiB raw codec bytes)")
    print(f"   raw   encode {median_ms(lambda: codec.encode(sample, compress=False)):.2f} ms, "
          f"decode {median_ms(lambda: codec.decode(blob, Sample)):.2f} ms")
    packed = codec.encode(sample)
    enc, dec = median_ms(lambda: codec.encode(sample)), median_ms(lambda: codec.decode(packed, Sample))
    print(f"   LZ4   {len(packed) / 2**20:.2f} MiB (x{len(blob) / len(packed):.2f}), encode {enc:.2f} ms, "
          f"decode {dec:.2f} ms")
    for level in (1, 6):
        packed = zlib.compress(blob, level)
        comp = median_ms(lambda level=level: zlib.compress(blob, level), 5)
        dec = median_ms(lambda packed=packed: zlib.decompress(packed), 10)
        print(f"   zlib-{level} {len(packed) / 2**20:.2f} MiB (x{len(blob) / len(packed):.2f}), "
              f"compress {comp:.1f} ms, decompress {dec:.1f} ms")


def crops_of_store(path: Path, n: int) -> list[Sample]:
    """256 px centre crops of up to n samples of a real store, renumbered 0.. so the bench keys stay its own."""
    reader = ReplayReader(path)
    picks = np.random.default_rng(0).choice(len(reader), size=min(n, len(reader)), replace=False)
    crops = []
    for seq, i in enumerate(picks):
        s = reader.get(int(i))
        a = (s.present.shape[-1] - N_PX) // 2
        if a < 0:
            raise SystemExit(f"{path} holds {s.present.shape[-1]} px samples; --from-store needs at least {N_PX}")
        cut = {k: np.ascontiguousarray(getattr(s, k)[..., a : a + N_PX, a : a + N_PX])
               for k in ("present", "full", "present_count", "full_count", "static_vehicles")}
        crops.append(dataclasses.replace(s, robot_id="r1", seq=seq, stamp_ns=seq * 100_000_000, gt_lanes=(), **cut))
    reader.close()
    return crops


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


def _writer(path: str, samples: list[Sample], n: int, compress: bool, ready, start, out) -> None:
    writer = ReplayWriter(Path(path), ReplayConfig(capacity_samples=CAPACITY))
    blobs = [codec.encode(dataclasses.replace(samples[i % len(samples)], seq=1000 + i), compress=compress)
             for i in range(n)]  # as they arrive from the agents, which encode them
    ready.put(True)
    start.wait()
    t, cpu = time.perf_counter(), time.process_time()
    done = []  # when each batch was committed: the rate while the file grows and once the store is full
    with ThreadPoolExecutor(1) as pool:  # as the daemon does: check batch k+1 while batch k commits
        storing = None
        for i in range(0, len(blobs), 32):
            batch = [Encoded.parse(memoryview(b)) for b in blobs[i : i + 32]]  # copied once, as payload.to_bytes()
            if storing is not None:
                storing.result()
                done.append(time.perf_counter())
            storing = pool.submit(writer.append, batch)
        storing.result()
        done.append(time.perf_counter())
    half = len(done) // 2
    out.put((len(blobs) / (time.perf_counter() - t), len(blobs) / (time.process_time() - cpu),
             32 * half / (done[half - 1] - t), 32 * (len(done) - half) / (done[-1] - done[half - 1])))
    writer.close()


def bench_store(samples: list[Sample], inserts: int, readers: int, runs: int, rate: float, compress: bool,
                settle_s: float) -> dict:
    pace = f"paced to {rate:.0f}/s each" if rate else "flat out"
    print(f"\n2. store, {'LZ4' if compress else 'raw'} arrays: 1 writer ({inserts} inserts, capacity {CAPACITY}, "
          f"eviction on) + {readers} random readers, {pace}")
    ctx = mp.get_context("spawn")
    runs_out = []
    for run in range(runs):
        time.sleep(settle_s)
        with tempfile.TemporaryDirectory() as tmp:
            writer = ReplayWriter(Path(tmp), ReplayConfig(capacity_samples=CAPACITY))
            writer.append([Encoded.parse(codec.encode(s, compress=compress)) for s in samples])  # to read at once
            writer.close()
            ready, start, stop, out_w, out_r = ctx.Queue(), ctx.Event(), ctx.Event(), ctx.Queue(), ctx.Queue()
            args = (tmp, rate, ready, start, stop, out_r)
            procs = [ctx.Process(target=_reader, args=args) for _ in range(readers)]
            procs.append(ctx.Process(target=_writer, args=(tmp, samples, inserts, compress, ready, start, out_w)))
            for p in procs:
                p.start()
            for _ in procs:
                ready.get()  # all imported, opened, encoded
            start.set()
            ins, ins_cpu, growing, full = out_w.get()
            stop.set()
            rates = [out_r.get() for _ in range(readers)]
            for p in procs:
                p.join()
            runs_out.append({"inserts_per_s": ins, "reads_per_s": sum(r[0] for r in rates),
                             "cpu_ms_per_insert": 1e3 / ins_cpu,
                             "cpu_ms_per_read": 1e3 / statistics.mean(r[1] for r in rates),
                             "inserts_per_s_growing": growing, "inserts_per_s_full": full})
            r = runs_out[-1]
            print(f"   run {run + 1}: {r['inserts_per_s']:.0f} inserts/s (file growing {growing:.0f}, store full "
                  f"{full:.0f}), {r['reads_per_s']:.0f} reads/s (all readers); CPU {r['cpu_ms_per_insert']:.2f} ms "
                  f"per insert, {r['cpu_ms_per_read']:.2f} ms per read")
    med = {k: round(statistics.median(r[k] for r in runs_out), 3) for k in runs_out[0]}
    ok = med["inserts_per_s"] >= 300 and med["reads_per_s"] >= 2000
    print(f"   median: {med['inserts_per_s']:.0f} inserts/s (growing {med['inserts_per_s_growing']:.0f}, full "
          f"{med['inserts_per_s_full']:.0f}), {med['reads_per_s']:.0f} reads/s (budget 300 / 2,000: "
          f"{'met' if ok else 'MISSED'}); CPU {med['cpu_ms_per_insert']:.2f} ms per insert, "
          f"{med['cpu_ms_per_read']:.2f} ms per read; load average {os.getloadavg()[0]:.1f}")
    return med


def bench_end_to_end(samples: list[Sample], n: int) -> dict:
    import socket

    from core.bus import open_session
    from replay.client import ReplayClient

    print(f"\n3. end to end: ReplayClient -> zenoh loopback -> dslp-replay serve, {n} samples")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        bus = BusConfig(hub_endpoint=f"tcp/127.0.0.1:{sock.getsockname()[1]}")
    cfg = ReplayConfig(resend_after_s=1.0, spool_max_samples=n)
    with tempfile.TemporaryDirectory() as tmp, open_session(bus) as session:
        conf = Path(tmp) / "c.toml"
        conf.write_text(dump_toml(ReplaySettings(replay=cfg, bus=bus)))
        child = subprocess.Popen([sys.executable, "-m", "replay.cli", "serve", "--replay", f"{tmp}/store",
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


def bench_page_cost(settle_s: float, chunks: int = 12) -> dict:
    print(f"\n4. page cost: {chunks} x 26 MiB written and fdatasync'ed into a new file, then into the same pages")
    time.sleep(settle_s)
    chunk = np.random.default_rng(0).integers(0, 256, 26 << 20, dtype=np.uint8).tobytes()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        fd = os.open(Path(tmp) / "pages.bin", os.O_RDWR | os.O_CREAT)
        try:
            for name in ("new_pages", "cached_pages"):
                cpu = []
                for i in range(chunks):
                    t = time.process_time()
                    os.pwrite(fd, chunk, i * len(chunk))
                    os.fdatasync(fd)
                    cpu.append(time.process_time() - t)
                out[f"cpu_ms_per_mib_{name}"] = round(1e3 * statistics.median(cpu) / 26, 3)
        finally:
            os.close(fd)
    out["free_memory_gib"] = round(psutil.virtual_memory().free / 2**30, 1)
    print(f"   CPU per MiB: {out['cpu_ms_per_mib_new_pages']:.2f} ms into new pages, "
          f"{out['cpu_ms_per_mib_cached_pages']:.2f} ms into cached ones; {out['free_memory_gib']:.1f} GiB memory free "
          "(with little free, new pages are reclaimed page cache and cost no more than cached ones)")
    return out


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
    ap.add_argument("--codec", choices=("raw", "lz4", "both"), default="both",
                    help="how the samples' arrays are encoded: raw, LZ4 (what the agents send), or both in turn")
    ap.add_argument("--from-store", type=Path, help="bench on 256 px centre crops of this store's samples")
    ap.add_argument("--settle-s", type=float, default=10.0,
                    help="pause before each store run, so that it writes into memory as a growing store does")
    ap.add_argument("--json", type=Path, help="also write the medians here")
    args = ap.parse_args()
    if args.from_store:
        samples = crops_of_store(args.from_store, 64)
        print(f"{len(samples)} samples: 256 px centre crops of samples of {args.from_store}")
    else:
        rng = np.random.default_rng(0)
        samples = [bev_sample(i, rng, args.trajectories) for i in range(64)]
        print(f"{len(samples)} synthetic samples, {args.trajectories} tracks each")
    print(f"{psutil.virtual_memory().free / 2**30:.1f} GiB of memory free, load average {os.getloadavg()[0]:.1f}")
    blob = codec.encode(samples[0], compress=False)
    bench_compression(samples[0])
    ratios = [len(codec.encode(s, compress=False)) / len(codec.encode(s)) for s in samples]
    print(f"   LZ4 over all {len(samples)}: x{statistics.median(ratios):.2f} median, x{min(ratios):.2f} to "
          f"x{max(ratios):.2f}")
    result = {"sample_bytes": len(blob), "readers": args.readers, "lz4_ratio_median": statistics.median(ratios)}
    for name, compress in (("raw", False), ("lz4", True)):
        if args.codec in (name, "both"):
            result[name] = {
                "sample_bytes": len(codec.encode(samples[0], compress=compress)),
                "flat_out": bench_store(samples, args.inserts, args.readers, args.runs, 0.0, compress, args.settle_s),
                "paced": bench_store(samples, args.inserts, args.readers, args.runs, args.read_rate, compress,
                                     args.settle_s)
                | {"read_rate_per_reader": args.read_rate},
            }
    if args.e2e:
        result["end_to_end"] = bench_end_to_end(samples, args.e2e)
    result["page_cost"] = bench_page_cost(args.settle_s)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
