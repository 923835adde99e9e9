"""Going back to before a banned worker's first result: who contributed when, and checkpoints.

A remote worker's results are committed once verification vouches for them, and a
liar can pass checks for a while before one catches it. Once it is banned, none of
its results may stay, so each database keeps, beside its state:

- ``contributors``: every remote worker whose results an iteration used, with the
  first iteration that did (service data: not in the state digest);
- ``checkpoints``: the rows that iterations change in place, as they were just before
  an iteration in which some worker contributed for the first time.

``rewind_before`` puts the state back to the checkpoint before the banned workers'
first iteration, deletes every row appended since, and the run recomputes from there
with honest workers, ending as the honest run would. Checkpoints are made only when a
new worker id first contributes (workers joining), and at most ``MAX_CHECKPOINTS`` are
kept: dropping one makes a rewind start earlier, never wrong.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import msgpack
import sqlite_utils

from coordinator.storage.integrity import checksum

MAX_CHECKPOINTS = 16
CONTRIBUTORS = "contributors"
CHECKPOINTS = "checkpoints"
HISTORY_TABLES = (CONTRIBUTORS, CHECKPOINTS)


@dataclass(frozen=True)
class InPlace:
    """A table whose rows iterations change in place: the rows a checkpoint copies (``kept``, a
    WHERE clause) and the rows a restore deletes before putting the copies back (``replaced``)."""

    table: str
    kept: str = "1"
    replaced: str = "1"


@dataclass(frozen=True)
class History:
    """What a database's iterations change: tables changed in place (restored in this order), and
    tables they append to, each with the column holding the iteration a row belongs to."""

    in_place: tuple[InPlace, ...]
    appended: dict[str, str]


def create_history_tables(db: sqlite_utils.Database) -> None:
    """The two tables, made when a writer opens a database that predates them (none: nothing to undo)."""
    db[CONTRIBUTORS].create({"worker_id": str, "first_iteration": int}, pk="worker_id", if_not_exists=True)
    db[CHECKPOINTS].create(
        {"iteration": int, "rows": bytes, "rows_crc": int}, pk="iteration", if_not_exists=True
    )


def note_contributors(
    db: sqlite_utils.Database, history: History, iteration: int, workers: Iterable[str]
) -> None:
    """Inside an iteration's transaction, before its writes: record workers contributing for the
    first time, with a checkpoint of the state they found (``iteration - 1``) if none exists."""
    known = {row[0] for row in db.execute(f"SELECT worker_id FROM {CONTRIBUTORS}")}
    new = sorted(set(workers) - known)
    if not new:
        return
    before = iteration - 1
    if db.execute(f"SELECT 1 FROM {CHECKPOINTS} WHERE iteration = ?", [before]).fetchone() is None:
        rows = msgpack.packb(_copies(db, history))
        db.execute(f"INSERT INTO {CHECKPOINTS} VALUES (?, ?, ?)", [before, rows, checksum(rows)])
        _prune(db)
    db.conn.executemany(f"INSERT INTO {CONTRIBUTORS} VALUES (?, ?)", [(worker, iteration) for worker in new])


def first_iteration(db: sqlite_utils.Database, workers: Iterable[str]) -> int | None:
    """The first committed iteration holding a result of any of ``workers`` (None: none does)."""
    workers = sorted(set(workers))
    if not workers or CONTRIBUTORS not in db.table_names():
        return None
    marks = ", ".join("?" * len(workers))
    row = db.execute(
        f"SELECT MIN(first_iteration) FROM {CONTRIBUTORS} WHERE worker_id IN ({marks})", workers
    ).fetchone()
    return row[0]


def rewind_before(db: sqlite_utils.Database, history: History, first: int) -> int:
    """Inside a transaction: put the state back to the latest checkpoint before iteration ``first``
    and delete what came after it; returns the checkpoint's iteration (the last one kept)."""
    row = db.execute(
        f"SELECT iteration, rows, rows_crc FROM {CHECKPOINTS} WHERE iteration < ? ORDER BY iteration DESC "
        "LIMIT 1",
        [first],
    ).fetchone()
    if row is None:
        raise LookupError(f"no checkpoint before iteration {first}")
    kept, rows, crc = row
    if checksum(rows) != crc:
        raise ValueError(f"the checkpoint of iteration {kept} fails its checksum")
    copies = msgpack.unpackb(rows)
    for table, column in history.appended.items():
        db.execute(f"DELETE FROM {table} WHERE {column} > ?", [kept])
    for spec in history.in_place:
        columns, values = copies[spec.table]
        db.execute(f"DELETE FROM {spec.table} WHERE {spec.replaced}")
        if values:
            names, marks = ", ".join(columns), ", ".join("?" * len(columns))
            db.conn.executemany(f"INSERT INTO {spec.table} ({names}) VALUES ({marks})", values)
    db.execute(f"DELETE FROM {CHECKPOINTS} WHERE iteration > ?", [kept])
    db.execute(f"DELETE FROM {CONTRIBUTORS} WHERE first_iteration > ?", [kept])
    return kept


def _copies(db: sqlite_utils.Database, history: History) -> dict[str, tuple[list[str], list[list]]]:
    copies = {}
    for spec in history.in_place:
        cursor = db.execute(f"SELECT * FROM {spec.table} WHERE {spec.kept}")
        copies[spec.table] = ([d[0] for d in cursor.description], [list(r) for r in cursor.fetchall()])
    return copies


def _prune(db: sqlite_utils.Database) -> None:
    """Beyond ``MAX_CHECKPOINTS``, drop the one closest after its predecessor, never the oldest nor
    the newest: those left stay spread over the run."""
    iterations = [row[0] for row in db.execute(f"SELECT iteration FROM {CHECKPOINTS} ORDER BY iteration")]
    while len(iterations) > max(MAX_CHECKPOINTS, 2):
        gaps = [(iterations[i] - iterations[i - 1], i) for i in range(1, len(iterations) - 1)]
        _, index = min(gaps)
        db.execute(f"DELETE FROM {CHECKPOINTS} WHERE iteration = ?", [iterations.pop(index)])
