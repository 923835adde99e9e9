"""The one reader of a POET run's database (status, report, metrics, analysis): records, no SQL.

``RunReader.open`` holds one read-only transaction, so every method sees the same committed
iteration; under WAL the writer is never blocked, and its later commits stay invisible until
the reader closes (close before slow work, so checkpoints are not held back).
``RunReader(store)`` reads a store already open, such as a coordinator's own.  Scores,
children and candidates are the loop's own records (``coordinator.algorithm.state``); the
large tables are counted in SQL (a paper-sized run holds about a million candidates) as
``TransferCounts``, the paper's counts, defined here once.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.algorithm.environments import Fate
from coordinator.algorithm.state import CandidateKind, ChildOutcome, Score, TransferCandidate
from coordinator.config import PoetConfig
from coordinator.storage.errors import StoreError
from coordinator.storage.files import WriterLock
from coordinator.storage.store import RunStore
from protocol.encoding import EnvEncoding

_LAST = 2**63 - 1  # the open end of an iteration range


class NotInRun(StoreError):
    """An environment or snapshot the run does not hold; the message lists those it does."""


@dataclass(frozen=True, slots=True)
class Environment:
    """An environment admitted to the run, active or archived."""

    env_id: int
    encoding: EnvEncoding
    seed: int
    parent_id: int | None  # None: env 0
    created_iteration: int
    archived_iteration: int | None
    novelty: float | None  # at admission

    @property
    def active(self) -> bool:
        return self.archived_iteration is None


@dataclass(frozen=True)
class TransferCounts:
    """The paper's counts of transfer (§4.3), the one definition status, report and metrics use.

    A *replacement attempt* is one active environment taking, in one transfer round, the
    candidates from all the other active environments (each agent and its proposal); it
    succeeds (a *replacement*) when the best of them beats the environment's own agent, by a
    direct or a proposal transfer.  A child's transfer test is counted apart, never as one.
    """

    replacement_attempts: int = 0
    replacements: int = 0
    accepted_by_kind: Mapping[str, int] = field(default_factory=dict)  # replacements by the winner's kind
    candidates_by_kind: Mapping[str, int] = field(default_factory=dict)  # tried on targets
    child_tests: int = 0  # children tested with every active agent
    children_given_an_agent: int = 0  # of those, children that took the best tested agent
    children_agent_from_other_env: int = 0  # of those, with an agent from another env than the parent

    @property
    def candidates(self) -> int:
        return sum(self.candidates_by_kind.values())

    def __add__(self, other: TransferCounts) -> TransferCounts:
        return TransferCounts(*(_plus(getattr(self, f.name), getattr(other, f.name)) for f in fields(self)))


def _plus(a: Any, b: Any) -> Any:
    """A sum of counts, or of counts by key (keys sorted)."""
    if isinstance(a, Mapping):
        return {key: a.get(key, 0) + b.get(key, 0) for key in sorted(a.keys() | b.keys())}
    return a + b


@dataclass(frozen=True, slots=True)
class LoggedIteration:
    """An iteration's row of the iteration log (not POET state): the loop's ``IterationLog`` with
    its iteration, and the worker processes that runs before protocol 2 counted apart."""

    iteration: int
    finished_at: float  # unix time
    seconds: float
    episodes: int
    env_steps: int
    workers: int
    processes: int | None


@dataclass(frozen=True, slots=True)
class Ban:
    """A banned worker: a restarted coordinator still refuses it."""

    worker_id: str
    host: str
    reason: str
    at: float  # unix time


@dataclass(frozen=True, slots=True)
class Live:
    """A running coordinator's latest live update (every iteration, and every 5 s while one takes long)."""

    workers: int
    listen: str
    security: str
    counters: Mapping[str, int]  # what the service refused or dropped, by reason
    updated_at: float  # unix time


@dataclass(frozen=True, slots=True)
class CoordinatorState:
    """Whether a coordinator runs the run (None: its lock file cannot be read here), and its live update."""

    running: bool | None
    live: Live | None  # None unless one runs it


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
    """Integers as compact ranges ("0-4, 7, 9-10"), for messages that list choices."""
    ranges: list[list[int]] = []
    for value in sorted(ids):
        if ranges and value == ranges[-1][1] + 1:
            ranges[-1][1] = value
        else:
            ranges.append([value, value])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in ranges) or "none"


