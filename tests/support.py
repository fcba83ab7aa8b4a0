"""Helpers the tests share."""

from __future__ import annotations

import socket


def free_port() -> int:
    """A loopback TCP port nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def private_bus_toml() -> str:
    """A [bus] table on a free loopback port, so a test never meets a running dslp system."""
    return f'[bus]\nhub_endpoint = "tcp/127.0.0.1:{free_port()}"\n'
