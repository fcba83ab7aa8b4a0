"""zenoh configs for a fleet across machines: mutual TLS on every link, and access control at the hub router.

Every process holds a certificate of the fleet's CA whose common name is its identity: a robot's id
("r1"), "learner", or the hub's name. The hub is a zenoh router (the replay daemon's session, say)
that only speaks TLS and checks every message a remote sends against its rules: a robot may publish
and serve only under its own keys (`dslp/<robot>/**`, `dslp/replay/samples/<robot>`) and may read the
shared ones (weights announcements and bytes, liveliness, replay stats); a learner may publish the
weights. Robots and learners are zenoh clients of the hub, so all their traffic passes its rules
(peers would link directly, past them). docs/security.md shows the files and how to make the certs.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

_ALL = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query"]
_ASK = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]  # from the remote
_ANSWER = ["put", "delete", "reply", "liveliness_token"]  # to the remote
# "@adv" chunks are verbatim, which no "**" matches: the advanced publisher's cache and liveliness live there
_WEIGHT_KEYS = ["dslp/model/**", "dslp/world_model/**", "dslp/model/**/@adv/**", "dslp/world_model/**/@adv/**"]
_SHARED = [*_WEIGHT_KEYS, "dslp/alive/**", "dslp/replay/stats"]
_DECLARE = ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"]  # interest, no data
_WEIGHTS = [*_WEIGHT_KEYS, "dslp/alive/learner/**"]


def robot_keys(robot: str) -> list[str]:
    """The key expressions only `robot` may publish, serve and subscribe under."""
    return [f"dslp/{robot}/**", f"dslp/replay/samples/{robot}", f"dslp/replay/ack/{robot}"]


def fleet_acl(robots: Sequence[str], learners: Sequence[str] = ("learner",)) -> dict[str, Any]:
    """The hub's `access_control` section: deny by default, each robot its own keys, everyone the shared reads."""
    rules = [
        {"id": "read shared (ask)", "permission": "allow", "flows": ["ingress"], "messages": _ASK,
         "key_exprs": _SHARED},
        {"id": "read shared (answer)", "permission": "allow", "flows": ["egress"], "messages": _ANSWER,
         "key_exprs": _SHARED},
        # where the hub's processes listen (the daemon on dslp/replay/samples/**): a client sends only where
        # someone does, and telling it carries no data
        {"id": "hub interest", "permission": "allow", "flows": ["egress"], "messages": _DECLARE,
         "key_exprs": ["dslp/**"]},
        {"id": "publish weights", "permission": "allow", "flows": ["ingress", "egress"], "messages": _ALL,
         "key_exprs": _WEIGHTS},
        {"id": "read robots", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "put", "query", "reply"], "key_exprs": ["dslp/*/status", "dslp/*/field"]},
    ]
    subjects = [{"id": "everyone", "cert_common_names": [*robots, *learners]},
                {"id": "learners", "cert_common_names": list(learners)}]
    policies = [{"rules": ["read shared (ask)", "read shared (answer)", "hub interest"], "subjects": ["everyone"]},
                {"rules": ["publish weights", "read robots"], "subjects": ["learners"]}]
    for robot in robots:
        rules.append({"id": f"own {robot}", "permission": "allow", "flows": ["ingress", "egress"], "messages": _ALL,
                      "key_exprs": robot_keys(robot)})
        subjects.append({"id": f"robot {robot}", "cert_common_names": [robot]})
        policies.append({"rules": [f"own {robot}"], "subjects": [f"robot {robot}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _tls(ca: Path, cert: Path, key: Path) -> dict[str, Any]:
    return {"protocols": ["tls"], "tls": {
        "root_ca_certificate": str(ca), "enable_mtls": True, "verify_name_on_connect": True,
        "listen_certificate": str(cert), "listen_private_key": str(key),
        "connect_certificate": str(cert), "connect_private_key": str(key)}}


def hub_config(listen: Sequence[str], ca: Path, cert: Path, key: Path, robots: Sequence[str],
               learners: Sequence[str] = ("learner",)) -> dict[str, Any]:
    """The hub router's zenoh config: TLS only, listening on `listen` ("tls/host:7447"), the fleet's rules."""
    return {"mode": "router", "listen": {"endpoints": list(listen)}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}}, "timestamping": {"enabled": True},
            "transport": {"link": _tls(ca, cert, key)}, "access_control": fleet_acl(robots, learners)}


def member_config(connect: Sequence[str], ca: Path, cert: Path, key: Path) -> dict[str, Any]:
    """A robot's or learner's zenoh config: a TLS client of the hub at `connect`, with its own certificate."""
    return {"mode": "client", "connect": {"endpoints": list(connect)}, "scouting": {"multicast": {"enabled": False}},
            "timestamping": {"enabled": True}, "transport": {"link": _tls(ca, cert, key)}}
