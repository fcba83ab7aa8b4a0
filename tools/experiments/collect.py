"""Datasets: one agent drive per town (cached: a drive with a summary.json is not redone), and merged stores.

Each drive is `dslp-agent run --pace lockstep --no-learner` on a private bus with its own robot id, so
the samples of several towns can share one store without key clashes. Merging copies samples through
the replay store's own reader and writer (GT lanes included, which the .npz export leaves out).
"""

from __future__ import annotations

import json
import logging
import shutil
import socket
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from replay.config import ReplayConfig
from replay.store import Encoded, ReplayReader, ReplayWriter
from tools.experiments.plan import Profile, Town
from tools.experiments.shell import Step, run_step

log = logging.getLogger(__name__)


def private_bus_toml() -> str:
    """A [bus] table on a free loopback port: a drive never mixes with another dslp system's samples."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return f'[bus]\nhub_endpoint = "tcp/127.0.0.1:{port}"\n'


def drive_config(town: Town, profile: Profile) -> str:
    """The agent config of one drive: its robot id, sample spacing, rare inference, a private bus, no dashboard."""
    # the untrained net's online inference only costs CPU here: once every 10 s of sensor time
    return (f'[agent]\nrobot_id = "{town.name}"\n\n[agent.samples]\nspacing_m = {profile.spacing_m}\n\n'
            f'[agent.inference]\nrate_hz = 0.1\n\n[viz]\nrerun = "off"\n\n' + private_bus_toml() + town.sim_toml)


def drives_dir(profile: Profile, runs: Path) -> Path:
    """Where the drives of a profile live: shared by every profile with the same drive length and spacing."""
    return runs / "drives" / f"{profile.drive_s}s_{profile.spacing_m}m"


def collect(town: Town, profile: Profile, runs: Path) -> tuple[Path, Step]:
    """The run directory of `town`'s drive, driving it first unless it is already there."""
    run_dir = drives_dir(profile, runs) / town.name
    record = run_dir.parent / f"{town.name}.json"
    if (run_dir / "summary.json").exists() and record.exists():
        return run_dir, Step(**json.loads(record.read_text()))
    if run_dir.exists():  # an unfinished drive: start it again
        shutil.rmtree(run_dir)
    config = run_dir.parent / f"{town.name}.toml"
    config.parent.mkdir(parents=True, exist_ok=True)
    config.write_text(drive_config(town, profile))
    step = run_step(["-m", "agent.cli", "run", "--world", town.world, "--seed", str(town.seed),
                     "--duration", f"{profile.drive_s}s", "--pace", "lockstep", "--no-learner",
                     "--out", str(run_dir), "--config", str(config)], run_dir.parent / f"{town.name}.log")
    record.write_text(json.dumps(asdict(step)))
    return run_dir, step


def merge(sources: Sequence[Path], dest: Path, cfg: ReplayConfig | None = None,
          rng: np.random.Generator | None = None) -> int:
    """Append every sample of the `sources` stores to `dest`, oldest first, under `cfg`'s eviction; returns count."""
    writer = ReplayWriter(dest, cfg or ReplayConfig(), rng=rng if rng is not None else np.random.default_rng(0))
    n = 0
    try:
        for src in sources:
            reader = ReplayReader(src)
            try:
                keys = list(reversed(reader.newest_keys(len(reader))))
                for i in range(0, len(keys), 32):
                    writer.append([Encoded.of(reader.load(*k)) for k in keys[i:i + 32]])
                n += len(keys)
            finally:
                reader.close()
    finally:
        writer.close()
    log.info("merged %d samples of %s into %s", n, ", ".join(s.parent.name for s in sources), dest)
    return n


def training_store(towns: Sequence[Path], root: Path) -> Path:
    """The replay store of a set of training towns: the town's own store, or a cached merge of several."""
    if len(towns) == 1:
        return towns[0] / "replay"
    dest = root / "stores" / "+".join(t.name for t in towns)
    if not (dest / "merged").exists():
        shutil.rmtree(dest, ignore_errors=True)  # an interrupted merge
        merge([t / "replay" for t in towns], dest)
        (dest / "merged").write_text("")
    return dest
