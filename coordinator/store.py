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

import fcntl
import hashlib
import json
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import sqlite_utils

from coordinator.config import PoetConfig
from coordinator.es import OptimizerState
from protocol.encoding import EnvEncoding

SCHEMA_VERSION = 1
MAGIC = "poet-zenoh run database"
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


class StoreError(RuntimeError):
    """A database that cannot be used for this run; the message says why."""


@dataclass
class Pair:
    """An environment with its paired agent (active or archived)."""

    env_id: int
    encoding: EnvEncoding
    seed: int
    parent_id: int | None
    created_iteration: int
    theta: np.ndarray
    optimizer: OptimizerState
    novelty: float | None = None
    archived_iteration: int | None = None


@dataclass
class RunState:
    """What the main loop needs to continue: the next iteration and everything it reads."""

    iteration: int  # the next iteration to run
    rng_state: dict
    next_env_id: int
    pairs: list[Pair]  # active and archived, in creation order

    @property
    def active(self) -> list[Pair]:
        return [pair for pair in self.pairs if pair.archived_iteration is None]


@dataclass
class IterationRecord:
    """Everything one iteration changed, written in one transaction."""

    iteration: int
    state: RunState
    changed_pairs: list[Pair]
    scores: list[dict[str, Any]] = field(default_factory=list)
    children: list[dict[str, Any]] = field(default_factory=list)
    transfers: list[dict[str, Any]] = field(default_factory=list)
    snapshots: list[Pair] = field(default_factory=list)  # agents at the start of the iteration
    log: dict[str, Any] = field(default_factory=dict)


def encoding_json(encoding: EnvEncoding) -> str:
    return json.dumps(encoding.to_dict(), sort_keys=True)


def _theta_blob(theta: np.ndarray) -> bytes:
    return np.asarray(theta, dtype="<f8").tobytes()