def _between(first: int, last: int | None) -> tuple[str, list[int]]:
    return "iteration BETWEEN ? AND ?", [first, _LAST if last is None else last]


_ENVIRONMENT = "env_id, encoding, seed, parent_id, created_iteration, archived_iteration, novelty"
_SCORE = "iteration, env_id, score, steps, reached_end"


def _environment(row: tuple) -> Environment:
    env_id, encoding, *rest = row
    return Environment(env_id, EnvEncoding.from_dict(json.loads(encoding)), *rest)


def _score(row: tuple) -> Score:
    return Score(*row[:4], bool(row[4]))


class RunReader:
    """Typed reads of one run's database (see the module docstring); ranges of iterations are inclusive."""

    def __init__(self, store: RunStore) -> None:
        self.store = store

    @classmethod
    @contextmanager
    def open(cls, path: Path) -> Iterator[RunReader]:
        """The run at ``path``, read-only, inside one read transaction (a consistent snapshot)."""
        store = RunStore.open(path, readonly=True)
        try:
            store.db.conn.execute("BEGIN")
            yield cls(store)
        except sqlite3.Error as error:
            raise StoreError(f"{path}: cannot read the database ({error})") from None
        finally:
            store.close()

    def _rows(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Cursor:
        return self.store.db.execute(sql, list(params))

    # ------------------------------------------------------------ the run

    @property
    def path(self) -> Path:
        return self.store.path

    @property
    def config(self) -> PoetConfig:
        return self.store.config

    def last_iteration(self) -> int | None:
        """The last committed iteration, or None before the first."""
        return self.store.last_iteration()

    def state_digest(self) -> str:
        """A hash of all POET state (``RunStore.state_digest``), every blob it reads checked."""
        return self.store.state_digest()

    def rollout_fingerprint(self) -> str | None:
        """The fingerprint every worker of the run must show (None: not adopted yet)."""
        return self.store.rollout_fingerprint()

    def bans(self) -> list[Ban]:
        """The banned workers, oldest first."""
        return [Ban(row["worker_id"], row["host"], row["reason"], row["at"]) for row in self.store.bans()]

    def coordinator_state(self) -> CoordinatorState:
        """Whether a coordinator runs the run: exactly while it holds the run's lock, however busy.

        Its live update is read only then: a stopped or killed coordinator's last one says nothing now.
        """
        running = WriterLock.held(self.path)
        rows = list(self.store.db.query("SELECT * FROM live WHERE id = 0")) if running is not False else []
        if not rows:
            return CoordinatorState(running, None)
        row = rows[0]
        counters = json.loads(row.get("counters") or "{}")
        security = row.get("security") or "unknown"
        live = Live(row["workers"], row["listen"], security, counters, row["updated_at"])
        return CoordinatorState(running, live)

    # ------------------------------------------------------------ environments and scores

    def environments(self) -> list[Environment]:
        """Every environment ever admitted, by env id."""
        sql = f"SELECT {_ENVIRONMENT} FROM environments ORDER BY env_id"
        return [_environment(row) for row in self._rows(sql)]

    def environment(self, env_id: int) -> Environment:
        """Environment ``env_id`` (NotInRun if the run has none of that id)."""
        row = self._rows(f"SELECT {_ENVIRONMENT} FROM environments WHERE env_id = ?", [env_id]).fetchone()
        if row is None:
            known = [known_id for (known_id,) in self._rows("SELECT env_id FROM environments")]
            raise NotInRun(f"{self.path}: no environment {env_id} (environments: {id_list(known)})")
        return _environment(row)

    def scores(self, env_id: int | None = None, first: int = 0, last: int | None = None) -> list[Score]:
        """The scores recorded at iterations ``first`` to ``last`` (of ``env_id`` alone if given),
        by iteration and env id."""
        where, params = _between(first, last)
        if env_id is not None:
            where, params = f"{where} AND env_id = ?", [*params, env_id]
        sql = f"SELECT {_SCORE} FROM scores WHERE {where} ORDER BY iteration, env_id"
        return [_score(row) for row in self._rows(sql, params)]

    def latest_scores(self, env_id: int | None = None) -> dict[int, Score]:
        """Each scored environment's latest score (of ``env_id`` alone if given), by env id."""
        where, params = ("WHERE env_id = ?", [env_id]) if env_id is not None else ("", [])
        sql = (
            "SELECT s.iteration, s.env_id, s.score, s.steps, s.reached_end FROM scores s JOIN "
            f"(SELECT env_id, MAX(iteration) AS last FROM scores {where} GROUP BY env_id) m "
            "ON s.env_id = m.env_id AND s.iteration = m.last ORDER BY s.env_id"
        )
        return {score.env_id: score for score in map(_score, self._rows(sql, params))}

    # ------------------------------------------------------------ children and transfers

    def children(self, first: int = 0, last: int | None = None) -> list[ChildOutcome]:
        """The children considered at iterations ``first`` to ``last``, by iteration and index."""
        where, params = _between(first, last)
        sql = (
            "SELECT iteration, child, parent_id, encoding, seed, fate, parent_score, novelty, "
            f"transfer_score, env_id FROM children WHERE {where} ORDER BY iteration, child"
        )
        return [
            ChildOutcome(*row[:3], EnvEncoding.from_dict(json.loads(row[3])), row[4], Fate(row[5]), *row[6:])
            for row in self._rows(sql, params)
        ]

    def fates(self, first: int = 0, last: int | None = None) -> dict[int, dict[str, int]]:
        """How many children met each fate, by iteration (iterations without children left out)."""
        where, params = _between(first, last)
        sql = f"SELECT iteration, fate, COUNT(*) FROM children WHERE {where} GROUP BY iteration, fate"
        counted: dict[int, dict[str, int]] = {}
        for iteration, fate, n in self._rows(sql, params):
            counted.setdefault(iteration, {})[fate] = n
        return counted

    def fate_totals(self) -> dict[str, int]:
        """How many children of the whole run met each fate, by fate."""
        sql = "SELECT fate, COUNT(*) FROM children GROUP BY fate ORDER BY fate"
        return dict(self._rows(sql).fetchall())

    def candidates(self, accepted_only: bool = False) -> list[TransferCandidate]:
        """The transfer candidates (all of them, or the accepted ones), by iteration and attempt."""
        accepted = " WHERE accepted = 1" if accepted_only else ""
        sql = (
            "SELECT iteration, attempt, source_id, kind, score, target_score, accepted, target_id, child "
            f"FROM transfers{accepted} ORDER BY iteration, attempt"
        )
        return [
            TransferCandidate(*row[:3], CandidateKind(row[3]), *row[4:6], bool(row[6]), *row[7:])
            for row in self._rows(sql)
        ]

    def transfer_counts(self, first: int = 0, last: int | None = None) -> dict[int, TransferCounts]:
        """``TransferCounts`` of each iteration from ``first`` to ``last`` (iterations with no
        candidate left out), counted in SQL."""
        between, params = _between(first, last)
        counted: dict[int, TransferCounts] = {}

        def add(iteration: int, **counts: Any) -> None:
            counted[iteration] = counted.get(iteration, TransferCounts()) + TransferCounts(**counts)

        def rounds(whose: str, by: str) -> sqlite3.Cursor:  # a target's round, or a child's test
            return self._rows(
                "SELECT iteration, COUNT(*), COALESCE(SUM(ok), 0) FROM (SELECT iteration, "
                f"MAX(accepted) AS ok FROM transfers WHERE {whose} AND {between} GROUP BY iteration, {by}) "
                "GROUP BY iteration",
                params,
            )

        for iteration, targets, replaced in rounds("target_id IS NOT NULL", "target_id"):
            add(iteration, replacement_attempts=targets, replacements=replaced)
        for iteration, tests, given in rounds("target_id IS NULL", "child"):
            add(iteration, child_tests=tests, children_given_an_agent=given)
        for iteration, kind, candidates, accepted in self._rows(
            "SELECT iteration, kind, COUNT(*), COALESCE(SUM(accepted), 0) FROM transfers "
            f"WHERE target_id IS NOT NULL AND {between} GROUP BY iteration, kind",
            params,
        ):
            add(iteration, candidates_by_kind={kind: candidates}, accepted_by_kind={kind: accepted})
        for iteration, n in self._rows(
            "SELECT t.iteration, COUNT(*) FROM transfers t JOIN children c ON t.iteration = c.iteration "
            "AND t.child = c.child WHERE t.target_id IS NULL AND t.accepted = 1 "
            f"AND t.source_id != c.parent_id AND t.{between} GROUP BY t.iteration",
            params,
        ):
            add(iteration, children_agent_from_other_env=n)
        return dict(sorted(counted.items()))

    def transfer_totals(self) -> TransferCounts:
        """``TransferCounts`` of the whole run."""
        return sum(self.transfer_counts().values(), TransferCounts())

    # ------------------------------------------------------------ wall-clock data

    def iteration_log(self, first: int = 0, last: int | None = None) -> list[LoggedIteration]:
        """The timed iterations from ``first`` to ``last``, by iteration."""
        where, params = _between(first, last)
        sql = (
            "SELECT iteration, finished_at, seconds, episodes, env_steps, workers, processes "
            f"FROM iteration_log WHERE {where} ORDER BY iteration"
        )
        return [LoggedIteration(*row) for row in self._rows(sql, params)]

    # ------------------------------------------------------------ agents

    def snapshot_iterations(self, env_id: int | None = None) -> list[int]:
        """The iterations with a snapshot (of ``env_id``, if given)."""
        where, params = ("WHERE env_id = ?", [env_id]) if env_id is not None else ("", [])
        sql = f"SELECT DISTINCT iteration FROM snapshots {where} ORDER BY iteration"
        return [iteration for (iteration,) in self._rows(sql, params)]

    def agent(self, env_id: int, iteration: int | None = None) -> Agent:
        """The agent paired with ``env_id``: its latest parameters, or its snapshot at ``iteration``;
        its parameters are checked against their checksum (DamagedDatabase)."""
        env = self.environment(env_id)
        if iteration is None:
            pair = next(iter(self.store.db.query("SELECT * FROM pairs WHERE env_id = ?", [env_id])))
            theta, at, moment = self.store.checked("pairs", pair, "theta"), pair["updated_iteration"], "end"
            score = self.latest_scores(env_id).get(env_id)
        else:
            theta, at, moment = self._snapshot(env_id, iteration), iteration, "start"
            score = next(iter(self.scores(env_id, iteration, iteration)), None)
        recorded = (None, None, None) if score is None else (score.score, score.steps, score.iteration)
        parameters = np.frombuffer(theta, dtype="<f8").copy()
        return Agent(parameters, env.encoding, env.seed, self.config.max_steps, env_id, at, moment, *recorded)

    def _snapshot(self, env_id: int, iteration: int) -> bytes:
        sql = "SELECT * FROM snapshots WHERE env_id = ? AND iteration = ?"
        row = next(iter(self.store.db.query(sql, [env_id, iteration])), None)
        if row is None:
            listing = ", ".join(map(str, self.snapshot_iterations(env_id))) or "none"
            raise NotInRun(
                f"{self.path}: env {env_id} has no snapshot at iteration {iteration} "
                f"(snapshot iterations of env {env_id}: {listing}; "
                "leave out --iteration for its latest agent)"
            )
        return self.store.checked("snapshots", row, "theta")

    def active_agents(self, iteration: int | None = None) -> list[Agent]:
        """Every active pair's latest agent, or the snapshots at ``iteration`` (of the pairs active then)."""
        if iteration is None:
            env_ids = [env.env_id for env in self.environments() if env.active]
        else:
            sql = "SELECT env_id FROM snapshots WHERE iteration = ? ORDER BY env_id"
            env_ids = [env_id for (env_id,) in self._rows(sql, [iteration])]
        if not env_ids:
            taken = ", ".join(map(str, self.snapshot_iterations())) or "none"
            what = "no environment yet" if iteration is None else f"no snapshot at iteration {iteration}"
            raise NotInRun(f"{self.path}: {what} (snapshot iterations: {taken})")
        return [self.agent(env_id, iteration) for env_id in env_ids]
