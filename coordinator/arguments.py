"""Argument types the command lines share (``poet-coordinator`` and ``poet``): each refuses a
wrong value in argparse's one line, naming the flag, before anything is opened."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

SQLITE_INTEGER_MAX = 2**63 - 1  # the largest integer SQLite stores (ids and iterations are looked up there)


def whole_number(minimum: int, maximum: int = SQLITE_INTEGER_MAX) -> Callable[[str], int]:
    """An argparse type: an integer from ``minimum`` to ``maximum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        if value > maximum:
            raise argparse.ArgumentTypeError(f"expected an integer <= {maximum}, got {text!r}")
        return value

    return parse


def path(text: str) -> Path:
    """An argparse type: a path, which may not be empty (``Path("")`` would mean the current folder)."""
    if not text:
        raise argparse.ArgumentTypeError("an empty path: give a file or folder name")
    return Path(text)
