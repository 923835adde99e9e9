"""A consistent copy of a run's database, taken while its coordinator may be writing it.

SQLite's online backup copies the pages of one read transaction (under WAL it never
blocks the coordinator), so the copy holds exactly some committed iteration. The copy
is written beside its destination, checked like any database a coordinator opens
(structure and every blob's checksum), and only then moved into place: an existing
backup is replaced by a complete, checked one or not at all.

An existing destination is replaced only if it is an earlier backup of the same run:
a POET run database with the run's id (made with the run, kept by its copies; for a run
older than ids, an iteration log that is the start of the run's own: each iteration's
wall-clock finishing time, which no other run shares) and no iteration beyond the run's.
Anything else there (another run, a copy that went on further by itself, an experiment
database, any other file) is refused and left as it is, and so is a destination with
SQLite's -wal, -shm or -journal beside it, which SQLite would read as part of the new copy.
"""

from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from coordinator.storage.errors import StoreError
from coordinator.storage.files import companions
from coordinator.storage.integrity import quick_check, verify_checksums
from coordinator.storage.schema import MAGIC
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


REFUSED = "choose another --out or remove it"


def backup(source: Path, out: Path) -> Backup:
    """Copy the run at ``source`` to ``out`` (StoreError, one line, for any problem)."""
    source, out = Path(source), Path(out)
    if out.name in ("", "..") or out.is_dir():
        raise StoreError(f"{out}: is a folder; give the file to write")
    if not out.parent.is_dir():
        raise StoreError(f"{out}: the folder {out.parent} does not exist")
    if out.exists() and out.resolve() == source.resolve():
        raise StoreError(f"{out}: is the database itself; give another --out")
    for companion in _sqlite_files_beside(out):
        if companion.exists():
            raise StoreError(
                f"{companion}: exists beside {out}, and SQLite would read it as part of the new copy: "
                "choose another --out"
            )
    temporary = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    store = RunStore.open(source, readonly=True)
    try:
        if out.exists():
            _check_earlier_backup(store, out)
        _copy(store, temporary)
        copy = sqlite3.connect(temporary)
        try:  # the copy holds the source's pages and bytes: what is damaged is the source
            quick_check(copy, source)
            checked_blobs = verify_checksums(copy, source)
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
        for leftover in [temporary, *_sqlite_files_beside(temporary)]:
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


def _sqlite_files_beside(path: Path) -> list[Path]:
    """The files SQLite reads with ``path`` when it opens it: its log, shared memory and journal."""
    return [*companions(path), path.with_name(path.name + "-journal")]


def _check_earlier_backup(store: RunStore, out: Path) -> None:
    """StoreError unless ``out`` is an earlier backup of ``store``'s run (replacing it loses nothing
    that the run does not hold)."""
    if not out.is_file():
        raise StoreError(f"{out}: exists and is not a file: {REFUSED}")
    try:  # immutable: no -shm or -journal made beside it (none is there: see backup)
        copy = sqlite3.connect(out.resolve().as_uri() + "?mode=ro&immutable=1", uri=True)
        try:
            magic = copy.execute("SELECT value FROM meta WHERE key = 'magic'").fetchone()
            reason = "not a POET run database" if magic != (MAGIC,) else _not_earlier(store.db.conn, copy)
        finally:
            copy.close()
    except sqlite3.Error as error:
        reason = f"not a POET run database: {error}"
    if reason:
        raise StoreError(f"{out}: exists and is not an earlier backup of this run ({reason}): {REFUSED}")


def _not_earlier(ours: sqlite3.Connection, theirs: sqlite3.Connection) -> str | None:
    """Why the run database ``theirs`` is not an earlier copy of the run ``ours`` (None: it is one).
    The iteration logs are read only for runs made before run ids."""
    (our_id, our_iteration), (their_id, their_iteration) = _identity(ours), _identity(theirs)
    if our_id is not None and their_id is not None:
        if our_id != their_id:
            return "it is another run's"
    else:
        their_log = _log(theirs)
        if not their_log:
            return "it is older than run ids and has no iteration logged that would tell whose run it is"
        our_log = _log(ours)
        if any(our_log.get(iteration) != row for iteration, row in their_log.items()):
            return "it is older than run ids and its iteration log is another run's, or it went on by itself"
    if their_iteration is not None and (our_iteration is None or their_iteration > our_iteration):
        return f"it holds iterations up to {their_iteration}, later than the run's"
    return None


def _identity(conn: sqlite3.Connection) -> tuple[str | None, int | None]:
    """A run database's run id (None for runs made before ids) and its iteration counter."""
    run_id = conn.execute("SELECT value FROM meta WHERE key = 'run_id'").fetchone()
    state = conn.execute("SELECT iteration FROM state WHERE id = 0").fetchone()
    return None if run_id is None else run_id[0], None if state is None else state[0]


def _log(conn: sqlite3.Connection) -> dict[int, tuple]:
    """Its iteration log: (iteration, finishing time, seconds) by iteration."""
    rows = conn.execute("SELECT iteration, finished_at, seconds FROM iteration_log ORDER BY iteration")
    return {row[0]: tuple(row) for row in rows}
