"""What every database a coordinator writes shares: one SQLite file (WAL), written one transaction at
a time, a full disk waited out, its reading opened read-only.

``RunStore`` (a POET run) and the paper's control experiments' store
(``coordinator.experiments.store``) are both built on ``Database``, so that both keep
what a run's file promises: a write that fails leaves the last commit whole, a full
disk never loses computed work, and after each commit the main file alone holds it.
"""

from __future__ import annotations

import contextlib
import logging
import sqlite3
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlite_utils

from coordinator.storage import history
from coordinator.storage.errors import DamagedDatabase, StoreError
from coordinator.storage.files import DiskFullWait, WriterLock, companions, on_read_only_mount

log = logging.getLogger("poet.storage")

SQLITE_HEADER = b"SQLite format 3\x00"
FINGERPRINT_KEY = "rollout_fingerprint"  # meta: the fingerprint every worker of the run must show


def require_file(path: Path) -> None:
    """StoreError unless ``path`` is a file: a database to open is never made by opening it."""
    if path.is_dir():
        raise StoreError(f"{path}: is a folder, not a database")
    if not path.is_file():
        raise StoreError(f"{path}: no such database")


def unreadable(path: Path, error: sqlite3.DatabaseError, kind: str = "POET run database") -> StoreError:
    """Why SQLite could not read ``path``: damage, no SQLite file at all, or no access."""
    code = getattr(error, "sqlite_errorcode", None)
    if code == sqlite3.SQLITE_CANTOPEN:
        return StoreError(f"{path}: cannot open it ({error}; SQLite needs to read its -wal and -shm too)")
    if code is not None and code & 0xFF == sqlite3.SQLITE_READONLY:  # mode=ro: only its -shm is written
        return StoreError(
            f"{path}: cannot read it here: SQLite must write its {path.name}-shm beside it and cannot "
            f"({error}); copy the file, with its -wal, to a folder you can write"
        )
    with open(path, "rb") as file:
        is_sqlite = file.read(len(SQLITE_HEADER)) == SQLITE_HEADER
    if is_sqlite and code in (sqlite3.SQLITE_CORRUPT, sqlite3.SQLITE_NOTADB):
        return DamagedDatabase(path, f"SQLite cannot read it ({error})")
    if is_sqlite and _no_tables(path):
        return _lost_before_first_commit(path)
    return StoreError(f"{path}: not a {kind} ({error})")


def _lost_before_first_commit(path: Path) -> StoreError:
    return StoreError(
        f"{path}: an SQLite file without a single table: a run killed before its first commit, whose "
        f"{path.name}-wal was then lost; nothing of it was kept: remove {path} and start the run again"
    )


def _no_tables(path: Path) -> bool:
    """Whether ``path`` is an SQLite file whose schema is empty (what a first commit never reached)."""
    try:
        with contextlib.closing(sqlite3.connect(read_only_uri(path), uri=True)) as conn:
            return conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0] == 0
    except sqlite3.Error:
        return False


@dataclass(frozen=True)
class DatabaseKind:
    """One of our kinds of database: the marker in its ``meta``, its name in messages, and the
    schema version this release writes (older ones are the store's to upgrade)."""

    magic: str
    name: str
    schema_version: int


