"""Replay cached simulated frames through odometry, pose graph and loop closure; score them against truth.

The SLAM acceptance check in minutes instead of a full agent run: the frames of a lockstep drive are cast
once (tools/bench_slam.py's cache, streamed), then each run replays them through the real stages with
config overrides and prints the closures (accepted / rejected, each checked against ground truth), the
ATE with closures and the odometry-only ATE. The detector is drained after every local map, so a run
is deterministic (the agent polls it without waiting: its closures land a few frames later).
Odometry results can be cached too (`--odom-cache`), keyed by the odometry settings, so that pose
graph and closure settings replay without registering a sweep.
Usage: python tools/replay_slam.py --world helsinki --seed 2 --frames 3000 [--set agent.odometry.voxel_size_m=1.0]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import struct
import sys
import time
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from agent.config import AgentSettings  # noqa: E402
from agent.eval.slam import FALSE_CLOSURE_M, ate_rmse  # noqa: E402
from agent.slam.loop_closure import LoopCloser, LoopResult  # noqa: E402
from agent.slam.odometry import Odometry, OdometryStep  # noqa: E402
from agent.slam.pose_graph import PoseGraph  # noqa: E402
from agent.slam.poses import pose_distance  # noqa: E402
from core.config import load  # noqa: E402
from core.errors import SensorError  # noqa: E402
from tools.bench_slam import frames_file, iter_frames  # noqa: E402


def parse_value(text: str):
    """A --set value: JSON when it parses (numbers, booleans, lists), else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def odometry_steps(settings: AgentSettings, frames: Path, cache_dir: Path | None) -> Iterator[tuple]:
    """(OdometryStep, T_world_base truth) per frame; from the odometry cache when one matches."""
    cfg = settings.agent.odometry
    key = hashlib.sha256((frames.name + cfg.model_dump_json()).encode()).hexdigest()[:16]
    path = cache_dir / f"odom-{key}.bin" if cache_dir is not None else None
    if path is not None and path.is_file():
        yield from _read_steps(path)
        return
    odo = Odometry(cfg)
    out = path.with_suffix(".part").open("wb") if path is not None else None
    for frame in iter_frames(frames):
        try:
            step = odo.register(frame)
        except SensorError as e:
            print(f"frame {frame.seq} skipped: {e}", file=sys.stderr)
            continue
        gt = frame.truth.T_world_base
        if out is not None:
            pts = step.points_base.astype(np.float32)
            out.write(struct.pack("<qI", step.stamp_ns, len(pts)) + step.T_odom_base.tobytes() + gt.tobytes()
                      + pts.tobytes())
        yield step, gt
    if out is not None:
        out.close()
        path.with_suffix(".part").replace(path)


def _read_steps(path: Path) -> Iterator[tuple]:
    with path.open("rb") as f:
        while head := f.read(12):
            stamp, n = struct.unpack("<qI", head)
            T = np.frombuffer(f.read(128), np.float64).reshape(4, 4).copy()
            gt = np.frombuffer(f.read(128), np.float64).reshape(4, 4).copy()
            pts = np.frombuffer(f.read(12 * n), np.float32).reshape(n, 3).astype(np.float64)
            yield OdometryStep(stamp, T, pts), gt


def closure_row(r: LoopResult, T_gt_node: dict[int, np.ndarray]) -> dict:
    """One checked candidate with its error against ground truth."""
    T_true = np.linalg.inv(T_gt_node[r.ref_id]) @ T_gt_node[r.query_id]
    err_m, err_rad = pose_distance(T_true, r.T_ref_query)
    return {"ref": r.ref_id, "query": r.query_id, "by": r.proposed_by, "inliers": r.candidate_inliers,
            "overlap": round(r.overlap, 3), "accepted": r.accepted, "reason": r.reason,
            "gt_err_m": round(err_m, 2), "gt_err_deg": round(float(np.degrees(err_rad)), 2),
            "true": err_m <= FALSE_CLOSURE_M}


class RecordingCloser:
    """The real detector, keeping every result it hands the pose graph (accepted by the gate or not)."""

    def __init__(self, inner: LoopCloser) -> None:
        self._inner = inner
        self.results: list[LoopResult] = []

    @property
    def pending(self) -> int:
        """Local maps submitted and not yet processed."""
        return self._inner.pending

    def add_frame(self, map_id: int, points_base: np.ndarray, T_node_base: np.ndarray) -> None:
        """Integrate a sweep into a local map."""
        self._inner.add_frame(map_id, points_base, T_node_base)

    def submit(self, map_id: int, points: np.ndarray | None = None, guesses: dict | None = None) -> None:
        """Queue a local map."""
        self._inner.submit(map_id, points, guesses)

    def poll(self, timeout_s: float = 0.0) -> list[LoopResult]:
        """Results ready now."""
        out = self._inner.poll(timeout_s)
        self.results += out
        return out

    def drain(self, timeout_s: float) -> list[LoopResult]:
        """Every pending result."""
        out = self._inner.drain(timeout_s)
        self.results += out
        return out

    def close(self) -> None:
        """Stop the detection process."""
        self._inner.close()


