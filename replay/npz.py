"""Samples as .npz files, for people and other tools: `dslp-replay export` and `dslp-replay import`.

One file per sample, `<robot>_<seq:010d>.npz`, no pickled objects: every field of `Sample` as an
array (scalars 0-d), and the trajectories flattened, vertex arrays concatenated with `traj_start`
(K + 1,) marking where each of the K trajectories begins.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from core.errors import ReplayError
from replay.schema import SCHEMA_VERSION, Sample, Trajectory
from replay.store import Encoded, ReplayReader, ReplayWriter

log = logging.getLogger(__name__)

_ARRAYS = ("T_world_sample", "present", "full", "present_count", "full_count", "static_vehicles")
_SCALARS = ("robot_id", "seq", "stamp_ns", "region", "resolution_m")


def to_npz(s: Sample) -> dict[str, np.ndarray]:
    """The arrays of one .npz file."""
    t = s.trajectories
    arrays = {name: getattr(s, name) for name in _ARRAYS}
    scalars = {name: np.array(getattr(s, name)) for name in _SCALARS}
    return arrays | scalars | {
        "schema": np.array(SCHEMA_VERSION),
        "traj_id": np.array([x.track_id for x in t], np.int64),
        "traj_label": np.array([x.label for x in t], np.str_),
        "traj_start": np.cumsum([0] + [len(x.t_s) for x in t]).astype(np.int64),
        "traj_xy_m": np.concatenate([x.xy_m for x in t]) if t else np.zeros((0, 2), np.float32),
        "traj_t_s": np.concatenate([x.t_s for x in t]) if t else np.zeros(0, np.float32),
        "traj_heading_rad": np.concatenate([x.heading_rad for x in t]) if t else np.zeros(0, np.float32),
    }


def from_npz(d: dict[str, np.ndarray]) -> Sample:
    """The inverse of `to_npz`."""
    if int(d["schema"]) != SCHEMA_VERSION:
        raise ReplayError(f"npz of schema {int(d['schema'])}, this program reads {SCHEMA_VERSION}")
    start = d["traj_start"]
    trajs = tuple(
        Trajectory(int(tid), str(label), d["traj_xy_m"][a:b], d["traj_t_s"][a:b], d["traj_heading_rad"][a:b])
        for tid, label, a, b in zip(d["traj_id"], d["traj_label"], start[:-1], start[1:], strict=True)
    )
    return Sample(robot_id=str(d["robot_id"]), seq=int(d["seq"]), stamp_ns=int(d["stamp_ns"]),
                  region=str(d["region"]), resolution_m=float(d["resolution_m"]),
                  **{name: d[name] for name in _ARRAYS}, trajectories=trajs)


def export_store(reader: ReplayReader, out: Path) -> int:
    """Write every stored sample to `out` as .npz; returns how many."""
    out.mkdir(parents=True, exist_ok=True)
    for i in range(len(reader)):
        s = reader.get(i)
        np.savez(out / f"{s.robot_id}_{s.seq:010d}.npz", **to_npz(s))
    return len(reader)


def import_dir(writer: ReplayWriter, src: Path, batch: int = 32) -> tuple[int, int]:
    """Append every .npz in `src` to the store; returns (stored, already there)."""
    files = sorted(src.glob("*.npz"))
    if not files:
        raise ReplayError(f"no .npz files in {src}: point at a directory written by `dslp-replay export`")
    stored = 0
    for i in range(0, len(files), batch):
        items = []
        for f in files[i : i + batch]:
            with np.load(f, allow_pickle=False) as d:
                items.append(Encoded.of(from_npz(dict(d))))
        stored += sum(done is True for done in writer.append(items))
    return stored, len(files) - stored
