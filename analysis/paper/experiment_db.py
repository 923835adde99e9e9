"""Reading an experiment database: ES alone, or the direct-path control, on one POET target.

``poet-coordinator --experiment es-alone|direct-path`` writes one database per target
environment (its tables are the contract read here):

- ``experiment`` (one row): ``kind``, the target (``target_db``, ``target_env_id``,
  ``target_encoding`` as JSON, ``target_seed``), ``poet_score`` (the score of the POET
  agent that first solved the target, else its latest; NULL if unknown),
  ``budget_es_steps`` per control run, ``config``;
- ``control_runs``: per run its seed, ES steps taken, whether it finished, best and final
  score, ``closest_encoding`` and ``closest_distance`` (the direct-path control: the solved
  environment closest to the target, and its normalized distance; ES alone: the target
  and 0 when solved, else NULL), ``reached_target``;
- ``path_envs`` (the direct-path control): each run's curriculum, environment by environment.

The file is opened read-only (SQLite URI ``mode=ro``, as ``RunStore`` opens a run), so an
experiment still being written is read as its last commit and never blocked.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from analysis.run import AnalysisError
from coordinator.storage import read_only_uri
from protocol.encoding import EncodingError, EnvEncoding

KINDS = ("es-alone", "direct-path")
# The columns read from each table (a missing one is an unusable database).
COLUMNS = {
    "experiment": (
        "kind",
        "target_db",
        "target_env_id",
        "target_encoding",
        "target_seed",
        "poet_score",
        "budget_es_steps",
    ),
    "control_runs": (
        "run_index",
        "seed",
        "es_steps",
        "finished",
        "best_score",
        "final_score",
        "closest_encoding",
        "closest_distance",
        "reached_target",
    ),
    "path_envs": ("run_index", "solved_es_step"),
}


@dataclass(frozen=True)
class ControlRun:
    """One run of a control on the target."""

    run_index: int
    seed: int
    es_steps: int
    finished: bool
    best_score: float | None
    final_score: float | None
    closest: EnvEncoding | None
    closest_distance: float | None
    reached_target: bool
    path_solved: int  # direct-path: environments of its curriculum solved (0 for ES alone)


@dataclass(frozen=True)
class Experiment:
    """An experiment database: the target, POET's score on it, and every control run."""

    path: Path
    kind: str
    target_db: str | None
    target_env_id: int | None
    target: EnvEncoding
    target_seed: int
    poet_score: float | None
    budget_es_steps: int
    runs: tuple[ControlRun, ...]

    @property
    def finished(self) -> tuple[ControlRun, ...]:
        """The runs that are done (target solved or budget spent): the ones the statistics count."""
        return tuple(run for run in self.runs if run.finished)

    @property
    def label(self) -> str:
        """The target as the report names it, e.g. ``run.sqlite env 12``, or the file's name."""
        if self.target_env_id is None:
            return self.path.name
        source = Path(self.target_db).name if self.target_db else "target"
        return f"{source} env {self.target_env_id}"


def is_experiment_db(path: Path) -> bool:
    """Whether ``path`` is an SQLite file with the ``experiment`` table (False for anything else)."""
    if not path.is_file():
        return False
    try:
        with _connection(path) as conn:
            return "experiment" in _tables(conn, path)
    except AnalysisError:
        return False


@contextlib.contextmanager
def _connection(path: Path):
    if not path.is_file():
        raise AnalysisError(f"{path}: no such database")
    try:
        conn = sqlite3.connect(read_only_uri(path), uri=True)
    except sqlite3.Error as error:
        raise AnalysisError(f"{path}: cannot open it ({error})") from None
    conn.row_factory = sqlite3.Row
    try:
        yield conn
    except sqlite3.Error as error:
        raise AnalysisError(f"{path}: cannot read it as an experiment database ({error})") from None
    finally:
        conn.close()


def _tables(conn: sqlite3.Connection, path: Path) -> set[str]:
    try:
        return {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as error:
        raise AnalysisError(f"{path}: not an SQLite database ({error})") from None


def _check_tables(conn: sqlite3.Connection, path: Path, needed: tuple[str, ...]) -> None:
    present = _tables(conn, path)
    if "experiment" not in present:
        raise AnalysisError(f"{path}: not an experiment database (no table experiment)")
    for table in needed:
        if table not in present:
            raise AnalysisError(f"{path}: experiment database without its table {table}")
        columns = {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}
        missing = [column for column in COLUMNS[table] if column not in columns]
        if missing:
            raise AnalysisError(f"{path}: table {table} lacks column(s) {', '.join(missing)}")


def _encoding(path: Path, where: str, text: str | None) -> EnvEncoding | None:
    if text is None:
        return None
    try:
        return EnvEncoding.from_dict(json.loads(text))
    except (json.JSONDecodeError, EncodingError) as error:
        raise AnalysisError(f"{path}: {where} is not an environment encoding ({error})") from None


def read_experiment(path: Path) -> Experiment:
    """The experiment in ``path``, checked against the contract above; else one line saying why."""
    with _connection(path) as conn:
        _check_tables(conn, path, ("experiment", "control_runs"))
        rows = conn.execute("SELECT * FROM experiment").fetchall()
        if len(rows) != 1:
            raise AnalysisError(f"{path}: table experiment has {len(rows)} rows, not 1")
        head = rows[0]
        if head["kind"] not in KINDS:
            raise AnalysisError(
                f"{path}: unknown experiment kind {head['kind']!r} (known: {', '.join(KINDS)})"
            )
        if head["kind"] == "direct-path":
            _check_tables(conn, path, ("path_envs",))
        runs = _control_runs(conn, path, head["kind"])
    target = _encoding(path, "experiment.target_encoding", head["target_encoding"])
    if target is None:
        raise AnalysisError(f"{path}: experiment.target_encoding is empty: the experiment has no target")
    return Experiment(
        path=path,
        kind=head["kind"],
        target_db=head["target_db"],
        target_env_id=head["target_env_id"],
        target=target,
        target_seed=head["target_seed"],
        poet_score=head["poet_score"],
        budget_es_steps=head["budget_es_steps"],
        runs=runs,
    )


def _control_runs(conn: sqlite3.Connection, path: Path, kind: str) -> tuple[ControlRun, ...]:
    solved: dict[int, int] = {}
    if kind == "direct-path":
        solved = dict(
            conn.execute(
                "SELECT run_index, COUNT(solved_es_step) FROM path_envs GROUP BY run_index"
            ).fetchall()
        )
    return tuple(
        ControlRun(
            run_index=row["run_index"],
            seed=row["seed"],
            es_steps=row["es_steps"],
            finished=bool(row["finished"]),
            best_score=row["best_score"],
            final_score=row["final_score"],
            closest=_encoding(
                path, f"control run {row['run_index']}'s closest_encoding", row["closest_encoding"]
            ),
            closest_distance=row["closest_distance"],
            reached_target=bool(row["reached_target"]),
            path_solved=solved.get(row["run_index"], 0),
        )
        for row in conn.execute("SELECT * FROM control_runs ORDER BY run_index")
    )
