"""Zenoh session settings shared by the coordinator (router) and the workers (clients).

No separate router program: the coordinator's session is the router.  Multicast
scouting is off everywhere (endpoints are explicit), and the link lease is short so
a frozen or vanished peer is noticed within a few seconds.

What a session needs besides its endpoints is a ``SessionOptions``: the run's secret
(Zenoh's user/password authentication; ``None`` only with ``--insecure``), TLS files
for ``tls/`` endpoints, and a user's own Zenoh configuration file (JSON5) for any
other setting.  The project's settings are applied on top of the user's file; a key
the file sets to something else is a ``TransportError`` naming it, never silently
overridden.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import zenoh

from protocol.credentials import COORDINATOR_USER, WORKER_USER
from protocol.errors import PoetError

LINK_LEASE_MS = 3000
# Short: open() blocks in native code, deaf to SIGTERM, for up to this long.
CONNECT_TIMEOUT_MS = 1000
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})$")
_UNIX_ENDPOINT = re.compile(r"^unixsock-stream/(/[A-Za-z0-9_.\-/]+)$")


class EndpointError(PoetError, ValueError):
    """A Zenoh endpoint that is not of the form ``tcp/host:port``."""


class TransportError(PoetError, ValueError):
    """Session settings that cannot work (missing TLS files, a conflicting Zenoh file)."""


def check_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` if it looks like ``tcp/host:port`` (port 1-65535) or a unix socket, else raise."""
    if isinstance(endpoint, str) and _UNIX_ENDPOINT.match(endpoint):
        return endpoint
    match = _ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if not match or not 0 < int(match.group(3)) < 65536:
        raise EndpointError(
            f"endpoint {endpoint!r} is not of the form tcp/HOST:PORT or tls/HOST:PORT (PORT 1-65535)"
        )
    return endpoint


def is_tls(endpoint: str) -> bool:
    return endpoint.startswith(("tls/", "quic/"))


@dataclass(frozen=True)
class TlsFiles:
    """PEM files: this side's certificate and key, and the CA that signed the other side's."""

    certificate: str | None = None
    key: str | None = None
    ca: str | None = None

    def __bool__(self) -> bool:
        return any((self.certificate, self.key, self.ca))

    def check(self) -> TlsFiles:
        """Every given file readable, certificate and key given together; else TransportError."""
        if bool(self.certificate) != bool(self.key):
            raise TransportError("--tls-cert and --tls-key go together: give both or neither")
        for flag, path in (("--tls-cert", self.certificate), ("--tls-key", self.key), ("--tls-ca", self.ca)):
            if path and not os.access(path, os.R_OK):
                what = "no such file" if not os.path.exists(path) else "not readable"
                raise TransportError(f"{flag} {path}: {what}")
            if path and b"-----BEGIN" not in _head(path):
                raise TransportError(f"{flag} {path}: not a PEM file")
        return self


@dataclass(frozen=True)
class SessionOptions:
    """How a session authenticates and what else it is configured with (picklable)."""

    secret: str | None
    tls: TlsFiles = field(default_factory=TlsFiles)
    zenoh_config: str | None = None

    @property
    def insecure(self) -> bool:
        return self.secret is None


Settings = list[tuple[str, object]]


def _base_settings(mode: str) -> Settings:
    """Settings of every session, either side.

    Shared memory off: with it on, the router takes a counter of a fixed shared segment
    for every session it accepts, and refused every session after about 350 of them
    ("No available SHM counters"; measured with ``benchmarks.worker_scaling``, 500
    stand-ins on loopback: 352 admitted, 500 in 5 s without); our messages are small, so
    copying them costs nothing worth a host-local channel that bypasses the router.
    """
    return [
        ("mode", mode),
        ("scouting/multicast/enabled", False),
        ("transport/link/tx/lease", LINK_LEASE_MS),
        ("transport/shared_memory/enabled", False),
    ]


