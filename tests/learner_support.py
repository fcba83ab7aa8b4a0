"""What the learner tests share: a real drive's store laid out so the spatial split has a place to hold out."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from replay.config import ReplayConfig
from replay.schema import Sample, region_frame, region_of
from replay.store import Encoded, ReplayReader, ReplayWriter
from tests.replay_support import make_sample

SHIFT_M = 1000.0  # far beyond the guard band of learner/split.py (~86 m at the default crop)
SEQ_OFFSET = 100_000


def sample_at(robot: str, seq: int, frame: str, x_m: float, y_m: float = 0.0, heading_rad: float = 0.0) -> Sample:
    """A small sample whose ego pose is (x, y, heading) in the world frame of run `frame`, region key as the agent's."""
    T = np.eye(4)
    T[:2, :2] = [[math.cos(heading_rad), -math.sin(heading_rad)], [math.sin(heading_rad), math.cos(heading_rad)]]
    T[:2, 3] = x_m, y_m
    return dataclasses.replace(make_sample(robot, seq), region=region_of(frame, x_m, y_m, 100.0), T_world_sample=T)


def two_place_store(src: Path, dest: Path) -> Path:
    """The samples of the store `src` twice into `dest`: as driven, and moved `SHIFT_M` along x in the same frame.

    A short test drive lies in one 100 m place, which the learner's split trains on (a robot holds a place
    out only once it has two); the moved copy is a second place, so one is held out and the other trains.
    Seqs of the copies are offset, regions recomputed as the agent would (replay/schema.py `region_of`).
    """
    reader, writer = ReplayReader(src), ReplayWriter(dest, ReplayConfig())
    try:
        keys = list(reversed(reader.newest_keys(len(reader))))
        for key in keys:
            s = reader.load(*key)
            T = s.T_world_sample.copy()
            T[0, 3] += SHIFT_M
            moved = dataclasses.replace(s, seq=s.seq + SEQ_OFFSET, T_world_sample=T,
                                        region=region_of(region_frame(s.region), T[0, 3], T[1, 3], 100.0))
            writer.append([Encoded.of(s), Encoded.of(moved)])
    finally:
        reader.close()
        writer.close()
    return dest
