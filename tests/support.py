"""Helpers the tests share."""

from __future__ import annotations


def private_bus_toml() -> str:
    """A [bus] table on a free loopback port, so a test never meets a running dslp system."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f'[bus]\nhub_endpoint = "tcp/127.0.0.1:{port}"\n'
