"""A POET run's whole state in one SQLite file (WAL), one transaction per iteration.

Everything needed to continue a run and to analyse it lives here: the config, every
environment ever admitted (encoding, seed, parent, iterations created and archived,
novelty at admission), every pair's current parameters and optimizer state, every
active pair's score at every iteration, every child considered with its fate, every
transfer attempt, the coordinator's random generator, the iteration counter, and
parameter snapshots (each the agent whose score is recorded at that iteration).
``commit_iteration`` writes one iteration atomically, so a coordinator killed at any
moment resumes from the last committed iteration and computes exactly what the
uninterrupted run would have.

Readers (``poet status``, reports) open the file read-only; WAL keeps them from ever
blocking the coordinator's writes.  Wall-clock and service data (``iteration_log``,
``live``, ``bans``) is kept apart so that ``state_digest`` covers exactly the POET
state: a run whose lying worker was caught and banned ends with an honest run's digest.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sqlite3
import time
import uuid
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import sqlite_utils

from coordinator.algorithm.es import OptimizerState, OptimizerStateError
from coordinator.algorithm.state import (
    ChildOutcome,
    IterationRecord,
    Pair,
    RunState,
    Score,
    TransferCandidate,
)
from coordinator.config import PoetConfig
from coordinator.storage.database import (
    FINGERPRINT_KEY,
    Database,
    read_only_uri,
    read_schema_version,
    require_file,
    unreadable,
)
from coordinator.storage.errors import DamagedDatabase, StoreError
from coordinator.storage.files import FileState, WriterLock, file_state
from coordinator.storage.history import History, InPlace
from coordinator.storage.integrity import CHECKSUMMED, checked, checksum, quick_check, verify_checksums
from coordinator.storage.schema import MAGIC, RUN_DATABASE, SCHEMA_VERSION, create_tables, upgrade
from protocol.encoding import EnvEncoding

log = logging.getLogger("poet.storage")

# Tables hashed by state_digest, each with the columns that order its rows.
STATE_TABLES = {
    "meta": "key",
    "state": "id",
    "environments": "env_id",
    "pairs": "env_id",
    "scores": "iteration, env_id",
    "children": "iteration, child",
    "transfers": "iteration, attempt",
    "snapshots": "env_id, iteration",
}
# Rows of those tables that are not state: the run id names the run (a rerun has another), and the
# rollout fingerprint says which kind of host computed it.
STATE_ROWS = {"meta": f"key NOT IN ('run_id', '{FINGERPRINT_KEY}')"}
_ARCHIVED = "SELECT env_id FROM environments WHERE archived_iteration IS NOT NULL"
# What an iteration changes: the state row, environments (admitted, archived) and the active pairs in
# place (an archived pair never changes again), and the rest by appending rows of its iteration.
RUN_HISTORY = History(
    in_place=(
        InPlace("state"),
        InPlace("environments"),
        InPlace("pairs", kept=f"env_id NOT IN ({_ARCHIVED})", replaced=f"env_id NOT IN ({_ARCHIVED})"),
    ),
    appended={
        table: "iteration" for table in ("scores", "children", "transfers", "snapshots", "iteration_log")
    },
)


def encoding_json(encoding: EnvEncoding) -> str:
    return json.dumps(encoding.to_dict(), sort_keys=True)


def _theta_blob(theta: np.ndarray) -> bytes:
    return np.asarray(theta, dtype="<f8").tobytes()


def _score_row(score: Score) -> dict[str, Any]:
    return {**asdict(score), "reached_end": int(score.reached_end)}


def _child_row(child: ChildOutcome) -> dict[str, Any]:
    row = asdict(child)
    return {**row, "encoding": encoding_json(child.encoding), "fate": child.fate.value}


def _transfer_row(candidate: TransferCandidate) -> dict[str, Any]:
    return {**asdict(candidate), "kind": candidate.kind.value, "accepted": int(candidate.accepted)}


class RunStore(Database):
    """Read and write one run's database (writes go through ``Database._write``).

    After each committed iteration the WAL is folded into the main
    file, so the main file alone holds every committed iteration (a lost or
    un-copied ``-wal`` costs nothing).
    """

    HISTORY = RUN_HISTORY

    # ------------------------------------------------------------ opening

    @classmethod
    def create(cls, path: Path, config: PoetConfig, lock: WriterLock | None = None) -> RunStore:
        """A new database for a run with ``config``; the file must not exist."""
        meta = {"magic": MAGIC, "schema_version": str(SCHEMA_VERSION), "config": config.to_json()}
        meta["run_id"] = uuid.uuid4().hex  # which run a backup is of (its copies and restores keep it)
        return cls._create(path, lock, meta, lambda store: create_tables(store.db), "the new run")

    @classmethod
    def open(
        cls,
        path: Path,
        readonly: bool = False,
        lock: WriterLock | None = None,
        before_resume: bool = False,
        checked_as: FileState | None = None,
    ) -> RunStore:
        """An existing POET database, checked whole; refused (and left untouched) if it is not.

        Read-only, it must have this release's schema; ``before_resume`` (a coordinator's
        first look, before it starts anything) also takes an older one, to read its config
        and bans before the upgrade, and checks every blob of a current one. For writing,
        it is upgraded from an older schema (after a backup copy) and every blob is checked,
        unless ``checked_as`` (the ``file_state`` in which a ``before_resume`` look checked
        it) says that nothing has written to it since: a resume checks its database once.
        """
        path = Path(path)
        require_file(path)
        unchanged = not readonly and checked_as is not None and checked_as == file_state(path)
        version = cls._check(path, structure=not unchanged)
        if readonly:
            if version < SCHEMA_VERSION and not before_resume:
                raise StoreError(
                    f"{path}: schema version {version} is from an older release; resume it once with "
                    f"poet-coordinator, which upgrades it to version {SCHEMA_VERSION} after a backup copy"
                )
            conn = sqlite3.connect(read_only_uri(path), uri=True, check_same_thread=False)
            if before_resume and version == SCHEMA_VERSION:
                try:
                    verify_checksums(conn, path)
                except BaseException:
                    conn.close()
                    raise
            return cls(path, sqlite_utils.Database(conn), readonly=True)
        store = cls(path, sqlite_utils.Database(path), readonly=False, lock=lock or WriterLock.acquire(path))
        store.wait_for_space = False  # nothing is computed yet (and an upgrade is not retried)
        try:
            store._write(store.db.enable_wal, "the journal mode")
            if version < SCHEMA_VERSION:
                backup = store._write(lambda: upgrade(store.db, path, version), "the schema upgrade")
                log.warning(
                    "%s: upgraded schema %d -> %d; the old database is kept in %s",
                    path,
                    version,
                    SCHEMA_VERSION,
                    backup,
                )
            if not unchanged or version < SCHEMA_VERSION:  # an older schema had no checksums to check
                verify_checksums(store.db.conn, path)
            store._open_history()
        except BaseException:
            store.close()
            raise
        store.wait_for_space = True
        return store

    @staticmethod
    def _check(path: Path, structure: bool = True) -> int:
        """The schema version, once SQLite's structural check passed (read-only; nothing written)."""
        try:
            conn = sqlite3.connect(read_only_uri(path), uri=True)
            try:
                version = read_schema_version(conn, path, RUN_DATABASE)
                if structure:
                    quick_check(conn, path)
                return version
            finally:
                conn.close()
        except sqlite3.DatabaseError as error:
            raise unreadable(path, error) from None

    # ------------------------------------------------------------ reading

    @property
    def config(self) -> PoetConfig:
        return PoetConfig.from_json(self.config_json)

    @property
    def config_json(self) -> str:
        """The config as stored (it may predate settings: ``config.settings_added_since``)."""
        return self.db["meta"].get("config")["value"]

    def last_iteration(self) -> int | None:
        """The last committed iteration, or None before the first."""
        rows = list(self.db.query("SELECT iteration FROM state WHERE id = 0"))
        return rows[0]["iteration"] if rows else None

    def checked(self, table: str, row: dict, column: str) -> Any:
        """A blob of ``row`` (read from ``table``, with its checksum column) after checking it."""
        return checked(self.path, table, row, column)

    def load_state(self) -> RunState | None:
        """The state after the last committed iteration, or None if none was committed."""
        rows = list(self.db.query("SELECT * FROM state WHERE id = 0"))
        if not rows:
            return None
        row = rows[0]
        params = {r["env_id"]: r for r in self.db.query("SELECT * FROM pairs")}
        pairs = [
            self._pair(env, params[env["env_id"]])
            for env in self.db.query("SELECT * FROM environments ORDER BY env_id")
        ]
        rng_state = json.loads(self.checked("state", row, "rng_state"))
        return RunState(row["iteration"] + 1, rng_state, row["next_env_id"], pairs)

    def _pair(self, env: dict, params: dict) -> Pair:
        try:
            optimizer = OptimizerState.from_bytes(self.checked("pairs", params, "optimizer"))
        except OptimizerStateError as error:
            raise DamagedDatabase(self.path, f"the optimizer state of env {env['env_id']}: {error}") from None
        return Pair(
            env_id=env["env_id"],
            encoding=EnvEncoding.from_dict(json.loads(env["encoding"])),
            seed=env["seed"],
            parent_id=env["parent_id"],
            created_iteration=env["created_iteration"],
            theta=np.frombuffer(self.checked("pairs", params, "theta"), dtype="<f8").copy(),
            optimizer=optimizer,
            novelty=env["novelty"],
            archived_iteration=env["archived_iteration"],
        )

    # ------------------------------------------------------------ writing

    def commit_iteration(self, record: IterationRecord, contributors: frozenset[str] = frozenset()) -> None:
        """Write one iteration's changes atomically, then fold the WAL into the main file.

        ``contributors``: the remote workers whose results it used (``history``)."""
        self._write(lambda: self._commit(record, contributors), f"iteration {record.iteration}")
        self._checkpoint("PASSIVE")

    def _commit(self, record: IterationRecord, contributors: frozenset[str]) -> None:
        db = self.db
        state = record.state
        rng_state = json.dumps(state.rng_state)
        with db.atomic():
            self._note_contributors(record.iteration, contributors)
            db["state"].upsert(
                {
                    "id": 0,
                    "iteration": record.iteration,
                    "rng_state": rng_state,
                    "next_env_id": state.next_env_id,
                    "rng_crc": checksum(rng_state),
                },
                pk="id",
            )
            for pair in record.changed_pairs:
                db["environments"].upsert(
                    {
                        "env_id": pair.env_id,
                        "encoding": encoding_json(pair.encoding),
                        "seed": pair.seed,
                        "parent_id": pair.parent_id,
                        "created_iteration": pair.created_iteration,
                        "archived_iteration": pair.archived_iteration,
                        "novelty": pair.novelty,
                    },
                    pk="env_id",
                )
                theta, optimizer = _theta_blob(pair.theta), pair.optimizer.to_bytes()
                db["pairs"].upsert(
                    {
                        "env_id": pair.env_id,
                        "theta": theta,
                        "optimizer": optimizer,
                        "updated_iteration": record.iteration,
                        "theta_crc": checksum(theta),
                        "optimizer_crc": checksum(optimizer),
                    },
                    pk="env_id",
                )
            db["scores"].insert_all(map(_score_row, record.scores), pk=("iteration", "env_id"))
            db["children"].insert_all(map(_child_row, record.children), pk=("iteration", "child"))
            db["transfers"].insert_all(map(_transfer_row, record.transfers), pk=("iteration", "attempt"))
            snapshots = [(p.env_id, _theta_blob(p.theta)) for p in record.snapshots]
            db["snapshots"].insert_all(
                [
                    {
                        "env_id": env_id,
                        "iteration": record.iteration,
                        "theta": theta,
                        "theta_crc": checksum(theta),
                    }
                    for env_id, theta in snapshots
                ],
                pk=("env_id", "iteration"),
            )
            if record.log is not None:
                # ``processes`` is kept for older readers: since protocol 2 each worker is one process.
                row = {"iteration": record.iteration, **asdict(record.log), "processes": record.log.workers}
                db["iteration_log"].upsert(row, pk="iteration")

    def set_live(self, workers: int, listen: str, security: str, counters: dict[str, int]) -> None:
        """Record the coordinator's live status (not POET state; not in the digest).

        ``processes`` is kept for older readers: since protocol 2 each worker is one process.
        """
        row = {
            "id": 0,
            "updated_at": time.time(),
            "workers": workers,
            "processes": workers,
            "listen": listen,
            "security": security,
            "counters": json.dumps(dict(sorted(counters.items()))),
        }
        self._write(lambda: self._upsert("live", [row], "id"), "the live status")

    def clear_live(self) -> None:
        """Say that no coordinator is running this run any more (on a clean shutdown)."""

        def delete() -> None:
            with self.db.atomic():
                self.db.execute("DELETE FROM live")

        self._write(delete, "the live status")

    def replace_config(self, config: PoetConfig) -> None:
        """Record a changed config (an explicit override by the user)."""
        self._write(
            lambda: self._upsert("meta", [{"key": "config", "value": config.to_json()}], "key"), "the config"
        )

    # ------------------------------------------------------------ digest

    def state_digest(self) -> str:
        """sha256 over all persisted POET state (not wall-clock data), table by table; every blob it
        reads is checked against its checksum on the way (DamagedDatabase), as every read is."""
        digest = hashlib.sha256()
        for table, order in STATE_TABLES.items():
            digest.update(table.encode())
            rows = STATE_ROWS.get(table, "1")
            cursor = self.db.execute(f"SELECT * FROM {table} WHERE {rows} ORDER BY {order}")
            names = [column[0] for column in cursor.description]
            blobs = [value for value, _ in CHECKSUMMED.get(table, ("", []))[1]]
            for row in cursor:
                for column in blobs:
                    self.checked(table, dict(zip(names, row)), column)
                digest.update(repr(tuple(row)).encode())
        return digest.hexdigest()
