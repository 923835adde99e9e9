"""What can be wrong with a run's database, each as one line for the user."""

from __future__ import annotations

from pathlib import Path

from protocol.errors import PoetError


class StoreError(PoetError, RuntimeError):
    """A database that cannot be used for this run; the message says why."""


class DamagedDatabase(StoreError):
    """A database whose structure or stored bytes are damaged: refused, never resumed or written."""

    def __init__(self, path: Path, what: str) -> None:
        super().__init__(
            f"{path}: damaged: {what}. It is left as it is: restore a copy made by `poet backup` "
            f"(or salvage what is readable with `sqlite3 {path} .recover`)"
        )
