"""One control experiment's database: its definition, every run's progress and state, one commit per round.

The tables (README, "The paper's experiments") are read through this store alone, by
the experiment command, ``poet status`` and the report; opening a file checks its marker,
SQLite's structure and that every table and column is there, and reading it checks
each value a command relies on, so a damaged file is refused in one line naming what
is wrong:

- ``experiment`` (one row): what was run: kind, target (its run database and env id
  when taken from a POET run; its encoding and seed), the POET agent's latest score on
  it, the budget in ES steps per run, the config (JSON), the time it was created;
- ``control_runs``: per run its seed, ES steps taken, whether it is finished, its best
  and last score, the closest-to-target environment it solved and its normalized
  distance to the target, the same for the closest it reached (direct-path; the rule is
  ``coordinator.experiments.closest``'s), whether it reached and solved the target;
- ``control_scores``: every evaluation, ``(run_index, es_step)``: the score of the agent
  that ES step started from, on the environment (``env_index``) it was on;
- ``path_envs`` (direct-path): each run's sequence of environments, with the ES step it
  started on each and the one it first solved it at.  ``seed`` is a column beyond the
  contract: the environment's course seed, needed to go on.

Beyond them ``meta`` (marker, schema version) and ``run_state``: each run's parameters,
optimizer state and random-stream position, each with a CRC32 as in a POET run.  A
round (one ES step of every unfinished run) is one transaction, random states
included, so a killed experiment resumes exactly where its last round left it.

Schema versions: 1 had no closest reached environment; 2 adds it.  A version 1 file is
read as it is (``poet status``, the report), the reached columns worked out from its
recorded scores (``control_scores`` holds every evaluation and the environment it was
on), and upgraded to 2 when the experiment command opens it to go on: a backup copy
first, then one transaction that adds the columns and fills them the same way.
"""

from __future__ import annotations

import functools
import json
import logging
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import sqlite_utils

from coordinator.algorithm.es import OptimizerState, OptimizerStateError
from coordinator.config import PoetConfig
from coordinator.experiments.closest import closest_reached
from coordinator.storage import DamagedDatabase, StoreError, WriterLock, encoding_json
from coordinator.storage.database import (
    Database,
    DatabaseKind,
    marker,
    read_only_uri,
    read_schema_version,
    require_file,
    unreadable,
)
from coordinator.storage.history import HISTORY_TABLES, History, InPlace, create_history_tables
from coordinator.storage.integrity import checked, checksum, quick_check
from coordinator.storage.schema import RUN_DATABASE, backup_copy, create_bans_table
from protocol.encoding import EncodingError, EnvEncoding
from protocol.messages import EnvSpec

log = logging.getLogger("poet.experiment")

MAGIC = "poet-zenoh experiment database"
SCHEMA_VERSION = 2  # 2: control_runs.closest_reached_encoding, closest_reached_distance
# The columns each version added: an older file lacks them (and is upgraded, or read without them).
ADDED_COLUMNS = {2: {"control_runs": ("closest_reached_encoding", "closest_reached_distance")}}
KIND = "control experiment database"
EXPERIMENT_DATABASE = DatabaseKind(MAGIC, KIND, SCHEMA_VERSION)
ES_ALONE_KIND = "es-alone"
PATH_KIND = "direct-path"  # the experiment whose runs store their environments (path_envs)
KINDS = (ES_ALONE_KIND, PATH_KIND)
# The type of every column a command reads, "?" where NULL is allowed: a value of another
# type is damage, refused naming it (SQLite would store anything).
COLUMN_TYPES = {
    "experiment": {
        "kind": "text",
        "target_db": "text?",
        "target_env_id": "whole?",
        "target_encoding": "text?",
        "target_seed": "whole",
        "poet_score": "number?",
        "budget_es_steps": "whole",
        "config": "text?",
    },
    "control_runs": {
        "run_index": "whole",
        "seed": "whole",
        "es_steps": "whole",
        "finished": "whole",
        "best_score": "number?",
        "final_score": "number?",
        "closest_encoding": "text?",
        "closest_distance": "number?",
        "closest_reached_encoding": "text?",
        "closest_reached_distance": "number?",
        "reached_target": "whole",
    },
    "control_scores": {"run_index": "whole", "es_step": "whole", "env_index": "whole", "score": "number"},
    "path_envs": {
        "run_index": "whole",
        "env_index": "whole",
        "encoding": "text",
        "seed": "whole",
        "started_es_step": "whole",
        "solved_es_step": "whole?",
    },
}
TYPES = {"whole": (int,), "number": (int, float), "text": (str,)}
TYPE_NAMES = {"whole": "a whole number", "number": "a number", "text": "text"}
CHECKSUMMED = {
    "run_state": (
        "run_index",
        [("theta", "theta_crc"), ("optimizer", "optimizer_crc"), ("rng_state", "rng_crc")],
    )
}


