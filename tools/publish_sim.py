"""Play the simulated world onto the sensor keys, as a robot would: the other end is `[agent] source = "zenoh"`.

    python tools/publish_sim.py [--config config.toml] [--world grid] [--seed 1] [--pace lockstep] [--duration 30s]

The same config and options as `dslp-agent run` build the same world (`[agent.sim]`, `[agent] robot_id`,
`[bus]`). Per frame it puts a `Detections` record (boxes and the frame's `SimTruth`) on
`dslp/<robot>/sensors/detections`, then the `Sweep` on `.../sensors/lidar`; it declares the liveliness
token `.../sensors/alive` for as long as it plays and serves the ground-truth lanes on `.../sim/lanes`.
`--gt-dir DIR` also writes gt/ (poses.tum, lanes.geojson, drivable.geojson) there.

Pacing: "realtime" publishes at the lidar rate whether or not anybody listens, like a robot (zenoh drops
what a slow network cannot carry). "lockstep" waits for the agent: it starts once the agent announces
itself on `.../sensors/taken`, keeps at most `--window` frames ahead of what the agent took, and at the
end waits until the agent has taken every frame, so nothing is dropped and a run is deterministic
(the zenoh-source run equals the in-process run on the same seed).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from agent.cli import parse_duration_s
from agent.config import AgentSettings, load_agent_settings
from agent.sources.sim.config import default_cache_dir
from agent.sources.sim.groundtruth import lanes_geojson
from agent.sources.sim.source import SimSource
from agent.sources.zenoh import lidar_mount
from core.bus import open_session
from core.cli_support import on_stop_signals, setup_logging
from core.config import default_config
from core.errors import DslpError
from replay.codec import encode
from replay.schema import SENSORS_ALIVE, SENSORS_DETECTIONS, SENSORS_LIDAR, SENSORS_TAKEN, SIM_LANES, Detections, key

log = logging.getLogger("publish_sim")


class Taken:
    """How many frames the agent has taken, from its `.../sensors/taken` announcements (lockstep)."""

    def __init__(self, session: zenoh.Session, robot_id: str) -> None:
        self._cond = threading.Condition()
        self.frames = -1  # -1: no agent heard yet
        self._sub = session.declare_subscriber(key(SENSORS_TAKEN, robot=robot_id), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            frames = int(json.loads(sample.payload.to_string())["frames"])
        except (ValueError, KeyError, TypeError):
            return
        with self._cond:
            self.frames = max(self.frames, frames)
            self._cond.notify_all()

    def wait(self, at_least: int, timeout_s: float, stop: threading.Event) -> bool:
        """Wait until the agent has taken `at_least` frames (0: is listening); False on timeout or stop."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.frames < at_least and not stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.2))
        return not stop.is_set()


def mount_mismatch(source: SimSource, settings: AgentSettings) -> bool:
    """Whether the agent's `[agent.zenoh_source]` lidar mount in this config differs from the simulated one."""
    return not np.allclose(lidar_mount(settings.agent.zenoh_source), source.T_base_lidar, atol=1e-9)


def play(settings: AgentSettings, gt_dir: Path, duration_s: float | None, window: int, wait_agent_s: float,
         stop: threading.Event) -> int:
    """Publish frames until `duration_s` of sensor time, a signal or (lockstep) the agent's absence; frames sent."""
    sim, robot = settings.agent.sim, settings.agent.robot_id
    lockstep = sim.pace == "lockstep"
    source = SimSource(sim, default_cache_dir(sim.cache_dir), gt_dir=gt_dir)
    if mount_mismatch(source, settings):
        log.warning("the sim's lidar mount is %s: give the agent the same [agent.zenoh_source] lidar_mount_*",
                    source.T_base_lidar[:3, 3].tolist())
    lanes = json.dumps(lanes_geojson(source.net, source.T_world_net, decimals=None))  # exact: floats round-trip
    session = open_session(settings.bus)
    sent = 0
    try:
        queryable = session.declare_queryable(key(SIM_LANES, robot=robot), lambda q: q.reply(q.key_expr, lanes),
                                              complete=True)
        congestion = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
        raw = zenoh.Encoding.APPLICATION_OCTET_STREAM
        lidar = session.declare_publisher(key(SENSORS_LIDAR, robot=robot), encoding=raw, congestion_control=congestion)
        boxes = session.declare_publisher(key(SENSORS_DETECTIONS, robot=robot), encoding=raw,
                                          congestion_control=congestion)
        taken = Taken(session, robot) if lockstep else None
        token = session.liveliness().declare_token(key(SENSORS_ALIVE, robot=robot))
        log.info("world %s, seed %d, %s: publishing on %s", source.world.name, sim.seed, sim.pace,
                 key(SENSORS_LIDAR, robot=robot))
        for frame in source:
            # lockstep: at most `window` frames ahead of the agent (the first waits for the agent to appear)
            if taken is not None and not taken.wait(max(sent - window + 1, 0), wait_agent_s, stop):
                break
            boxes.put(encode(Detections(frame.stamp_ns, frame.detections, frame.truth)))
            lidar.put(encode(frame.sweep))  # after its detections, so the agent pairs it at once
            sent += 1
            if stop.is_set() or (duration_s is not None and frame.stamp_ns * 1e-9 >= duration_s - 1e-9):
                break
        if taken is not None and not stop.is_set() and not taken.wait(sent, wait_agent_s, stop):
            log.warning("the agent took %d of %d frames within %g s", taken.frames, sent, wait_agent_s)
        token.undeclare()
        queryable.undeclare()
    finally:
        session.close()
        source.close()
    return sent


def main() -> None:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, help="config.toml (default: ./config.toml if present)")
    ap.add_argument("--world", help="as dslp-agent run --world (default: [agent.sim] world)")
    ap.add_argument("--seed", type=int, help="simulation seed (default: [agent.sim] seed)")
    ap.add_argument("--pace", choices=("realtime", "lockstep"), help="default: [agent.sim] pace")
    ap.add_argument("--duration", help="simulated time to play, e.g. 30s (default: until Ctrl-C)")
    ap.add_argument("--window", type=int, default=2, help="lockstep: frames published ahead of the agent")
    ap.add_argument("--wait-agent-s", type=float, default=120.0, help="lockstep: how long to wait for the agent")
    ap.add_argument("--gt-dir", type=Path, help="also write the ground truth (gt/) here")
    ap.add_argument("--verbose", "-v", action="store_true")
    args = ap.parse_args()
    setup_logging(args.verbose)
    overrides = {k: v for k, v in {"agent.sim.world": args.world, "agent.sim.seed": args.seed,
                                   "agent.sim.pace": args.pace}.items() if v is not None}
    try:
        settings = load_agent_settings(default_config(args.config), overrides)
        duration_s = parse_duration_s(args.duration) if args.duration else None
    except DslpError as e:
        raise SystemExit(f"publish_sim: {e}") from None
    stop = threading.Event()
    restore = on_stop_signals(stop, "frame")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        sent = play(settings, args.gt_dir or Path(tmp) / "gt", duration_s, max(args.window, 1), args.wait_agent_s,
                    stop)
    restore()
    print(f"published {sent} frames in {time.monotonic() - t0:.1f} s")


if __name__ == "__main__":
    main()
