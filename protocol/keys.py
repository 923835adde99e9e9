"""Zenoh key expressions of one run; every key lives under the run's namespace.

Two runs on one network never cross as long as their namespaces differ.
"""

from __future__ import annotations

import re

from protocol.errors import PoetError

DEFAULT_NAMESPACE = "poet/default"
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]+$")


class NamespaceError(PoetError, ValueError):
    """A namespace that is not '/'-separated segments of letters, digits, '_', '-' and '.'."""


def check_namespace(namespace: str) -> str:
    """A namespace: '/'-separated segments of letters, digits, '_', '-' and '.'."""
    if not isinstance(namespace, str) or not namespace:
        raise NamespaceError(f"namespace: expected a non-empty string, got {namespace!r}")
    bad = [segment for segment in namespace.split("/") if not _SEGMENT.match(segment)]
    if bad:
        raise NamespaceError(
            f"namespace {namespace!r}: segment {bad[0]!r} may only hold letters, digits, '_', '-' and '.'"
        )
    return namespace


def info_key(namespace: str) -> str:
    """Queryable: the run's protocol version and noise table definition."""
    return f"{namespace}/info"


def hello_key(namespace: str) -> str:
    """Queryable: a worker's hello, accepted or refused."""
    return f"{namespace}/hello"


def work_key(namespace: str) -> str:
    """Queryable: results in, the next job batch out (long poll)."""
    return f"{namespace}/work"


def params_key(namespace: str) -> str:
    """Queryable: controller parameters by content hash."""
    return f"{namespace}/params"


def worker_token_key(namespace: str, worker_id: str) -> str:
    """Liveliness token of one worker process."""
    return f"{namespace}/workers/{worker_id}"


def workers_pattern(namespace: str) -> str:
    """Liveliness pattern matching every worker of the run."""
    return f"{namespace}/workers/*"
