"""What the analysis commands share: their one error type and how they write files.

A run itself is read through ``coordinator.storage.reader.RunReader`` (one consistent,
read-only snapshot, typed records, its agents).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from protocol.errors import PoetError


class AnalysisError(PoetError):
    """A bad input (a wrong file, an unusable output path, conflicting flags); the message says which."""


def check_output(path: Path, suffixes: tuple[str, ...], what: str) -> Path:
    """``path`` if it names a file with one of ``suffixes`` in an existing folder; else why not."""
    if path.suffix.lower() not in suffixes:
        allowed = " or ".join(suffixes)
        raise AnalysisError(f"{path}: {what} is written as {allowed} only (got {path.suffix or 'no suffix'})")
    if not path.parent.is_dir():
        raise AnalysisError(f"{path}: {path.parent} is not an existing folder")
    if path.is_dir():
        raise AnalysisError(f"{path}: is a folder")
    return path


def write_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """Run ``write`` on a temporary file beside ``path``, then move it into place.

    A failed or interrupted write never leaves a truncated file under the real name.
    """
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(temporary)
        os.replace(temporary, path)
    except OSError as error:
        raise AnalysisError(f"{path}: cannot write ({error.strerror or error})") from None
    finally:
        temporary.unlink(missing_ok=True)
