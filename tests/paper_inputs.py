"""Hand-made inputs for the paper's analyses: experiment databases and run summaries.

``write_experiment`` writes the tables of an experiment database as the experiment
commands do (the contract in ``analysis.paper.experiment_db``), so the report and the
statistics can be tested on values chosen by hand.  ``summary`` builds a ``RunSummary``
from a few environments, solved or not, with a transfer setting.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from analysis.summary import EnvSummary, RunSummary, TransferStats
from protocol.encoding import EnvEncoding

SCHEMA = {
    "experiment": "kind TEXT, target_db TEXT, target_env_id INTEGER, target_encoding TEXT, "
    "target_seed INTEGER, poet_score REAL, budget_es_steps INTEGER, config TEXT, created_at REAL",
    "control_runs": "run_index INTEGER PRIMARY KEY, seed INTEGER, es_steps INTEGER, finished INTEGER, "
    "best_score REAL, final_score REAL, closest_encoding TEXT, closest_distance REAL, reached_target INTEGER",
    "control_scores": "run_index INTEGER, es_step INTEGER, env_index INTEGER, score REAL, "
    "PRIMARY KEY (run_index, es_step)",
    "path_envs": "run_index INTEGER, env_index INTEGER, encoding TEXT, started_es_step INTEGER, "
    "solved_es_step INTEGER, PRIMARY KEY (run_index, env_index)",
}


@dataclass(frozen=True)
class ControlRunRow:
    """One control run as the test chooses it."""

    final_score: float
    closest: EnvEncoding | None = None
    closest_distance: float | None = None
    reached_target: bool = False
    path_solved: int = 0  # direct-path: curriculum environments solved (one more is started, unsolved)
    finished: bool = True


def _encoding_json(encoding: EnvEncoding | None) -> str | None:
    return None if encoding is None else json.dumps(encoding.to_dict())


def write_experiment(
    path: Path,
    kind: str,
    target: EnvEncoding,
    runs: list[ControlRunRow],
    poet_score: float | None = 300.0,
    target_env_id: int | None = 7,
    omit: tuple[str, ...] = (),
) -> Path:
    """An experiment database at ``path`` (tables in ``omit`` left out)."""
    with contextlib.closing(sqlite3.connect(path)) as conn:
        for table, columns in SCHEMA.items():
            if table not in omit and (table != "path_envs" or kind == "direct-path"):
                conn.execute(f"CREATE TABLE {table} ({columns})")
        if "experiment" not in omit:
            conn.execute(
                "INSERT INTO experiment VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (kind, "poet-run.sqlite", target_env_id, _encoding_json(target), 5, poet_score, 1000, "{}",
                 time.time()),
            )  # fmt: skip
        for index, run in enumerate(runs):
            _write_run(conn, kind, index, run, omit)
        conn.commit()
    return path


def _write_run(
    conn: sqlite3.Connection, kind: str, index: int, run: ControlRunRow, omit: tuple[str, ...]
) -> None:
    if "control_runs" not in omit:
        conn.execute(
            "INSERT INTO control_runs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (index, 100 + index, 1000, int(run.finished), run.final_score + 1.0, run.final_score,
             _encoding_json(run.closest), run.closest_distance, int(run.reached_target)),
        )  # fmt: skip
    if "control_scores" not in omit:
        conn.execute("INSERT INTO control_scores VALUES (?, ?, ?, ?)", (index, 999, 0, run.final_score))
    if kind == "direct-path" and "path_envs" not in omit:
        for env in range(run.path_solved + 1):
            solved = env * 10 + 5 if env < run.path_solved else None
            conn.execute("INSERT INTO path_envs VALUES (?, ?, ?, ?, ?)", (index, env, "{}", env * 10, solved))


def env(env_id: int, encoding: EnvEncoding, solved: bool) -> EnvSummary:
    """An environment whose one recorded score solved it (at iteration 3) or did not."""
    return EnvSummary(
        env_id=env_id,
        encoding=encoding,
        seed=env_id,
        parent_id=None,
        created=0,
        archived=None,
        novelty=None,
        scores=[(3, 300.0 if solved else 10.0)],
        first_solved=3 if solved else None,
    )


def summary(name: str, envs: list[EnvSummary], transfer: str | None = "on") -> RunSummary:
    """A finished run of ``envs``; ``transfer`` None is a config from before the setting."""
    config = {} if transfer is None else {"transfer": transfer}
    return RunSummary(Path(name), 9, config, None, envs, [], TransferStats(), {}, [])
