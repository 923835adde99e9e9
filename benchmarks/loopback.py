"""Loopback endpoints for benchmarks and tests (which only ever use 127.0.0.1)."""

from __future__ import annotations

import socket


def free_endpoint() -> str:
    """A Zenoh endpoint on 127.0.0.1 whose port was free a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"
