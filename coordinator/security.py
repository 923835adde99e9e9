"""The coordinator's side of the run's secret: where it lives, and what workers are told.

A new run's secret is made in memory at start and written to ``<db>.secret`` (mode
0600, never overwritten) only once the router listens, so a start that fails leaves
no file behind.  A resumed run reads it back; a run whose secret file was deleted
gets a new one (that is how a secret is rotated).  ``--secret-file`` (or
``$POET_SECRET`` / ``$POET_SECRET_FILE``, as for workers) uses a secret managed
elsewhere, e.g. a container orchestrator's.
"""

from __future__ import annotations

import logging
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from protocol.credentials import (
    SECRET_ENV_VAR,
    SECRET_FILE_ENV_VAR,
    SecretError,
    new_secret,
    read_secret_file,
    readable_by_others,
    secret_from_environment,
    write_secret_file,
)
from protocol.keys import DEFAULT_NAMESPACE
from protocol.transport import SessionOptions, TlsFiles, is_tls

log = logging.getLogger("poet.coordinator")


def secret_path(db: Path) -> Path:
    """Where a run keeps its secret: beside its database."""
    return db.with_name(db.name + ".secret")


@dataclass
class SecretSource:
    """The run's secret (None with --insecure), where it is kept, and whether it is new."""

    secret: str | None
    path: Path | None
    created: bool = False

    @classmethod
    def choose(cls, db: Path, secret_file: Path | None, insecure: bool) -> SecretSource:
        """--insecure, --secret-file / the environment, else the run's own file (made if missing)."""
        if insecure:
            return cls(None, None)
        given = secret_from_environment(str(secret_file) if secret_file else None)
        if given is not None:
            if secret_file is not None and readable_by_others(secret_file):
                log.warning("the secret file %s is readable by other users: chmod 600 it", secret_file)
            return cls(given, secret_file or _environment_file())
        path = secret_path(db)
        if path.exists():
            if readable_by_others(path):
                log.warning("the secret file %s is readable by other users: chmod 600 it", path)
            return cls(read_secret_file(path), path)
        if db.exists():
            log.warning("%s has no secret file %s: a new secret is made; give it to the workers", db, path)
        return cls(new_secret(), path, created=True)

    def keep(self) -> None:
        """Write a newly made secret to its file (the router is listening by now)."""
        if self.created and self.path is not None:
            try:
                write_secret_file(self.path, self.secret)
            except OSError as error:
                raise SecretError(
                    f"cannot write the run's secret to {self.path}: {error.strerror or error}"
                ) from None


def _environment_file() -> Path | None:
    """The file ``$POET_SECRET_FILE`` names when the secret came from it (an orchestrator's mounted
    secret: workers beside this coordinator find it at the same path), else None."""
    if os.environ.get(SECRET_ENV_VAR) or not os.environ.get(SECRET_FILE_ENV_VAR):
        return None
    return Path(os.environ[SECRET_FILE_ENV_VAR])


def security_summary(options: SessionOptions, verify_fraction: float) -> str:
    """How the run is protected, in a few words (for ``poet status``)."""
    if options.insecure:
        parts = ["INSECURE: no authentication"]
    else:
        parts = ["authenticated"]
    if options.tls.certificate:
        parts.append("mutual TLS" if options.tls.ca else "TLS")
    parts.append(f"verify {verify_fraction:g}" if verify_fraction > 0 else "no verification")
    return ", ".join(parts)


def _reachable_host(listen: str) -> str:
    host = listen.split("/", 1)[1].rsplit(":", 1)[0]
    if host in ("0.0.0.0", "[::]", "::"):
        return socket.getfqdn()
    return host


def worker_command(listen: str, namespace: str, secret: SecretSource, tls: TlsFiles) -> str:
    """The exact ``poet-worker`` command other machines run to join this run."""
    port = listen.rsplit(":", 1)[1]
    scheme = listen.split("/", 1)[0]
    parts = ["poet-worker", "--connect", f"{scheme}/{_reachable_host(listen)}:{port}"]
    if namespace != DEFAULT_NAMESPACE:
        parts += ["--namespace", namespace]
    if secret.secret is None:
        parts.append("--insecure")
    elif secret.path is not None:
        parts += ["--secret-file", str(secret.path.resolve())]
    else:
        parts.append("(with $POET_SECRET set to the run's secret)")
    if is_tls(listen):
        parts += ["--tls-ca", "CA.pem"]
        if tls.ca:
            parts += ["--tls-cert", "WORKER.pem", "--tls-key", "WORKER.key"]
    command = " ".join(parts)
    if _reachable_host(listen) in ("127.0.0.1", "localhost", "[::1]"):
        command += f"  (only on this machine: {listen} is loopback; --listen tcp/0.0.0.0:{port} opens it)"
    return command