@dataclass(frozen=True)
class Definition:
    """What an experiment is: everything its runs' outcome depends on."""

    kind: str
    target: EnvSpec
    target_db: str | None
    target_env_id: int | None
    poet_score: float | None
    budget_es_steps: int
    runs: int
    config: PoetConfig

    def differences(self, other: Definition) -> list[str]:
        """What differs from ``other`` (the config field by field), for a refused resume."""
        mine, theirs = self._comparable(), other._comparable()
        found = [f"{name}: {mine[name]!r} -> {theirs[name]!r}" for name in mine if mine[name] != theirs[name]]
        return found + self.config.differences(other.config)

    def _comparable(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "target encoding": encoding_json(self.target.encoding),
            "target seed": self.target.seed,
            "runs": self.runs,
            "budget": self.budget_es_steps,
        }


@dataclass
class PathEnv:
    """One environment a run trains on: its course and when the run came and first solved it."""

    encoding: EnvEncoding
    seed: int
    started_es_step: int
    solved_es_step: int | None = None

    @property
    def env(self) -> EnvSpec:
        return EnvSpec(self.encoding, self.seed)


@dataclass(kw_only=True)
class RunOutcome:
    """What a control run has reached: all that ``poet status`` and the report read of it
    (neither needs its agent, so a damaged agent does not hide a run's results)."""

    index: int
    seed: int
    path: list[PathEnv]  # es-alone: the target alone
    es_steps: int = 0
    finished: bool = False
    best_score: float | None = None
    final_score: float | None = None
    closest_encoding: EnvEncoding | None = None  # the closest solved (es-alone: the target once solved)
    closest_distance: float | None = None
    closest_reached_encoding: EnvEncoding | None = None  # direct-path: the closest reached (see closest.py)
    closest_reached_distance: float | None = None
    reached_target: bool = False

    @property
    def current(self) -> PathEnv:
        return self.path[-1]

    @property
    def path_solved(self) -> int:
        """Environments of its curriculum the run solved (direct-path; 0 for ES alone)."""
        return sum(env.solved_es_step is not None for env in self.path)


@dataclass(kw_only=True)
class ControlRun(RunOutcome):
    """A run the experiment command goes on with: its outcome so far, its agent and its random stream."""

    theta: np.ndarray
    optimizer: OptimizerState
    rng_state: dict

    def keep_best(self, score: float) -> None:
        self.best_score = score if self.best_score is None else max(self.best_score, score)


@dataclass
class RoundRecord:
    """One round's rows, made when it was computed (the runs go on changing while it awaits its commit)."""

    step: int
    runs: list[dict[str, Any]] = field(default_factory=list)
    states: list[dict[str, Any]] = field(default_factory=list)
    scores: list[dict[str, Any]] = field(default_factory=list)
    path_envs: list[dict[str, Any]] = field(default_factory=list)

    def add(self, run: ControlRun, score: dict[str, Any], kind: str) -> None:
        """``run`` after its step, with the score row of the step."""
        self.runs.append(_run_row(run))
        self.states.append(_state_row(run))
        self.scores.append(score)
        if kind == PATH_KIND:  # the rows a step can change: the env it was on and one it moved to
            first = max(0, len(run.path) - 2)
            self.path_envs.extend(
                _path_row(run.index, first + i, env) for i, env in enumerate(run.path[first:])
            )


def _run_row(run: ControlRun) -> dict[str, Any]:
    return {
        "run_index": run.index,
        "seed": run.seed,
        "es_steps": run.es_steps,
        "finished": int(run.finished),
        "best_score": run.best_score,
        "final_score": run.final_score,
        "closest_encoding": _encoding_text(run.closest_encoding),
        "closest_distance": run.closest_distance,
        "closest_reached_encoding": _encoding_text(run.closest_reached_encoding),
        "closest_reached_distance": run.closest_reached_distance,
        "reached_target": int(run.reached_target),
    }