def read_schema_version(
    conn: sqlite3.Connection, path: Path, kind: DatabaseKind, others: Iterable[DatabaseKind] = ()
) -> int:
    """The schema version of ``path``; StoreError unless it is a ``kind`` this release reads (a file
    of one of ``others`` is named as that).  SQLite's own errors are the caller's to explain."""
    tables = {name for (name,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if not tables:
        raise _lost_before_first_commit(path)
    query = "SELECT key, value FROM meta WHERE key IN ('magic', 'schema_version')"
    rows = dict(conn.execute(query)) if "meta" in tables else {}
    if rows.get("magic") != kind.magic:
        other = next((other.name for other in others if other.magic == rows.get("magic")), None)
        raise StoreError(
            f"{path}: is a {other}, not a {kind.name}" if other else f"{path}: not a {kind.name} (no marker)"
        )
    text = rows.get("schema_version")
    version = int(text) if isinstance(text, str) and text.isdigit() else 0
    if version < 1:
        raise StoreError(f"{path}: not a {kind.name} (schema version {text!r})")
    if version > kind.schema_version:
        raise StoreError(
            f"{path}: schema version {version} was written by a newer release; this one reads "
            f"version {kind.schema_version} (and upgrades older ones): install the newer release"
        )
    return version


def read_only_uri(path: Path) -> str:
    """A read-only SQLite URI; on a read-only mount ``immutable`` (SQLite cannot make its -shm there)."""
    uri = path.resolve().as_uri() + "?mode=ro"
    if not on_read_only_mount(path.parent):
        return uri
    wal = companions(path)[0]
    if wal.exists() and wal.stat().st_size > 0:
        log.warning(
            "%s is on a read-only mount: its %s is not read (iterations after its last checkpoint)",
            path,
            wal.name,
        )
    return uri + "&immutable=1"


def marker(path: Path) -> str | None:
    """The ``magic`` of ``meta`` in ``path``: which of our databases it is (None for any other file).

    How a command tells a run from an experiment database before opening it as either, so
    that one given in the other's place is refused naming the flag it belongs to.
    """
    if not path.is_file():
        return None
    try:
        with contextlib.closing(sqlite3.connect(read_only_uri(path), uri=True)) as conn:
            row = conn.execute("SELECT value FROM meta WHERE key = 'magic'").fetchone()
    except sqlite3.Error:
        return None
    return None if row is None else row[0]


class Database:
    """One open database file, and the writing discipline its stores share.

    Every write goes through ``_write``: a full disk makes it wait and retry (the data
    stays in memory, nothing is lost) and any other SQLite failure becomes one
    StoreError line.  ``HISTORY`` says what its iterations change, for ``rewind_before``.
    """

    HISTORY: history.History

    def __init__(
        self, path: Path, db: sqlite_utils.Database, readonly: bool, lock: WriterLock | None = None
    ) -> None:
        self.path = path
        self.db = db
        self.readonly = readonly
        self.wait_for_space = True  # False while shutting down: a full disk then fails at once
        self.full_disk_sleep: Callable[[float], None] = time.sleep  # between attempts on a full disk
        self._lock = lock

    def _write(self, action: Callable[[], Any], what: str) -> Any:
        """Run ``action`` (one transaction); wait out a full disk; any other failure is a StoreError."""
        wait = DiskFullWait(self.path, what, sleep=self.full_disk_sleep)
        while True:
            try:
                result = action()
            except sqlite3.Error as error:
                if self.db.conn.in_transaction:
                    self.db.conn.rollback()
                if getattr(error, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL and self.wait_for_space:
                    wait()
                    continue
                raise StoreError(f"{self.path}: cannot write {what} ({error})") from None
            wait.done()
            return result

    @classmethod
    def _create(
        cls,
        path: Path,
        lock: WriterLock | None,
        meta: dict[str, str],
        fill: Callable[[Any], None],
        what: str,
    ) -> Any:
        """A new database file (it must not exist; its lock taken unless given) in WAL mode, written
        in one first transaction: ``fill(store)`` makes its tables and rows, then its ``meta`` rows
        (marker, schema version)."""
        path = Path(path)
        if path.exists():
            raise StoreError(f"{path}: already exists")
        store = cls(path, sqlite_utils.Database(path), readonly=False, lock=lock or WriterLock.acquire(path))

        def write() -> None:
            store.db.enable_wal()
            with store.db.atomic():
                fill(store)
                store.db["meta"].insert_all([{"key": k, "value": v} for k, v in meta.items()], pk="key")

        store._write_first(write, what)
        return store

    def _write_first(self, action: Callable[[], Any], what: str) -> None:
        """A new file's first transaction; if it fails, the half-made file is removed (it would
        block the next start) and the error raised.  A full disk fails at once: nothing is
        computed yet, so there is nothing to wait for."""
        self.wait_for_space = False
        try:
            self._write(action, what)
        except BaseException:
            self.close()
            for file in [self.path, *companions(self.path)]:
                file.unlink(missing_ok=True)
            raise
        self.wait_for_space = True

    def _checkpoint(self, mode: str) -> None:
        """Copy the WAL into the main file (PASSIVE: never waits for readers; TRUNCATE: empties it).

        A checkpoint that fails (a full disk: the main file cannot grow) loses nothing,
        the commits stay in the WAL; the next one catches up.
        """
        try:
            self.db.execute(f"PRAGMA wal_checkpoint({mode})")
        except sqlite3.Error as error:
            log.warning("%s: the WAL is not yet folded into the main file (%s); it is kept", self.path, error)

    def _upsert(self, table: str, rows: list[dict[str, Any]], pk: str) -> None:
        with self.db.atomic():
            self.db[table].upsert_all(rows, pk=pk)

    def record_bans(self, bans: list[dict[str, Any]]) -> None:
        """Keep banned workers (id, host, reason, unix time ``at``): a restarted coordinator refuses them."""
        if bans:
            self._write(lambda: self._upsert("bans", bans, "worker_id"), "the bans")

    def bans(self) -> list[dict[str, Any]]:
        """The banned workers, oldest first (none for an old run made before bans existed)."""
        if "bans" not in self.db.table_names():
            return []
        return list(self.db.query("SELECT * FROM bans ORDER BY at"))

    def rollout_fingerprint(self) -> str | None:
        """The rollout fingerprint the run adopted (None: not yet, or a run made before it was kept)."""
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", [FINGERPRINT_KEY]).fetchone()
        return None if row is None else row[0]

    def record_fingerprint(self, fingerprint: str) -> None:
        """Keep the fingerprint the run adopted: a resumed run admits only workers that show it."""
        if self.rollout_fingerprint() != fingerprint:
            row = {"key": FINGERPRINT_KEY, "value": fingerprint}
            self._write(lambda: self._upsert("meta", [row], "key"), "the rollout fingerprint")

    def _open_history(self) -> None:
        """A writer's tables of contributors and checkpoints, made if the file predates them."""
        self._write(lambda: history.create_history_tables(self.db), "the history tables")

    def _note_contributors(self, iteration: int, contributors: frozenset[str]) -> None:
        """In an iteration's transaction, before its writes (``history.note_contributors``)."""
        if contributors:
            history.note_contributors(self.db, self.HISTORY, iteration, contributors)

    def rewind_before(self, workers: frozenset[str]) -> int | None:
        """Undo every committed iteration from the first one holding a result of ``workers`` on
        (``history``); returns the last iteration kept (-1: none), or None if none held one."""
        first = history.first_iteration(self.db, workers)
        if first is None:
            return None

        def rewind() -> int:
            with self.db.atomic():
                return history.rewind_before(self.db, self.HISTORY, first)

        try:
            kept = self._write(rewind, f"the rewind to before iteration {first}")
        except (LookupError, ValueError) as error:
            raise DamagedDatabase(self.path, str(error)) from None
        self._checkpoint("PASSIVE")
        return kept

    def close(self) -> None:
        """Close; a writer first empties the WAL into the main file (a clean stop leaves one file)."""
        if not self.readonly:
            self._checkpoint("TRUNCATE")
        self.db.close()
        if self._lock is not None:
            self._lock.release()
            self._lock = None