def replay(settings: AgentSettings, frames: Path, odom_cache: Path | None) -> dict:
    """One deterministic pass; returns the scores and every checked closure."""
    pg_cfg = settings.agent.pose_graph
    closer = None
    if pg_cfg.loop_closure.enabled:
        closer = RecordingCloser(LoopCloser(pg_cfg.loop_closure, pg_cfg.local_map_range_m))
    graph = PoseGraph(pg_cfg, closer)
    gt: list[np.ndarray] = []
    t0 = time.perf_counter()
    try:
        for step, T_gt in odometry_steps(settings, frames, odom_cache):
            graph.add(step)
            gt.append(T_gt)
            if closer is not None and closer.pending:
                graph.close_loops(closer.drain(120.0))
        graph.finish(120.0)
    finally:
        if closer is not None:
            closer.close()
    return score(graph, np.stack(gt), closer.results if closer else [], time.perf_counter() - t0)


def score(graph: PoseGraph, gt: np.ndarray, checked: list[LoopResult], wall_s: float) -> dict:
    """ATE with and without closures, closure counts against ground truth; the (F, 4, 4) poses under "poses"."""
    first: dict[int, np.ndarray] = {}
    for i, a in enumerate(graph.anchors):
        first.setdefault(a.node_id, gt[i])
    rows = [closure_row(r, first) for r in checked]
    gated = {(r.ref_id, r.query_id) for r in graph.accepted}
    for row in rows:
        row["in_graph"] = (row["ref"], row["query"]) in gated
    in_graph = [r for r in rows if r["in_graph"]]
    return {
        "frames": len(gt), "distance_m": round(graph.odometer_m, 1), "nodes": graph.num_nodes,
        "ate_rmse_m": round(ate_rmse(graph.world_poses(), gt), 3),
        "ate_rmse_odom_m": round(ate_rmse(np.stack(graph.T_odom_base), gt), 3),
        "closures_accepted": len(in_graph), "closures_false": sum(not r["true"] for r in in_graph),
        "closures_rejected": len(rows) - len(in_graph),
        "rejected_true": sum(r["true"] and not r["in_graph"] for r in rows),
        "wall_s": round(wall_s, 1), "closures": rows,
        "poses": {"est": graph.world_poses(), "odom": np.stack(graph.T_odom_base), "gt": gt},
    }


def main() -> None:
    """Cast (or load) the frames, replay them with the overrides, print the scores as JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="helsinki")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--frames", type=int, default=3000, help="10 Hz frames: 3000 = the 5-minute drive")
    ap.add_argument("--config", type=Path, help="a config.toml to start from (default: the model defaults)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="dotted override, e.g. agent.odometry.voxel_size_m=1.0 (repeatable)")
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "dslp" / "bench")
    ap.add_argument("--odom-cache", action="store_true", help="keep / reuse the odometry results beside the frames")
    ap.add_argument("--closures", action="store_true", help="list every checked closure")
    ap.add_argument("--json", type=Path, help="also write the report here")
    ap.add_argument("--poses", type=Path, help="write the est / odom / gt (F, 4, 4) poses to this .npz")
    args = ap.parse_args()
    overrides = {"agent.sim.world": args.world, "agent.sim.seed": args.seed, "agent.sim.pace": "lockstep"}
    overrides |= {k: parse_value(v) for k, v in (s.split("=", 1) for s in args.set)}
    settings = load(AgentSettings, args.config, overrides)
    frames = frames_file(settings, args.frames, args.cache)
    report = {"load_avg_1m": round(os.getloadavg()[0], 2), "world": args.world, "seed": args.seed,
              "set": args.set, **replay(settings, frames, args.cache if args.odom_cache else None)}
    rows, poses = report.pop("closures"), report.pop("poses")
    if args.poses:
        np.savez_compressed(args.poses, **poses)
    if args.closures:
        report["closures"] = rows
    else:
        report["false_or_rejected_true"] = [r for r in rows if r["in_graph"] != r["true"]]
    print(json.dumps(report, indent=1))
    if args.json:
        args.json.write_text(json.dumps(report | {"closures": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