def _encoding_text(encoding: EnvEncoding | None) -> str | None:
    return None if encoding is None else encoding_json(encoding)


def _state_row(run: ControlRun) -> dict[str, Any]:
    theta = np.asarray(run.theta, dtype="<f8").tobytes()
    optimizer = run.optimizer.to_bytes()
    rng_state = json.dumps(run.rng_state)
    return {
        "run_index": run.index,
        "theta": theta,
        "theta_crc": checksum(theta),
        "optimizer": optimizer,
        "optimizer_crc": checksum(optimizer),
        "rng_state": rng_state,
        "rng_crc": checksum(rng_state),
    }


def _path_row(run_index: int, env_index: int, env: PathEnv) -> dict[str, Any]:
    return {
        "run_index": run_index,
        "env_index": env_index,
        "encoding": encoding_json(env.encoding),
        "seed": env.seed,
        "started_es_step": env.started_es_step,
        "solved_es_step": env.solved_es_step,
    }


def _create_tables(db: sqlite_utils.Database) -> None:
    db["meta"].create({"key": str, "value": str}, pk="key")
    create_bans_table(db)
    create_history_tables(db)
    db["experiment"].create(
        {
            "kind": str,
            "target_db": str,
            "target_env_id": int,
            "target_encoding": str,
            "target_seed": int,
            "poet_score": float,
            "budget_es_steps": int,
            "config": str,
            "created_at": float,
        }
    )
    db["control_runs"].create(
        {
            "run_index": int,
            "seed": int,
            "es_steps": int,
            "finished": int,
            "best_score": float,
            "final_score": float,
            "closest_encoding": str,
            "closest_distance": float,
            "closest_reached_encoding": str,
            "closest_reached_distance": float,
            "reached_target": int,
        },
        pk="run_index",
    )
    db["control_scores"].create(
        {"run_index": int, "es_step": int, "env_index": int, "score": float}, pk=("run_index", "es_step")
    )
    db["path_envs"].create(
        {
            "run_index": int,
            "env_index": int,
            "encoding": str,
            "seed": int,
            "started_es_step": int,
            "solved_es_step": int,
        },
        pk=("run_index", "env_index"),
    )
    db["run_state"].create(
        {
            "run_index": int,
            "theta": bytes,
            "theta_crc": int,
            "optimizer": bytes,
            "optimizer_crc": int,
            "rng_state": str,
            "rng_crc": int,
        },
        pk="run_index",
    )


