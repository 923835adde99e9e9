"""The run's secret: how it is made, stored, read, and used to prove who answers.

A run's secret is the password of Zenoh's user/password authentication: without it a
client cannot open a session with the coordinator at all.  It is also the key of the
proof a coordinator attaches to its hello replies (an HMAC over the worker's nonce
and the reply), so that a worker acts on a refusal only when it comes from a
coordinator that knows the run's secret, never from whoever answered first.

A new run's secret is 256 random bits in hex, written next to the database in a file
only its owner can read (``<db>.secret``, mode 0600).  Workers get it from a file
(``--secret-file``, or ``$POET_SECRET_FILE``) or from ``$POET_SECRET`` itself
(containers); local workers get it from the coordinator's environment.
"""

from __future__ import annotations

import argparse
import hmac
import os
import re
import secrets
import stat
from hashlib import sha256
from pathlib import Path

from protocol.errors import PoetError

WORKER_USER = "poet-worker"
COORDINATOR_USER = "poet-coordinator"
SECRET_ENV_VAR = "POET_SECRET"
SECRET_FILE_ENV_VAR = "POET_SECRET_FILE"
LOCAL_KEY_ENV_VAR = "POET_LOCAL_KEY"
SECRET_BYTES = 32
MIN_SECRET_CHARS = 22  # 128 bits in base64; 32 in hex
MAX_SECRET_CHARS = 256
# Zenoh's password dictionary is 'user:password' lines: no ':' and no whitespace.
_SECRET_TEXT = re.compile(r"^[A-Za-z0-9_+/=.\-]+$")


class SecretError(PoetError, ValueError):
    """A secret that is missing, unreadable or malformed; the text names the source."""


class NoSecretFlag(argparse.Action):
    """``--secret``: refused without repeating its value (a command line is visible to every user)."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        parser.error(
            f"{option_string}: a secret is never given on the command line (other users can read it in "
            "the process list): give --secret-file PATH"
        )


def new_secret() -> str:
    """A fresh run secret: 256 random bits as hex."""
    return secrets.token_hex(SECRET_BYTES)


def check_secret(text: str, source: str) -> str:
    """``text`` as a secret (surrounding whitespace removed), or SecretError naming ``source``."""
    secret = text.strip()
    if not MIN_SECRET_CHARS <= len(secret) <= MAX_SECRET_CHARS:
        raise SecretError(
            f"{source}: a secret has {MIN_SECRET_CHARS} to {MAX_SECRET_CHARS} characters, "
            f"this one {len(secret)}"
        )
    if not _SECRET_TEXT.match(secret):
        raise SecretError(f"{source}: a secret may only hold letters, digits and '_+/=.-'")
    return secret


def read_secret_file(path: Path) -> str:
    """The secret in a file; SecretError if it cannot be read or is not a secret."""
    try:
        text = Path(path).read_text(encoding="ascii")
    except FileNotFoundError:
        raise SecretError(f"secret file {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise SecretError(
            f"secret file {path}: cannot read it ({getattr(error, 'strerror', None) or error})"
        ) from None
    return check_secret(text, f"secret file {path}")


def readable_by_others(path: Path) -> bool:
    """Whether group or others may read the file (a secret should be its owner's alone)."""
    return bool(Path(path).stat().st_mode & (stat.S_IRGRP | stat.S_IROTH))


def write_secret_file(path: Path, secret: str) -> None:
    """Create ``path`` holding ``secret``, readable by its owner only; never overwrites.

    A write that fails (a full disk) removes the file again: an empty secret file would
    make the next start fail on it.
    """
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(descriptor, "w", encoding="ascii") as file:
            file.write(secret + "\n")
            file.flush()
            os.fsync(file.fileno())
    except OSError:
        path.unlink(missing_ok=True)
        raise


def secret_from_environment(secret_file: str | None, environ: dict[str, str] | None = None) -> str | None:
    """A worker's secret: ``--secret-file``, else ``$POET_SECRET``, else ``$POET_SECRET_FILE``."""
    environ = os.environ if environ is None else environ
    if secret_file:
        return read_secret_file(Path(secret_file))
    if environ.get(SECRET_ENV_VAR):
        return check_secret(environ[SECRET_ENV_VAR], f"${SECRET_ENV_VAR}")
    if environ.get(SECRET_FILE_ENV_VAR):
        return read_secret_file(Path(environ[SECRET_FILE_ENV_VAR]))
    return None


def reply_proof(secret: str, *fields: object) -> str:
    """HMAC-SHA256 of the fields under the secret: proves the sender knows the secret."""
    text = "\x1f".join(str(field) for field in fields)
    return hmac.new(secret.encode(), text.encode(), sha256).hexdigest()


def same_text(a: str, b: str) -> bool:
    """Constant-time comparison of two keys (no timing hint about a wrong one)."""
    return hmac.compare_digest(a.encode(), b.encode())
