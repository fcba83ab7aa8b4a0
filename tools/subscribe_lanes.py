"""Print (or save) a robot's live lane graphs: the minimal zenoh subscriber a user copies.

    python tools/subscribe_lanes.py --robot r1 [--map] [--save DIR] [--hub tcp/127.0.0.1:7447]

Each message on `dslp/<robot>/lane_graph` (or `lane_map` with --map) is GeoJSON text in the
run's world frame: directed LineStrings with properties id, successors, nll_per_m, model_version.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.bus import zenoh_config  # noqa: E402
from core.config import BusConfig  # noqa: E402
from replay.schema import LANE_GRAPH, LANE_MAP, key  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Subscribe until Ctrl-C (or --count messages); print a line per graph, optionally save each one."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="r1")
    ap.add_argument("--map", action="store_true", help="the global lane map instead of the local graph")
    ap.add_argument("--hub", default=BusConfig().hub_endpoint, help="zenoh endpoint of the running agent")
    ap.add_argument("--save", type=Path, help="write each message to DIR/<n>.geojson")
    ap.add_argument("--count", type=int, default=0, help="stop after this many messages (0 = never)")
    args = ap.parse_args(argv)
    topic = key(LANE_MAP if args.map else LANE_GRAPH, robot=args.robot)
    conf = zenoh_config(BusConfig(hub_endpoint=args.hub), listen=[], connect=[args.hub])
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(topic, zenoh.handlers.RingChannel(4))
        print(f"listening on {topic} via {args.hub}")
        n = bad = 0
        try:
            while args.count == 0 or n < args.count:
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.05)
                    continue
                try:
                    text = sample.payload.to_bytes().decode()
                    features = json.loads(text)["features"]
                    versions = sorted({f["properties"]["model_version"] for f in features})
                except (ValueError, KeyError, TypeError) as e:  # counted and dropped; the next one may be fine
                    bad += 1
                    print(f"{time.strftime('%H:%M:%S')} dropped a malformed message ({bad} so far): {e}")
                    continue
                print(f"{time.strftime('%H:%M:%S')} {len(features)} lanes, model {versions or '-'}")
                if args.save:
                    (args.save / f"{n:06d}.geojson").write_text(text)
                n += 1
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
