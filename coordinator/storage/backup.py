"""A consistent copy of a run's database, taken while its coordinator may be writing it.

SQLite's online backup copies the pages of one read transaction (under WAL it never
blocks the coordinator), so the copy holds exactly some committed iteration. The copy
is written beside its destination, checked like any database a coordinator opens
(structure and every blob's checksum), and only then moved into place: an existing
backup is replaced by a complete, checked one or not at all.
"""

from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from coordinator.storage.errors import StoreError
from coordinator.storage.files import companions
from coordinator.storage.integrity import quick_check, verify_checksums
from coordinator.storage.store import RunStore


@dataclass(frozen=True)
class Backup:
    """What a backup holds."""

    path: Path
    iteration: int | None  # the last committed iteration it holds
    size: int  # bytes
    checked_blobs: int

    def describe(self) -> str:
        held = "no iteration yet" if self.iteration is None else f"iterations up to {self.iteration}"
        return f"wrote {self.path}: {held}, {self.size / 2**20:.1f} MiB, {self.checked_blobs} blobs checked"


def backup(source: Path, out: Path) -> Backup:
    """Copy the run at ``source`` to ``out`` (StoreError, one line, for any problem)."""
    source, out = Path(source), Path(out)
    if not out.parent.is_dir():
        raise StoreError(f"{out}: the folder {out.parent} does not exist")
    if out.exists() and out.resolve() == source.resolve():
        raise StoreError(f"{out}: is the database itself; give another --out")
    temporary = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    store = RunStore.open(source, readonly=True)
    try:
        _copy(store, temporary)
        copy = sqlite3.connect(temporary)
        try:
            quick_check(copy, temporary)
            checked_blobs = verify_checksums(copy, temporary)
            iteration = next(iter(copy.execute("SELECT iteration FROM state WHERE id = 0")), (None,))[0]
        finally:
            copy.close()
        os.replace(temporary, out)
    except sqlite3.Error as error:
        raise StoreError(f"{out}: cannot write the backup ({error})") from None
    except OSError as error:
        raise StoreError(f"{out}: cannot write the backup ({error.strerror or error})") from None
    finally:
        store.close()
        for leftover in [temporary, *companions(temporary)]:
            leftover.unlink(missing_ok=True)
    return Backup(out, iteration, out.stat().st_size, checked_blobs)


def _copy(store: RunStore, temporary: Path) -> None:
    """The pages of one committed state, as a single file (no -wal), with no coordinator marked live."""
    target = sqlite3.connect(temporary)
    try:
        store.db.conn.backup(target)
        target.execute("DELETE FROM live")  # the copy is not running
        target.commit()
        target.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
    finally:
        target.close()
