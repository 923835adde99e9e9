"""Checks that a run's database is whole: SQLite's page check and a CRC32 beside every blob.

``PRAGMA quick_check`` finds damaged pages and b-trees (a truncated file, a torn
write), but not changed bytes inside a value: a stored theta with 64 zeroed bytes is a
valid page. So each blob that a run resumes from or that analysis replays (parameters,
optimizer states, the generator state, snapshots) is stored with the CRC32 of its
bytes, and every read of one checks it.
"""

from __future__ import annotations

import sqlite3
import zlib
from collections.abc import Mapping
from pathlib import Path

from coordinator.storage.errors import DamagedDatabase

# table -> (the columns naming a row, [(value column, its checksum column)])
Checksummed = tuple[str, list[tuple[str, str]]]
CHECKSUMMED: dict[str, Checksummed] = {
    "state": ("id", [("rng_state", "rng_crc")]),
    "pairs": ("env_id", [("theta", "theta_crc"), ("optimizer", "optimizer_crc")]),
    "snapshots": ("env_id, iteration", [("theta", "theta_crc")]),
}


def checksum(value: bytes | str) -> int:
    """CRC32 of a stored value (text as its UTF-8 bytes)."""
    return zlib.crc32(value.encode() if isinstance(value, str) else bytes(value))


def checked(
    path: Path, table: str, row: dict, column: str, checksummed: Mapping[str, Checksummed] = CHECKSUMMED
) -> bytes | str:
    """``row[column]`` after checking it against its stored checksum (else DamagedDatabase).

    ``checksummed`` describes the database's tables (a POET run's by default)."""
    checksum_column = dict(checksummed[table][1])[column]
    value = row[column]
    if value is None or checksum(value) != row[checksum_column]:
        keys = ", ".join(f"{key.strip()} {row[key.strip()]}" for key in checksummed[table][0].split(","))
        raise DamagedDatabase(path, f"{table}.{column} of the row with {keys} fails its checksum")
    return value


def quick_check(conn: sqlite3.Connection, path: Path) -> None:
    """The file's length against its pages, then SQLite's structural check of every page.

    quick_check is integrity_check without index contents: seconds for a gigabyte. It
    does not read overflow pages' contents, so a file cut short inside a blob passes it;
    the length check catches that at once. SQLite errors while reading (a file too
    damaged to check) are the caller's to explain.
    """
    page_size = conn.execute("PRAGMA page_size").fetchone()[0]
    pages = conn.execute("PRAGMA page_count").fetchone()[0]
    size = path.stat().st_size
    if size % page_size:
        raise DamagedDatabase(
            path, f"it is {size} bytes, not a whole number of its {page_size}-byte pages (cut short?)"
        )
    wal = path.with_name(path.name + "-wal")
    if size < pages * page_size and not (wal.exists() and wal.stat().st_size > 0):
        raise DamagedDatabase(path, f"it holds {size // page_size} of its {pages} pages (cut short?)")
    problems = [row[0] for row in conn.execute("PRAGMA quick_check(3)")]
    if problems != ["ok"]:
        raise DamagedDatabase(
            path, "SQLite's check reports " + "; ".join(p.replace("\n", " ") for p in problems)
        )


def verify_checksums(conn: sqlite3.Connection, path: Path) -> int:
    """Check every checksummed blob of the database; returns how many were checked."""
    conn.row_factory = sqlite3.Row
    try:
        checked_values = 0
        for table, (_, columns) in CHECKSUMMED.items():
            for row in conn.execute(f"SELECT * FROM {table}"):
                for column, _ in columns:
                    checked(path, table, dict(row), column)
                    checked_values += 1
        return checked_values
    finally:
        conn.row_factory = None
