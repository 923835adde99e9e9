"""POET over Zenoh as a library: run, step and read POET runs from Python (the public API).

Everything a user may import is named in ``__all__`` here and in the submodules
``poet_zenoh.examples`` (an environment family, a novelty measure and a transfer rule of
our own) and ``poet_zenoh.testing`` (stand-in workers and loopback helpers for tests). The
command lines are layers over the same pieces.

    import poet_zenoh as poet

    with poet.Run.open("run.sqlite", poet.preset("default", seed=1), workers=2) as run:
        record = run.step()                       # one iteration, committed
    with poet.read_run("run.sqlite") as reader:  # any run, coordinator running or not
        print([score.score for score in reader.latest_scores()])
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from pathlib import Path

from coordinator.algorithm.extensions import (
    EnvironmentFamily,
    NoveltyMeasure,
    TransferRule,
    register_family,
    register_novelty,
    register_transfer_rule,
)
from coordinator.algorithm.state import (
    Candidate,
    CandidateKind,
    ChildOutcome,
    IterationLog,
    IterationRecord,
    Pair,
    RunState,
    Score,
    TransferCandidate,
)
from coordinator.config import SETTINGS, ConfigError, PoetConfig, build_config
from coordinator.experiments.store import Definition, ExperimentStore, RunOutcome
from coordinator.service import ResultsRevoked, Rollouts, RolloutService
from coordinator.storage import StoreError
from coordinator.storage.reader import Agent, Environment, RunReader
from poet_zenoh.run import Run
from protocol.controller import PARAMETER_COUNT, initial_parameters
from protocol.encoding import FLAT, EnvEncoding, is_solved
from protocol.errors import PoetError
from worker import ENV_ID
from worker.rollouts.rollout import RolloutResult, rollout, rollout_batch

__all__ = [
    "ENV_ID",
    "FLAT",
    "PARAMETER_COUNT",
    "SETTINGS",
    "Agent",
    "Candidate",
    "CandidateKind",
    "ChildOutcome",
    "ConfigError",
    "Definition",
    "EnvEncoding",
    "Environment",
    "EnvironmentFamily",
    "IterationLog",
    "IterationRecord",
    "NoveltyMeasure",
    "Pair",
    "PoetConfig",
    "PoetError",
    "ResultsRevoked",
    "RolloutResult",
    "RolloutService",
    "Rollouts",
    "Run",
    "RunOutcome",
    "RunReader",
    "RunState",
    "Score",
    "StoreError",
    "TransferCandidate",
    "TransferRule",
    "initial_parameters",
    "is_solved",
    "preset",
    "read_experiment",
    "read_run",
    "register_family",
    "register_novelty",
    "register_transfer_rule",
    "rollout",
    "rollout_batch",
]


def preset(name: str = "default", **settings: object) -> PoetConfig:
    """A config: the preset (``default`` or ``paper``) with ``settings`` by their flags' names."""
    return build_config(name, {}, settings)


def read_run(path: str | Path) -> AbstractContextManager[RunReader]:
    """A run's database, read-only, as one consistent snapshot: ``with read_run(db) as reader``."""
    return RunReader.open(Path(path))


def read_experiment(path: str | Path) -> tuple[Definition, list[RunOutcome]]:
    """A control experiment's definition and what each of its runs reached (read-only)."""
    store = ExperimentStore.open(Path(path), readonly=True)
    try:
        return store.read()
    finally:
        store.close()
