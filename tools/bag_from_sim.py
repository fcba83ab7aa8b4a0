"""Write a simulated drive as a ROS 2 bag, for `dslp-agent run --bag OUT`.

    python tools/bag_from_sim.py OUT [--world grid] [--seed 1] [--duration 60s] [--storage mcap] [--config config.toml]

The same config and options as `dslp-agent run` build the same world (`[agent.sim]`). Each frame is
streamed into the bag as it is simulated (agent/sources/rosbag_writer.py): the sweeps on /points as
PointCloud2 with Ouster-style per-point times (`t`, ns), the simulated detector's boxes on /detections
as Detection3DArray, and the lidar mount on /tf_static. The camera is off (a recorded bag has no road
values), and the ground truth and the lanes are left out. Needs the `[ros]` extra.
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
from agent.sources.rosbag_writer import RosbagWriter
from agent.sources.sim.config import default_cache_dir
from agent.sources.sim.source import SimSource
from core.cli_support import on_stop_signals, setup_logging
from core.config import default_config
from core.errors import DslpError

log = logging.getLogger("bag_from_sim")

TIME_FIELD = "t"  # Ouster's per-point time: ns after the header stamp


def write(settings: AgentSettings, out: Path, storage: str, duration_s: float, stop: threading.Event) -> int:
    """Drive `duration_s` of simulated time into the bag OUT; the frames written."""
    sim = settings.agent.sim
    with tempfile.TemporaryDirectory() as tmp:
        source = SimSource(sim, default_cache_dir(sim.cache_dir), gt_dir=Path(tmp) / "gt")
        try:
            with RosbagWriter(out, storage, TIME_FIELD, period_ns=round(1e9 / sim.lidar.rate_hz)) as writer:
                for frame in source:
                    writer.write(frame)
                    if stop.is_set() or frame.stamp_ns * 1e-9 >= duration_s - 1e-9:
                        break
        finally:
            source.close()
    return len(writer)


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path, help="the bag directory to write (must not exist)")
    ap.add_argument("--config", type=Path, help="config.toml (default: ./config.toml if present)")
    ap.add_argument("--world", help="as dslp-agent run --world (default: [agent.sim] world)")
    ap.add_argument("--seed", type=int, help="simulation seed (default: [agent.sim] seed)")
    ap.add_argument("--duration", default="60s", help="simulated time to drive, e.g. 30s, 5m (default: 60s)")
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                    help="the ROS 2 bag's storage plugin (default: mcap)")
    ap.add_argument("--verbose", "-v", action="store_true")
    args = ap.parse_args()
    setup_logging(args.verbose)
    overrides = {k: v for k, v in {"agent.sim.world": args.world, "agent.sim.seed": args.seed,
                                   "agent.sim.pace": "lockstep",
                                   # a bag carries no camera values, so the simulator renders none (and its
                                   # drive is the one of `dslp-agent run --set agent.sim.camera.enabled=false`)
                                   "agent.sim.camera.enabled": False}.items() if v is not None}
    if args.out.exists():
        raise SystemExit(f"bag_from_sim: {args.out} exists: pick another OUT")
    try:
        settings = load_agent_settings(default_config(args.config), overrides)
        duration_s = parse_duration_s(args.duration)
    except DslpError as e:
        raise SystemExit(f"bag_from_sim: {e}") from None
    stop = threading.Event()
    restore = on_stop_signals(stop, "frame")
    t0 = time.monotonic()
    try:
        n = write(settings, args.out, args.storage, duration_s, stop)
    except DslpError as e:
        raise SystemExit(f"bag_from_sim: {e}") from None
    finally:
        restore()
    print(f"wrote {n} frames to {args.out} in {time.monotonic() - t0:.1f} s; run: dslp-agent run --bag {args.out}")


if __name__ == "__main__":
    main()
