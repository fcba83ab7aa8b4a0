"""Compare two run directories of the same seed: frames, poses, samples (zenoh source vs in-process).

    python tools/compare_runs.py RUN_A RUN_B [--json OUT]

Prints frames and samples of each, the largest position (m) and rotation (rad) difference per TUM
file at equal stamps, ATE of each, and how many samples have bit-identical BEV layers and the same
trajectories. Both runs need their own replay store (`RUN/replay`, what `dslp-agent run` writes alone).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from agent.slam.tum import read_tum
from replay.store import ReplayReader

LAYERS = ("present", "full", "present_count", "full_count", "static_vehicles")


def pose_difference(a: Path, b: Path) -> dict:
    """Largest position (m) and rotation (rad) difference between two TUM files with the same stamps."""
    (ta, Ta), (tb, Tb) = read_tum(a), read_tum(b)
    if not np.array_equal(ta, tb):
        return {"same_stamps": False, "poses": [len(ta), len(tb)]}
    dp = np.linalg.norm(Ta[:, :3, 3] - Tb[:, :3, 3], axis=1)
    angle = Rotation.from_matrix(np.swapaxes(Ta[:, :3, :3], 1, 2) @ Tb[:, :3, :3]).magnitude()
    return {"same_stamps": True, "poses": len(ta), "max_position_m": float(dp.max(initial=0.0)),
            "max_rotation_rad": float(angle.max(initial=0.0))}


def sample_difference(a: Path, b: Path, n: int) -> dict:
    """Samples 0..n-1 of robot r1 in both stores: how many match exactly, largest gt-lane offset."""
    ra, rb = ReplayReader(a), ReplayReader(b)
    identical, lane_m = 0, 0.0
    for seq in range(n):
        x, y = ra.load("r1", seq), rb.load("r1", seq)
        same = x.stamp_ns == y.stamp_ns and np.array_equal(x.T_world_sample, y.T_world_sample)
        same &= all(np.array_equal(getattr(x, f), getattr(y, f)) for f in LAYERS)
        same &= len(x.trajectories) == len(y.trajectories) and all(
            np.array_equal(p.xy_m, q.xy_m) for p, q in zip(x.trajectories, y.trajectories, strict=True))
        identical += int(same)
        if [g.lane_id for g in x.gt_lanes] == [g.lane_id for g in y.gt_lanes]:
            for g, h in zip(x.gt_lanes, y.gt_lanes, strict=True):
                if g.xy_m.shape == h.xy_m.shape:
                    lane_m = max(lane_m, float(np.abs(g.xy_m - h.xy_m).max(initial=0.0)))
    ra.close()
    rb.close()
    return {"samples_compared": n, "samples_identical": identical, "gt_lanes_max_offset_m": lane_m}


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_a", type=Path)
    ap.add_argument("run_b", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    sa, sb = (json.loads((r / "summary.json").read_text()) for r in (args.run_a, args.run_b))
    out = {k: [sa.get(k), sb.get(k)] for k in ("source", "frames", "samples", "tracks", "ate_rmse_m",
                                                "dropped_frames", "malformed_messages")}
    for name in ("poses.tum", "poses_odom.tum", "gt/poses.tum"):
        if (args.run_a / name).is_file() and (args.run_b / name).is_file():
            out[name] = pose_difference(args.run_a / name, args.run_b / name)
    out |= sample_difference(args.run_a / "replay", args.run_b / "replay", min(sa["samples"], sb["samples"]))
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