class RunStore:
    """Read and write one run's database."""

    def __init__(self, path: Path, db: sqlite_utils.Database, readonly: bool, lock: IO | None = None) -> None:
        self.path = path
        self.db = db
        self.readonly = readonly
        self._lock = lock

    @staticmethod
    def _writer_lock(path: Path) -> IO:
        """Exclusive use of a database by one coordinator (a second is refused, not corrupting it)."""
        lock = open(path.with_name(path.name + ".lock"), "a")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            raise StoreError(f"{path}: another coordinator is running this run") from None
        return lock

    # ------------------------------------------------------------ opening

    @classmethod
    def create(cls, path: Path, config: PoetConfig) -> RunStore:
        """A new database for a run with ``config``; the file must not exist."""
        path = Path(path)
        if path.exists():
            raise StoreError(f"{path}: already exists")
        lock = cls._writer_lock(path)
        db = sqlite_utils.Database(path)
        db.enable_wal()
        store = cls(path, db, readonly=False, lock=lock)
        with db.atomic():
            store._create_tables()
            db["meta"].insert_all(
                [
                    {"key": "magic", "value": MAGIC},
                    {"key": "schema_version", "value": str(SCHEMA_VERSION)},
                    {"key": "config", "value": config.to_json()},
                ],
                pk="key",
            )
        return store

    @classmethod
    def open(cls, path: Path, readonly: bool = False) -> RunStore:
        """An existing POET database; refused (and left untouched) if it is not one."""
        path = Path(path)
        if not path.is_file():
            raise StoreError(f"{path}: no such database")
        cls._check(path)
        if readonly:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False)
            return cls(path, sqlite_utils.Database(conn), readonly=True)
        lock = cls._writer_lock(path)
        db = sqlite_utils.Database(path)
        db.enable_wal()
        store = cls(path, db, readonly=False, lock=lock)
        store._create_service_tables()  # runs made before these tables existed get them now
        return store

    @staticmethod
    def _check(path: Path) -> None:
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            try:
                rows = dict(
                    conn.execute("SELECT key, value FROM meta WHERE key IN ('magic', 'schema_version')")
                )
            finally:
                conn.close()
        except sqlite3.DatabaseError as error:
            raise StoreError(f"{path}: not a POET run database ({error})") from None
        if rows.get("magic") != MAGIC:
            raise StoreError(f"{path}: not a POET run database (no POET marker)")
        if rows.get("schema_version") != str(SCHEMA_VERSION):
            found = rows.get("schema_version")
            raise StoreError(f"{path}: schema version {found}, this program reads version {SCHEMA_VERSION}")

    def _create_tables(self) -> None:
        db = self.db
        db["meta"].create({"key": str, "value": str}, pk="key")
        db["state"].create({"id": int, "iteration": int, "rng_state": str, "next_env_id": int}, pk="id")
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
            {"env_id": int, "theta": bytes, "optimizer": bytes, "updated_iteration": int}, pk="env_id"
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
        db["snapshots"].create({"env_id": int, "iteration": int, "theta": bytes}, pk=("env_id", "iteration"))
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
        self._create_service_tables()

    def _create_service_tables(self) -> None:
        db = self.db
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
        for column in ("security", "counters"):  # a live table of an older run lacks them
            if column not in db["live"].columns_dict:
                db["live"].add_column(column, str)
        db["bans"].create(
            {"worker_id": str, "host": str, "reason": str, "at": float}, pk="worker_id", if_not_exists=True
        )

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

    def load_state(self) -> RunState | None:
        """The state after the last committed iteration, or None if none was committed."""
        rows = list(self.db.query("SELECT * FROM state WHERE id = 0"))
        if not rows:
            return None
        row = rows[0]
        params = {r["env_id"]: r for r in self.db.query("SELECT * FROM pairs")}
        pairs = []
        for env in self.db.query("SELECT * FROM environments ORDER BY env_id"):
            pair_row = params[env["env_id"]]
            pairs.append(
                Pair(
                    env_id=env["env_id"],
                    encoding=EnvEncoding.from_dict(json.loads(env["encoding"])),
                    seed=env["seed"],
                    parent_id=env["parent_id"],
                    created_iteration=env["created_iteration"],
                    theta=np.frombuffer(pair_row["theta"], dtype="<f8").copy(),
                    optimizer=OptimizerState.from_bytes(pair_row["optimizer"]),
                    novelty=env["novelty"],
                    archived_iteration=env["archived_iteration"],
                )
            )
        return RunState(row["iteration"] + 1, json.loads(row["rng_state"]), row["next_env_id"], pairs)

    # ------------------------------------------------------------ writing

    def commit_iteration(self, record: IterationRecord) -> None:
        """Write one iteration's changes atomically."""
        db = self.db
        state = record.state
        with db.atomic():
            db["state"].upsert(
                {
                    "id": 0,
                    "iteration": record.iteration,
                    "rng_state": json.dumps(state.rng_state),
                    "next_env_id": state.next_env_id,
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
                db["pairs"].upsert(
                    {
                        "env_id": pair.env_id,
                        "theta": _theta_blob(pair.theta),
                        "optimizer": pair.optimizer.to_bytes(),
                        "updated_iteration": record.iteration,
                    },
                    pk="env_id",
                )
            db["scores"].insert_all(record.scores, pk=("iteration", "env_id"))
            db["children"].insert_all(record.children, pk=("iteration", "child"))
            db["transfers"].insert_all(record.transfers, pk=("iteration", "attempt"))
            db["snapshots"].insert_all(
                [
                    {"env_id": p.env_id, "iteration": record.iteration, "theta": _theta_blob(p.theta)}
                    for p in record.snapshots
                ],
                pk=("env_id", "iteration"),
            )
            if record.log:
                db["iteration_log"].upsert({"iteration": record.iteration, **record.log}, pk="iteration")

    def set_live(self, workers: int, listen: str, security: str, counters: dict[str, int]) -> None:
        """Record the coordinator's live status (not POET state; not in the digest).

        ``processes`` is kept for older readers: since protocol 2 each worker is one process.
        """
        with self.db.atomic():
            self.db["live"].upsert(
                {
                    "id": 0,
                    "updated_at": time.time(),
                    "workers": workers,
                    "processes": workers,
                    "listen": listen,
                    "security": security,
                    "counters": json.dumps(dict(sorted(counters.items()))),
                },
                pk="id",
            )

    def record_bans(self, bans: list[dict[str, Any]]) -> None:
        """Keep banned workers (id, host, reason, unix time ``at``): a restarted coordinator refuses them."""
        if bans:
            with self.db.atomic():
                self.db["bans"].upsert_all(bans, pk="worker_id")

    def bans(self) -> list[dict[str, Any]]:
        """The run's banned workers, oldest first (none for a run made before bans existed)."""
        if "bans" not in self.db.table_names():
            return []
        return list(self.db.query("SELECT * FROM bans ORDER BY at"))

    def clear_live(self) -> None:
        """Say that no coordinator is running this run any more (on a clean shutdown)."""
        with self.db.atomic():
            self.db.execute("DELETE FROM live")

    def replace_config(self, config: PoetConfig) -> None:
        """Record a changed config (an explicit override by the user)."""
        with self.db.atomic():
            self.db["meta"].upsert({"key": "config", "value": config.to_json()}, pk="key")

    def close(self) -> None:
        self.db.close()
        if self._lock is not None:
            self._lock.close()  # releases the writer lock
            self._lock = None

    # ------------------------------------------------------------ digest

    def state_digest(self) -> str:
        """sha256 over all persisted POET state (not wall-clock data), table by table."""
        digest = hashlib.sha256()
        for table, order in STATE_TABLES.items():
            digest.update(table.encode())
            for row in self.db.execute(f"SELECT * FROM {table} ORDER BY {order}"):
                digest.update(repr(tuple(row)).encode())
        return digest.hexdigest()
