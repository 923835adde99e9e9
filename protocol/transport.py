"""Zenoh session settings shared by the coordinator (router) and the workers (clients).

No separate router program: the coordinator's session is the router.  Multicast
scouting is off everywhere (endpoints are explicit), and the link lease is short so
a frozen or vanished peer is noticed within a few seconds.
"""

from __future__ import annotations

import json
import re

import zenoh

LINK_LEASE_MS = 3000
# Short: open() blocks in native code, deaf to SIGTERM, for up to this long.
CONNECT_TIMEOUT_MS = 1000
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})$")


class EndpointError(ValueError):
    """A Zenoh endpoint that is not of the form ``tcp/host:port``."""


def check_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` if it looks like ``tcp/host:port`` (port 1-65535), else raise."""
    match = _ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if not match or not 0 < int(match.group(3)) < 65536:
        raise EndpointError(f"endpoint {endpoint!r} is not of the form tcp/HOST:PORT (PORT 1-65535)")
    return endpoint


def _base_config(mode: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(LINK_LEASE_MS))
    return config


def router_config(listen: str) -> zenoh.Config:
    """The coordinator's session: a router listening on ``listen``."""
    config = _base_config("router")
    config.insert_json5("listen/endpoints", json.dumps([check_endpoint(listen)]))
    return config


def client_config(connect: str) -> zenoh.Config:
    """A worker's session: a client of the router at ``connect``, reconnecting by itself."""
    config = _base_config("client")
    config.insert_json5("connect/endpoints", json.dumps([check_endpoint(connect)]))
    config.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    retry = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
    config.insert_json5("connect/retry", json.dumps(retry))
    return config
