"""Opening the zenoh session every dslp process shares, from `[bus]` (LIBRARIES.md section 1).

On one machine the processes are peers on loopback with multicast scouting off. The first process
to start listens on `hub_endpoint`; later ones find it taken, connect to it, and listen on an
ephemeral loopback port so that gossip (which rides existing sessions) can link them directly.
Across machines, `mode = "client"` with `connect` naming zenoh routers, or a full zenoh JSON5 file
(`zenoh_config_file`, e.g. with TLS), replaces that.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import zenoh

from core.config import BusConfig
from core.errors import ConfigError

log = logging.getLogger(__name__)

_EPHEMERAL = "tcp/127.0.0.1:0"


def zenoh_config(cfg: BusConfig, *, listen: list[str], connect: list[str]) -> zenoh.Config:
    """A zenoh config from `[bus]` with explicit endpoints."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", "true")  # keep on: peers do not forward (LIBRARIES.md 1)
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("timestamping/enabled", "true")  # advanced publishers need it (LIBRARIES.md 1)
    return conf


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open the process's zenoh session as `[bus]` says."""
    zenoh.init_log_from_env_or("error")
    if cfg.zenoh_config_file:
        path = Path(cfg.zenoh_config_file)
        try:
            return zenoh.open(zenoh.Config.from_file(str(path)))
        except zenoh.ZError as e:
            raise ConfigError(f"[bus] zenoh_config_file {path}: {e}") from None
    if cfg.mode != "peer" or not cfg.hub_endpoint:
        return zenoh.open(zenoh_config(cfg, listen=list(cfg.listen), connect=list(cfg.connect)))
    try:
        session = zenoh.open(zenoh_config(cfg, listen=[cfg.hub_endpoint, *cfg.listen], connect=list(cfg.connect)))
        log.info("zenoh: listening on hub %s", cfg.hub_endpoint)
        return session
    except zenoh.ZError as e:
        if "Address already in use" not in str(e):
            raise ConfigError(f"[bus] cannot open zenoh on {cfg.hub_endpoint}: {e}") from None
    listen = list(cfg.listen) or [_EPHEMERAL]
    log.info("zenoh: hub %s is taken, connecting to it", cfg.hub_endpoint)
    return zenoh.open(zenoh_config(cfg, listen=listen, connect=[cfg.hub_endpoint, *cfg.connect]))