def load_user_config(path: str | None) -> zenoh.Config:
    """The user's Zenoh configuration file, or the defaults; TransportError if it is not valid."""
    if path is None:
        return zenoh.Config()
    if not os.path.isfile(path):
        raise TransportError(f"--zenoh-config {path}: no such file")
    try:
        return zenoh.Config.from_file(path)
    except (zenoh.ZError, ValueError, OSError) as error:
        raise TransportError(
            f"--zenoh-config {path}: not a valid Zenoh configuration ({zenoh_text(error)})"
        ) from None


def build_config(settings: Settings, user_file: str | None) -> zenoh.Config:
    """The user's file (or defaults) with the project's settings on top; a conflict is an error."""
    config, defaults = load_user_config(user_file), zenoh.Config()
    for key, value in settings:
        ours = json.dumps(value)
        if user_file is not None:
            theirs = config.get_json(key)
            if theirs != defaults.get_json(key) and json.loads(theirs) != value:
                raise TransportError(
                    f"--zenoh-config {user_file}: it sets {key} to {theirs}, which poet sets to {ours}; "
                    "remove it from the file (poet's own flags set it)"
                )
        config.insert_json5(key, ours)
    return config


def client_settings(connect: str, options: SessionOptions) -> Settings:
    """A worker's session: a client of the router at ``connect``, reconnecting by itself."""
    settings = _base_settings("client") + [
        ("connect/endpoints", [check_endpoint(connect)]),
        ("connect/timeout_ms", CONNECT_TIMEOUT_MS),
        ("connect/retry", {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}),
    ]
    if options.secret is not None:
        settings.append(("transport/auth/usrpwd", {"user": WORKER_USER, "password": options.secret}))
    tls = options.tls
    if is_tls(connect) and not tls.ca:
        raise TransportError(
            f"--connect {connect}: a tls/ endpoint needs --tls-ca (the CA of the coordinator's certificate)"
        )
    if tls and not is_tls(connect):
        raise TransportError(
            f"--connect {connect}: TLS files are given, but the endpoint is not tls/HOST:PORT"
        )
    if tls.ca:
        settings.append(("transport/link/tls/root_ca_certificate", tls.ca))
    if tls.certificate:  # mutual TLS: this worker proves itself with its certificate
        settings += [
            ("transport/link/tls/enable_mtls", True),
            ("transport/link/tls/connect_certificate", tls.certificate),
            ("transport/link/tls/connect_private_key", tls.key),
        ]
    return settings


def client_config(connect: str, options: SessionOptions) -> zenoh.Config:
    return build_config(client_settings(connect, options), options.zenoh_config)


def router_settings(
    listen: Sequence[str], options: SessionOptions, dictionary_file: str | None, max_sessions: int
) -> Settings:
    """The coordinator's session: a router listening on ``listen`` (access control is added by the caller)."""
    settings = _base_settings("router") + [
        ("listen/endpoints", [check_endpoint(endpoint) for endpoint in listen]),
        ("transport/unicast/max_sessions", max_sessions),
    ]
    if options.secret is not None:
        usrpwd = {"user": COORDINATOR_USER, "password": options.secret, "dictionary_file": dictionary_file}
        settings.append(("transport/auth/usrpwd", usrpwd))
    tls = options.tls
    tls_endpoints = [endpoint for endpoint in listen if is_tls(endpoint)]
    if tls_endpoints and not tls.certificate:
        raise TransportError(f"--listen {tls_endpoints[0]}: a tls/ endpoint needs --tls-cert and --tls-key")
    if tls and not tls_endpoints:
        raise TransportError("TLS files are given, but no --listen endpoint is tls/HOST:PORT")
    if tls.certificate:
        settings += [
            ("transport/link/tls/listen_certificate", tls.certificate),
            ("transport/link/tls/listen_private_key", tls.key),
        ]
    if tls.ca:  # mutual TLS: every worker must show a certificate signed by this CA
        settings += [
            ("transport/link/tls/root_ca_certificate", tls.ca),
            ("transport/link/tls/enable_mtls", True),
        ]
    return settings


def _head(path: str, size: int = 4096) -> bytes:
    with open(path, "rb") as file:
        return file.read(size)


def zenoh_text(error: Exception) -> str:
    """A Zenoh error without its Rust source location."""
    return re.sub(r"\s+at /\S+:\d+\.?$", "", str(error)).strip()
