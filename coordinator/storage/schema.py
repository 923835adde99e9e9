"""The database's tables, its schema version, and the upgrades from older versions.

Each release reads exactly ``SCHEMA_VERSION``. A database from an older release is
upgraded when a coordinator opens it: first a consistent copy is written beside it
(``<db>.schema-<old>.backup``), then every step runs in one transaction, so a failed or
interrupted upgrade leaves the database as it was. A database from a newer release is
refused, naming both versions.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from pathlib import Path

import sqlite_utils

from coordinator.storage.database import DatabaseKind, marker
from coordinator.storage.history import create_history_tables
from coordinator.storage.integrity import CHECKSUMMED, checksum

SCHEMA_VERSION = 2  # 2: a CRC32 column beside every blob
MAGIC = "poet-zenoh run database"
RUN_DATABASE = DatabaseKind(MAGIC, "POET run database", SCHEMA_VERSION)


def is_run_database(path: Path) -> bool:
    """Whether ``path`` is marked as a POET run database (False for any other file, no error)."""
    return marker(Path(path)) == MAGIC


def create_tables(db: sqlite_utils.Database) -> None:
    """Every table of a new database, at ``SCHEMA_VERSION``."""
    db["meta"].create({"key": str, "value": str}, pk="key")
    db["state"].create(
        {"id": int, "iteration": int, "rng_state": str, "next_env_id": int, "rng_crc": int}, pk="id"
    )
    db["environments"].create(
        {
            "env_id": int,
            "encoding": str,
            "seed": int,
            "parent_id": int,
            "created_iteration": int,
            "archived_iteration": int,
            "novelty": float,
        },
        pk="env_id",
    )
    db["pairs"].create(
        {
            "env_id": int,
            "theta": bytes,
            "optimizer": bytes,
            "updated_iteration": int,
            "theta_crc": int,
            "optimizer_crc": int,
        },
        pk="env_id",
    )
    db["scores"].create(
        {"iteration": int, "env_id": int, "score": float, "steps": int, "reached_end": int},
        pk=("iteration", "env_id"),
    )
    db["children"].create(
        {
            "iteration": int,
            "child": int,
            "parent_id": int,
            "encoding": str,
            "seed": int,
            "fate": str,
            "parent_score": float,
            "novelty": float,
            "transfer_score": float,
            "env_id": int,
        },
        pk=("iteration", "child"),
    )
    db["transfers"].create(
        {
            "iteration": int,
            "attempt": int,
            "source_id": int,
            "target_id": int,
            "child": int,
            "kind": str,
            "score": float,
            "target_score": float,
            "accepted": int,
        },
        pk=("iteration", "attempt"),
    )
    db["snapshots"].create(
        {"env_id": int, "iteration": int, "theta": bytes, "theta_crc": int}, pk=("env_id", "iteration")
    )
    db["iteration_log"].create(
        {
            "iteration": int,
            "finished_at": float,
            "seconds": float,
            "episodes": int,
            "env_steps": int,
            "workers": int,
            "processes": int,
        },
        pk="iteration",
    )
    _create_service_tables(db)
    create_history_tables(db)


def _create_service_tables(db: sqlite_utils.Database) -> None:
    """Service data (not POET state): live status and bans; version 1 databases may lack them."""
    db["live"].create(
        {
            "id": int,
            "updated_at": float,
            "workers": int,
            "processes": int,
            "listen": str,
            "security": str,
            "counters": str,
        },
        pk="id",
        if_not_exists=True,
    )
    for column in ("security", "counters"):
        if column not in db["live"].columns_dict:
            db["live"].add_column(column, str)
    create_bans_table(db)


def create_bans_table(db: sqlite_utils.Database) -> None:
    """Banned workers (id, host, reason, unix time ``at``), kept so that a restarted coordinator,
    of a run or of an experiment, still refuses them."""
    db["bans"].create(
        {"worker_id": str, "host": str, "reason": str, "at": float}, pk="worker_id", if_not_exists=True
    )


def _add_checksums(db: sqlite_utils.Database) -> None:
    """Version 1 -> 2: a CRC32 column beside every blob, filled from the blobs as they are."""
    _create_service_tables(db)
    for table, (keys, columns) in CHECKSUMMED.items():
        key_columns = [key.strip() for key in keys.split(",")]
        for value_column, checksum_column in columns:
            db.execute(f"ALTER TABLE {table} ADD COLUMN {checksum_column} INTEGER")
            where = " AND ".join(f"{key} = ?" for key in key_columns)
            rows = list(db.execute(f"SELECT {', '.join(key_columns)}, {value_column} FROM {table}"))
            db.conn.executemany(
                f"UPDATE {table} SET {checksum_column} = ? WHERE {where}",
                [(checksum(row[-1]), *row[:-1]) for row in rows],
            )


UPGRADES: dict[int, Callable[[sqlite_utils.Database], None]] = {1: _add_checksums}


def upgrade(db: sqlite_utils.Database, path: Path, version: int) -> Path:
    """Bring a version ``version`` database to ``SCHEMA_VERSION``; returns the backup's path."""
    backup = backup_copy(db, path, version)
    with db.atomic():
        for step in range(version, SCHEMA_VERSION):
            UPGRADES[step](db)
        db["meta"].upsert({"key": "schema_version", "value": str(SCHEMA_VERSION)}, pk="key")
    return backup


def backup_copy(db: sqlite_utils.Database, path: Path, version: int) -> Path:
    """A consistent copy of ``db`` (at ``path``, schema ``version``) beside it, before an upgrade:
    ``<db>.schema-<version>.backup``, never over an earlier one (a run's and an experiment's)."""
    backup = _free_name(path.with_name(f"{path.name}.schema-{version}.backup"))
    target = sqlite3.connect(backup)
    try:
        db.conn.backup(target)
    finally:
        target.close()
    return backup


def _free_name(path: Path) -> Path:
    """``path``, or ``path.2``, ``path.3``, ...: an earlier backup is never overwritten."""
    candidate, n = path, 1
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}.{n}")
    return candidate
