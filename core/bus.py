"""Opening the zenoh session every dslp process shares, from `[bus]` (docs/libraries.md §1).

On one machine the processes are peers on loopback with multicast scouting off. The first process
to start listens on `hub_endpoint`; later ones find it taken, connect to it, and listen on an
ephemeral loopback port so that gossip (which rides existing sessions) can link them directly. A hub
port held by another user's process, or by one that is no zenoh peer, is refused instead of joined.
Across machines a full zenoh JSON5 file (`zenoh_config_file`) with TLS and access control
(core/bus_acl.py, docs/security.md) replaces that; `require_secure_bus` refuses anything less.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import time
from pathlib import Path

import zenoh

from core.config import BusConfig
from core.errors import ConfigError

log = logging.getLogger(__name__)

_EPHEMERAL = "tcp/127.0.0.1:0"
_HUB_WAIT_S = 2.0  # how long a process that found the hub taken waits to see a zenoh peer behind it
_LISTEN = "0A"  # TCP_LISTEN in /proc/net/tcp


def zenoh_config(cfg: BusConfig, *, listen: list[str], connect: list[str]) -> zenoh.Config:
    """A zenoh config from `[bus]` with explicit endpoints."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", "true")  # keep on: peers do not forward (docs/libraries.md §1)
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("timestamping/enabled", "true")  # advanced publishers need it (docs/libraries.md §1)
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
    _refuse_foreign_owner(cfg.hub_endpoint)
    session = zenoh.open(zenoh_config(cfg, listen=listen, connect=[cfg.hub_endpoint, *cfg.connect]))
    deadline = time.monotonic() + _HUB_WAIT_S
    while not list(session.info.peers_zid()):
        if time.monotonic() > deadline:
            session.close()
            raise ConfigError(f"[bus] hub_endpoint {cfg.hub_endpoint} is held by a process that is no zenoh peer "
                              f"(none answered within {_HUB_WAIT_S} s): stop it, or set [bus] hub_endpoint to a "
                              "free port")
        time.sleep(0.02)
    return session


def _refuse_foreign_owner(endpoint: str) -> None:
    """ConfigError when another user's process listens on the hub's TCP port (Linux /proc; elsewhere no check)."""
    uid = listener_uid(endpoint)
    if uid is not None and uid != os.getuid():
        raise ConfigError(f"[bus] hub_endpoint {endpoint} is held by a process of user id {uid}, not this user's "
                          f"({os.getuid()}): joining it would hand this bus to them; set [bus] hub_endpoint to a "
                          "free port")


def listener_uid(endpoint: str) -> int | None:
    """The user id owning the listening TCP socket of `endpoint` ("tcp/127.0.0.1:7447"), None when unknown."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto != "tcp" or not port.isdigit():
        return None
    want = f"{int(port):04X}"
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if len(cols) > 7 and cols[3] == _LISTEN and cols[1].rsplit(":", 1)[1] == want:
                return int(cols[7])
    return None


SECURE_PROTOCOLS = frozenset({"tls", "quic", "unixsock-stream"})  # links that authenticate, or stay on the host


def reaches_beyond_loopback(cfg: BusConfig) -> list[str]:
    """What lets the bus reach past this machine: endpoints not on loopback, multicast scouting (those of the
    zenoh config file when [bus] names one); empty when every process can only be local."""
    if cfg.zenoh_config_file:
        conf = _zenoh_file(cfg.zenoh_config_file)
        mode = _json(conf, "mode") or "peer"
        ends = [*_per_mode(_json(conf, "connect/endpoints"), mode), *_per_mode(_json(conf, "listen/endpoints"), mode)]
        multicast = _json(conf, "scouting/multicast/enabled") is not False  # zenoh's default is on
    else:
        ends, multicast = [cfg.hub_endpoint, *cfg.listen, *cfg.connect], cfg.multicast_scouting
    return [e for e in ends if e and not _is_loopback(e)] + (["multicast scouting"] if multicast else [])


def require_secure_bus(cfg: BusConfig, key: bytes | None, key_env: str) -> None:
    """ConfigError unless a bus that reaches beyond loopback has signed weights and a zenoh config file whose
    links are all TLS (or QUIC), with access control where it listens (docs/security.md). Otherwise any peer
    could make the robot run its weights, or publish as another robot."""
    reach = reaches_beyond_loopback(cfg)
    if not reach:
        return
    where = f"[bus] reaches beyond this machine ({', '.join(reach)})"
    if key is None:
        raise ConfigError(f"{where} but ${key_env} is unset: set {key_env} to the learner's weights HMAC key, "
                          "or keep [bus] on loopback")
    if not cfg.zenoh_config_file:
        raise ConfigError(f"{where} on plain TCP: name a zenoh config with TLS and access control in [bus] "
                          "zenoh_config_file (docs/security.md), or keep [bus] on loopback")
    conf = _zenoh_file(cfg.zenoh_config_file)
    protocols = _json(conf, "transport/link/protocols")
    if not protocols or not set(protocols) <= SECURE_PROTOCOLS:
        raise ConfigError(f"{where}: {cfg.zenoh_config_file} must set transport.link.protocols to TLS or QUIC "
                          f"only, not {protocols or 'every protocol'} (docs/security.md)")
    if _per_mode(_json(conf, "listen/endpoints"), _json(conf, "mode") or "peer") and \
            _json(conf, "access_control/enabled") is not True:
        raise ConfigError(f"{where}: {cfg.zenoh_config_file} listens without access_control enabled: any robot "
                          "could publish under another's keys (docs/security.md)")


def _zenoh_file(path: str) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as e:
        raise ConfigError(f"[bus] zenoh_config_file {path}: {e}") from None


def _json(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def _per_mode(value, mode: str) -> list[str]:
    """Endpoints given as a list, or per mode ({"router": [...], "peer": [...]})."""
    return list(value.get(mode, [])) if isinstance(value, dict) else list(value or [])


def _is_loopback(endpoint: str) -> bool:
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = address.rpartition(":")[0].strip("[]") or address
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False