class ExperimentStore(Database):
    """Read and write one control experiment's database."""

    version = SCHEMA_VERSION  # an older file's, when opened read-only
    # A round changes the runs' rows in place and appends its scores (``es_step`` is the round).
    HISTORY = History(
        in_place=(InPlace("control_runs"), InPlace("run_state"), InPlace("path_envs")),
        appended={"control_scores": "es_step"},
    )

    @classmethod
    def create(
        cls, path: Path, definition: Definition, runs: list[ControlRun], lock: WriterLock
    ) -> ExperimentStore:
        """A new database holding ``definition`` and its runs' starting state; the file must not exist."""
        start = RoundRecord(-1, [_run_row(run) for run in runs], [_state_row(run) for run in runs])
        if definition.kind == PATH_KIND:
            start.path_envs = [_path_row(run.index, i, env) for run in runs for i, env in enumerate(run.path)]

        def fill(store: ExperimentStore) -> None:
            _create_tables(store.db)
            store.db["experiment"].insert(_experiment_row(definition))
            store._insert_round(start)

        meta = {"magic": MAGIC, "schema_version": str(SCHEMA_VERSION)}
        return cls._create(path, lock, meta, fill, "the new experiment")

    @classmethod
    def open(cls, path: Path, readonly: bool = False, lock: WriterLock | None = None) -> ExperimentStore:
        """An existing experiment database, structurally checked; refused (untouched) if it is not one.

        Read-only, an older schema is read as it is; for writing (the experiment command going
        on) it is first upgraded to ``SCHEMA_VERSION``, after a backup copy."""
        path = Path(path)
        require_file(path)
        try:
            conn = sqlite3.connect(read_only_uri(path), uri=True)
            try:
                version = read_schema_version(conn, path, EXPERIMENT_DATABASE, others=[RUN_DATABASE])
                quick_check(conn, path)
                _check_tables(conn, path, version)
            finally:
                conn.close()
        except sqlite3.DatabaseError as error:
            raise unreadable(path, error, KIND) from None
        if readonly:
            conn = sqlite3.connect(read_only_uri(path), uri=True, check_same_thread=False)
            store = cls(path, sqlite_utils.Database(conn), readonly=True)
            store.version = version
            return store
        store = cls(path, sqlite_utils.Database(path), readonly=False, lock=lock)
        store.version = version
        try:
            store._write(store.db.enable_wal, "the journal mode")
            if version < SCHEMA_VERSION:
                store._upgrade()
            store._open_history()
        except BaseException:
            store.close()
            raise
        return store

    def _upgrade(self) -> None:
        """Version 1 -> 2 after a backup copy, in one transaction: the reached columns, filled from
        the recorded scores as the runs would have filled them (NULL for ES alone)."""
        old = self.version
        definition = self.definition()
        reached = self._derived_reached(definition, self._stored_paths())
        self.wait_for_space = False  # nothing is computed yet (and an upgrade is not retried)
        backup = self._write(lambda: backup_copy(self.db, self.path, old), "the backup before the upgrade")

        def upgrade() -> None:
            with self.db.atomic():
                self.db.execute("ALTER TABLE control_runs ADD COLUMN closest_reached_encoding TEXT")
                self.db.execute("ALTER TABLE control_runs ADD COLUMN closest_reached_distance FLOAT")
                self.db.conn.executemany(
                    "UPDATE control_runs SET closest_reached_encoding = ?, closest_reached_distance = ? "
                    "WHERE run_index = ?",
                    [(encoding_json(enc), distance, index) for index, (enc, distance) in reached.items()],
                )
                self.db["meta"].upsert({"key": "schema_version", "value": str(SCHEMA_VERSION)}, pk="key")

        self._write(upgrade, "the schema upgrade")
        self.wait_for_space = True
        self.version = SCHEMA_VERSION
        log.warning(
            "%s: upgraded experiment schema %d -> %d (the closest reached environments, from the "
            "recorded scores); the old database is kept in %s",
            self.path,
            old,
            SCHEMA_VERSION,
            backup,
        )

    # ------------------------------------------------------------ reading

    def read(self) -> tuple[Definition, list[RunOutcome]]:
        """The definition and what every run has reached, from one snapshot (one commit of a
        running experiment); what SQLite itself cannot read is refused in one line."""
        try:
            self.db.conn.execute("BEGIN")
            try:
                definition = self.definition()
                return definition, [RunOutcome(**run) for run in self._outcomes(definition)]
            finally:
                self.db.conn.execute("ROLLBACK")
        except sqlite3.Error as error:
            raise StoreError(f"{self.path}: cannot read it as a {KIND} ({error})") from None

    def definition(self) -> Definition:
        """What the experiment is, each value checked (a damaged file is refused naming it)."""
        rows = list(self.db.query("SELECT * FROM experiment"))
        if len(rows) != 1:
            raise DamagedDatabase(self.path, f"table experiment has {len(rows)} rows, not 1")
        row = self._typed("experiment", "its row", rows[0])
        if row["kind"] not in KINDS:
            raise DamagedDatabase(
                self.path, f"unknown experiment kind {row['kind']!r} (known: {', '.join(KINDS)})"
            )
        target = self._encoding("experiment.target_encoding", row["target_encoding"])
        if target is None:
            raise DamagedDatabase(
                self.path, "experiment.target_encoding is empty: the experiment has no target"
            )
        runs = next(iter(self.db.query("SELECT COUNT(*) AS n FROM control_runs")))["n"]
        return Definition(
            kind=row["kind"],
            target=EnvSpec(target, row["target_seed"]),
            target_db=row["target_db"],
            target_env_id=row["target_env_id"],
            poet_score=row["poet_score"],
            budget_es_steps=row["budget_es_steps"],
            runs=runs,
            config=self._config(row["config"]),
        )

    def _config(self, text: str | None) -> PoetConfig:
        try:
            return PoetConfig.from_json(text or "")
        except (ValueError, TypeError, RecursionError) as error:  # JSONDecodeError is a ValueError
            raise DamagedDatabase(self.path, f"experiment.config is not a POET config ({error})") from None

    def _encoding(self, where: str, text: str | None) -> EnvEncoding | None:
        if text is None:
            return None
        try:
            return EnvEncoding.from_dict(json.loads(text))
        except (ValueError, TypeError, RecursionError, EncodingError) as error:
            raise DamagedDatabase(self.path, f"{where} is not an environment encoding ({error})") from None

    def _typed(self, table: str, which: str, row: dict[str, Any]) -> dict[str, Any]:
        """``row`` once each column has its type (``COLUMN_TYPES``), else DamagedDatabase naming it."""
        for column, kind in COLUMN_TYPES[table].items():
            value, nullable = row[column], kind.endswith("?")
            kind = kind.rstrip("?")
            if value is None and nullable:
                continue
            if not isinstance(value, TYPES[kind]):
                raise DamagedDatabase(
                    self.path, f"{table}.{column} of {which} is {value!r}, not {TYPE_NAMES[kind]}"
                )
        return row

    def load_runs(self, definition: Definition) -> list[ControlRun]:
        """Every run as its last committed round left it, with its agent to go on from (blobs checked)."""
        states = {row["run_index"]: row for row in self.db.query("SELECT * FROM run_state")}
        runs = []
        for run in self._outcomes(definition):
            if run["index"] not in states:
                raise DamagedDatabase(self.path, f"run {run['index']} has no row in run_state")
            state = states[run["index"]]
            runs.append(
                ControlRun(
                    **run,
                    theta=np.frombuffer(self._checked(state, "theta"), dtype="<f8").copy(),
                    optimizer=self._optimizer(state),
                    rng_state=json.loads(self._checked(state, "rng_state")),
                )
            )
        return runs

    def _stored_paths(self) -> dict[int, list[PathEnv]]:
        """Every run's rows of ``path_envs``, each value checked."""
        paths: dict[int, list[PathEnv]] = {}
        for row in self.db.query("SELECT * FROM path_envs ORDER BY run_index, env_index"):
            which = f"row ({row['run_index']}, {row['env_index']})"
            row = self._typed("path_envs", which, row)
            encoding = self._encoding(f"path_envs {which}", row["encoding"])
            env = PathEnv(encoding, row["seed"], row["started_es_step"], row["solved_es_step"])
            paths.setdefault(row["run_index"], []).append(env)
        return paths

    def _derived_reached(
        self, definition: Definition, paths: dict[int, list[PathEnv]]
    ) -> dict[int, tuple[EnvEncoding, float]]:
        """For a file from before the reached columns: each direct-path run's closest reached
        environment from its recorded scores (none for ES alone, which has no such column's value)."""
        if definition.kind != PATH_KIND:
            return {}
        scores: dict[int, list[tuple[int, float]]] = {}
        for row in self.db.query("SELECT * FROM control_scores ORDER BY run_index, es_step"):
            which = f"row ({row['run_index']}, {row['es_step']})"
            row = self._typed("control_scores", which, row)
            path = paths.get(row["run_index"], [])
            if not 0 <= row["env_index"] < len(path):
                raise DamagedDatabase(
                    self.path,
                    f"control_scores {which} is on env_index {row['env_index']}, which run "
                    f"{row['run_index']} has no row of in path_envs: its closest reached environment "
                    "cannot be worked out",
                )
            scores.setdefault(row["run_index"], []).append((row["env_index"], row["score"]))
        threshold, target = definition.config.repro_threshold, definition.target.encoding
        return {
            index: closest_reached([env.encoding for env in path], scores.get(index, []), target, threshold)
            for index, path in paths.items()
        }

    def _outcomes(self, definition: Definition) -> list[dict[str, Any]]:
        """Each run's ``RunOutcome`` fields, every value checked (an older file's reached columns
        worked out from its scores)."""
        paths = self._stored_paths()
        derived = self._derived_reached(definition, paths) if self.version < SCHEMA_VERSION else None
        runs = []
        for row in self.db.query("SELECT * FROM control_runs ORDER BY run_index"):
            if derived is not None:
                encoding, distance = derived.get(row["run_index"], (None, None))
                row["closest_reached_encoding"] = _encoding_text(encoding)
                row["closest_reached_distance"] = distance
            row = self._typed("control_runs", f"run {row['run_index']!r}", row)
            index = row["run_index"]
            runs.append(
                {
                    "index": index,
                    "seed": row["seed"],
                    "path": self._path(definition, index, paths.get(index)),
                    "es_steps": row["es_steps"],
                    "finished": bool(row["finished"]),
                    "best_score": row["best_score"],
                    "final_score": row["final_score"],
                    "closest_encoding": self._encoding(
                        f"control run {index}'s closest_encoding", row["closest_encoding"]
                    ),
                    "closest_distance": row["closest_distance"],
                    "closest_reached_encoding": self._encoding(
                        f"control run {index}'s closest_reached_encoding", row["closest_reached_encoding"]
                    ),
                    "closest_reached_distance": row["closest_reached_distance"],
                    "reached_target": bool(row["reached_target"]),
                }
            )
        return runs

    def _path(self, definition: Definition, index: int, stored: list[PathEnv] | None) -> list[PathEnv]:
        """A run's environments: es-alone stores none (the target alone); a direct-path run
        without its rows is damaged, not a run to go on from the target."""
        if definition.kind != PATH_KIND:
            return [PathEnv(definition.target.encoding, definition.target.seed, 0)]
        if not stored:
            raise DamagedDatabase(self.path, f"direct-path run {index} has no row in path_envs")
        return stored

    def _checked(self, row: dict, column: str) -> Any:
        return checked(self.path, "run_state", row, column, CHECKSUMMED)

    def _optimizer(self, row: dict) -> OptimizerState:
        try:
            return OptimizerState.from_bytes(self._checked(row, "optimizer"))
        except OptimizerStateError as error:
            raise DamagedDatabase(
                self.path, f"the optimizer state of run {row['run_index']}: {error}"
            ) from None

    # ------------------------------------------------------------ writing

    def commit_iteration(self, record: RoundRecord, contributors: frozenset[str] = frozenset()) -> None:
        """Write one round atomically, then fold the WAL into the main file (``PendingCommits`` calls it);
        ``contributors``: the remote workers whose results it used."""
        self._write(lambda: self._commit(record, contributors), f"round {record.step}")
        self._checkpoint("PASSIVE")

    def _commit(self, record: RoundRecord, contributors: frozenset[str]) -> None:
        with self.db.atomic():
            self._note_contributors(record.step, contributors)
            self._insert_round(record)

    def _insert_round(self, record: RoundRecord) -> None:
        self.db["control_runs"].upsert_all(record.runs, pk="run_index")
        self.db["run_state"].upsert_all(record.states, pk="run_index")
        self.db["control_scores"].insert_all(record.scores, pk=("run_index", "es_step"))
        self.db["path_envs"].upsert_all(record.path_envs, pk=("run_index", "env_index"))


