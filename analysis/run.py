"""Reading a run for analysis: one consistent read-only view, and agents taken from it.

Reports, videos and exports read a database that a coordinator may still be writing.
``read_run`` opens it read-only and holds one read transaction while the caller
queries, so every query sees the same committed iteration: under WAL a reader never
blocks the writer, and the writer's later commits stay invisible to an open read
transaction.  Callers copy what they need out and close before the slow work
(rollouts, plotting), so the transaction is short and checkpoints are not held back.
"""

from __future__ import annotations

import json
import os
import sqlite3
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.storage import RunStore
from protocol.encoding import EnvEncoding


class AnalysisError(Exception):
    """A bad input (unknown environment, wrong file, unusable output path); the message says which."""


@contextmanager
def read_run(path: Path) -> Iterator[RunStore]:
    """The run at ``path``, read-only, inside one read transaction (a consistent snapshot)."""
    store = RunStore.open(path, readonly=True)
    try:
        store.db.conn.execute("BEGIN")
        yield store
    except sqlite3.Error as error:
        raise AnalysisError(f"{path}: cannot read the database ({error})") from None
    finally:
        store.close()


@dataclass(frozen=True)
class Agent:
    """An agent's parameters with everything needed to run it on its environment.

    ``moment`` is "start" for a snapshot: the agent scored at the start of
    ``iteration``, so ``score`` and ``steps`` are the evaluation recorded for exactly
    these parameters.  It is "end" for a pair's latest parameters (after
    ``iteration``), which no evaluation has scored yet: ``score`` and ``steps`` are then
    the pair's latest recorded evaluation, of the agent it had at the start of
    ``score_iteration``, which that iteration's ES step (or an accepted transfer)
    replaced by these parameters.  All three are None when nothing was recorded.
    """

    theta: np.ndarray
    encoding: EnvEncoding
    seed: int
    max_steps: int
    env_id: int | None
    iteration: int | None
    moment: str
    score: float | None = None
    steps: int | None = None
    score_iteration: int | None = None

    def describe(self) -> str:
        """A short human description, e.g. ``env 2 at the start of iteration 3``."""
        where = "an exported agent" if self.env_id is None else f"env {self.env_id}"
        if self.iteration is None:
            return where
        when = "at the start of" if self.moment == "start" else "after"
        return f"{where} {when} iteration {self.iteration}"

    def recorded(self) -> str:
        """The recorded score and whose it is, for the lines ``poet`` prints ("" if none)."""
        if self.score is None:
            return ""
        if self.moment == "start":
            return f"recorded {self.score:.2f}"
        return (
            f"latest recorded {self.score:.2f}: its agent at the start of iteration {self.score_iteration}, "
            "before that iteration's ES step and transfers"
        )


def id_list(ids: Iterable[int]) -> str:
    """Integers as compact ranges ("0-4, 7, 9-10"), for error messages that list choices."""
    ranges: list[list[int]] = []
    for value in sorted(ids):
        if ranges and value == ranges[-1][1] + 1:
            ranges[-1][1] = value
        else:
            ranges.append([value, value])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in ranges) or "none"


def _environment(store: RunStore, env_id: int) -> dict:
    row = next(iter(store.db.query("SELECT * FROM environments WHERE env_id = ?", [env_id])), None)
    if row is None:
        known = [r["env_id"] for r in store.db.query("SELECT env_id FROM environments")]
        raise AnalysisError(f"{store.path}: no environment {env_id} (environments: {id_list(known)})")
    return row


def _snapshot(store: RunStore, env_id: int, iteration: int) -> bytes:
    row = next(
        iter(
            store.db.query("SELECT * FROM snapshots WHERE env_id = ? AND iteration = ?", [env_id, iteration])
        ),
        None,
    )
    if row is None:
        available = [
            r["iteration"]
            for r in store.db.query("SELECT iteration FROM snapshots WHERE env_id = ?", [env_id])
        ]
        listing = ", ".join(map(str, sorted(available))) or "none"
        raise AnalysisError(
            f"{store.path}: env {env_id} has no snapshot at iteration {iteration} "
            f"(snapshot iterations of env {env_id}: {listing}; leave out --iteration for its latest agent)"
        )
    return store.checked("snapshots", row, "theta")


def _evaluation(store: RunStore, env_id: int, iteration: int | None) -> dict[str, Any] | None:
    """The score recorded for ``env_id`` at ``iteration`` (None: its latest), if any."""
    if iteration is None:
        sql, params = "SELECT * FROM scores WHERE env_id = ? ORDER BY iteration DESC LIMIT 1", [env_id]
    else:
        sql, params = "SELECT * FROM scores WHERE env_id = ? AND iteration = ?", [env_id, iteration]
    return next(iter(store.db.query(sql, params)), None)


def agent_from_run(store: RunStore, env_id: int, iteration: int | None = None) -> Agent:
    """The agent paired with ``env_id``: its latest parameters, or its snapshot at ``iteration``."""
    env = _environment(store, env_id)
    if iteration is None:
        pair = next(iter(store.db.query("SELECT * FROM pairs WHERE env_id = ?", [env_id])))
        theta, at, moment = store.checked("pairs", pair, "theta"), pair["updated_iteration"], "end"
    else:
        theta, at, moment = _snapshot(store, env_id, iteration), iteration, "start"
    evaluation = _evaluation(store, env_id, iteration) or {}
    return Agent(
        np.frombuffer(theta, dtype="<f8").copy(),
        EnvEncoding.from_dict(json.loads(env["encoding"])),
        env["seed"],
        store.config.max_steps,
        env_id,
        at,
        moment,
        score=evaluation.get("score"),
        steps=evaluation.get("steps"),
        score_iteration=evaluation.get("iteration"),
    )


def active_agents(store: RunStore, iteration: int | None = None) -> list[Agent]:
    """Every active pair's latest agent, or the snapshots at ``iteration`` (of the pairs active then)."""
    if iteration is None:
        sql, params = "SELECT env_id FROM environments WHERE archived_iteration IS NULL ORDER BY env_id", []
    else:
        sql, params = "SELECT env_id FROM snapshots WHERE iteration = ? ORDER BY env_id", [iteration]
    env_ids = [row[0] for row in store.db.execute(sql, params)]
    if not env_ids:
        taken = sorted({row[0] for row in store.db.execute("SELECT iteration FROM snapshots")})
        what = "no environment yet" if iteration is None else f"no snapshot at iteration {iteration}"
        raise AnalysisError(
            f"{store.path}: {what} (snapshot iterations: {', '.join(map(str, taken)) or 'none'})"
        )
    return [agent_from_run(store, env_id, iteration) for env_id in env_ids]


def check_output(path: Path, suffixes: tuple[str, ...], what: str) -> Path:
    """``path`` if it names a file with one of ``suffixes`` in an existing folder; else why not."""
    if path.suffix.lower() not in suffixes:
        allowed = " or ".join(suffixes)
        raise AnalysisError(f"{path}: {what} is written as {allowed} only (got {path.suffix or 'no suffix'})")
    if not path.parent.is_dir():
        raise AnalysisError(f"{path}: {path.parent} is not an existing folder")
    if path.is_dir():
        raise AnalysisError(f"{path}: is a folder")
    return path


def write_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """Run ``write`` on a temporary file beside ``path``, then move it into place.

    A failed or interrupted write never leaves a truncated file under the real name.
    """
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(temporary)
        os.replace(temporary, path)
    except OSError as error:
        raise AnalysisError(f"{path}: cannot write ({error.strerror or error})") from None
    finally:
        temporary.unlink(missing_ok=True)
