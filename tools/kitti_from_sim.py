"""Write a simulated drive as a KITTI odometry sequence, for `dslp-agent run --kitti OUT --sequence NN`.

    python tools/kitti_from_sim.py OUT [--world grid] [--seed 1] [--duration 60s] [--sequence 00] [--config config.toml]

The same config and options as `dslp-agent run` build the same world (`[agent.sim]`). It writes
OUT/sequences/NN/{velodyne/*.bin, times.txt, calib.txt} and the ground truth OUT/poses/NN.txt
(agent/sources/kitti_writer.py): the raw sweeps (x, y, z, intensity) and the true lidar poses; the
camera's colours and road values, the detections and the lanes are left out, as KITTI has none.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import threading
import time
from pathlib import Path

from agent.cli import parse_duration_s
from agent.config import AgentSettings, load_agent_settings
from agent.sources.kitti_writer import KittiWriter
from agent.sources.sim.config import default_cache_dir
from agent.sources.sim.source import SimSource
from core.cli_support import on_stop_signals, setup_logging
from core.config import default_config
from core.errors import DslpError

log = logging.getLogger("kitti_from_sim")


def write(settings: AgentSettings, out: Path, sequence: str, duration_s: float, stop: threading.Event) -> int:
    """Drive `duration_s` of simulated time into OUT's sequence `sequence`; the sweeps written."""
    sim = settings.agent.sim
    seq_dir, poses = out / "sequences" / sequence, out / "poses" / f"{sequence}.txt"
    with tempfile.TemporaryDirectory() as tmp:
        source = SimSource(sim, default_cache_dir(sim.cache_dir), gt_dir=Path(tmp) / "gt")
        writer = KittiWriter(seq_dir, poses, scan_period_s=1.0 / sim.lidar.rate_hz)
        try:
            for frame in source:
                writer.write(frame.stamp_ns, frame.sweep.points, frame.sweep.intensity,
                             frame.truth.T_world_base @ frame.T_base_lidar)
                if stop.is_set() or frame.stamp_ns * 1e-9 >= duration_s - 1e-9:
                    break
        finally:
            source.close()
            writer.close()
    return len(writer)


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path, help="the dataset root to write (OUT/sequences/NN must not exist)")
    ap.add_argument("--config", type=Path, help="config.toml (default: ./config.toml if present)")
    ap.add_argument("--world", help="as dslp-agent run --world (default: [agent.sim] world)")
    ap.add_argument("--seed", type=int, help="simulation seed (default: [agent.sim] seed)")
    ap.add_argument("--duration", default="60s", help="simulated time to drive, e.g. 30s, 5m (default: 60s)")
    ap.add_argument("--sequence", default="00", help="the sequence number (default: 00)")
    ap.add_argument("--verbose", "-v", action="store_true")
    args = ap.parse_args()
    setup_logging(args.verbose)
    overrides = {k: v for k, v in {"agent.sim.world": args.world, "agent.sim.seed": args.seed,
                                   "agent.sim.pace": "lockstep"}.items() if v is not None}
    if not args.sequence.isdigit():
        raise SystemExit(f"kitti_from_sim: --sequence {args.sequence!r}: a number, e.g. 00")
    sequence = f"{int(args.sequence):02d}"
    if (args.out / "sequences" / sequence).exists():
        raise SystemExit(f"kitti_from_sim: {args.out / 'sequences' / sequence} exists: pick another OUT or --sequence")
    try:
        settings = load_agent_settings(default_config(args.config), overrides)
        duration_s = parse_duration_s(args.duration)
    except DslpError as e:
        raise SystemExit(f"kitti_from_sim: {e}") from None
    stop = threading.Event()
    restore = on_stop_signals(stop, "sweep")
    t0 = time.monotonic()
    try:
        n = write(settings, args.out, sequence, duration_s, stop)
    except DslpError as e:
        raise SystemExit(f"kitti_from_sim: {e}") from None
    finally:
        restore()
    print(f"wrote {n} sweeps to {args.out / 'sequences' / sequence} in {time.monotonic() - t0:.1f} s; "
          f"run: dslp-agent run --kitti {args.out} --sequence {sequence}")


if __name__ == "__main__":
    main()