def _experiment_row(definition: Definition) -> dict[str, Any]:
    return {
        "kind": definition.kind,
        "target_db": definition.target_db,
        "target_env_id": definition.target_env_id,
        "target_encoding": encoding_json(definition.target.encoding),
        "target_seed": definition.target.seed,
        "poet_score": definition.poet_score,
        "budget_es_steps": definition.budget_es_steps,
        "config": definition.config.to_json(),
        "created_at": time.time(),
    }


def is_experiment_database(path: Path) -> bool:
    """Whether ``path`` is marked as an experiment database (False for any other file, no error)."""
    return marker(Path(path)) == MAGIC


def _check_tables(conn: sqlite3.Connection, path: Path, version: int) -> None:
    """DamagedDatabase naming the first table or column of schema ``version`` that ``path`` lacks."""
    for table, columns in _schema().items():
        present = {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}
        if not present:
            raise DamagedDatabase(path, f"it lacks its table {table}")
        later = {c for added, new in ADDED_COLUMNS.items() if added > version for c in new.get(table, ())}
        missing = [column for column in columns if column not in present and column not in later]
        if missing:
            raise DamagedDatabase(path, f"table {table} lacks column(s) {', '.join(missing)}")


@functools.cache
def _schema() -> dict[str, tuple[str, ...]]:
    """Every table's columns as ``_create_tables`` makes them (read from an in-memory copy), but
    ``bans`` and the history tables: the first experiment databases had none, which reads as no
    bans and nothing to undo (a writer makes them)."""
    db = sqlite_utils.Database(memory=True)
    _create_tables(db)
    skipped = ("bans", *HISTORY_TABLES)
    return {t.name: tuple(column.name for column in t.columns) for t in db.tables if t.name not in skipped}
