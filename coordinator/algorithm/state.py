"""POET's state and what one iteration changes, as the algorithm sees them (no database in sight).

``RunState`` is what the main loop needs to go on; an ``IterationRecord`` is everything one
iteration changed, in typed records, for a store (``coordinator.storage``) to keep.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from coordinator.algorithm.environments import Fate
from coordinator.algorithm.es import OptimizerState
from protocol.encoding import EnvEncoding, is_solved


class CandidateKind(StrEnum):
    """How an agent is tried on a target (EVALUATE_CANDIDATES): as it is, or after one ES step there."""

    DIRECT = "direct"
    PROPOSAL = "proposal"


@dataclass(frozen=True)
class Candidate:
    """One agent tried on a target environment (EVALUATE_CANDIDATES), with its score there."""

    source_id: int
    kind: CandidateKind
    theta: np.ndarray
    score: float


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


@dataclass(frozen=True)
class Score:
    """An active agent's evaluation on its own environment, recorded for an iteration."""

    iteration: int
    env_id: int
    score: float
    steps: int
    reached_end: bool

    @property
    def solved(self) -> bool:
        return is_solved(self.score, self.reached_end)


@dataclass(frozen=True)
class TransferCandidate:
    """One agent tried on a target: an active pair's environment (``target_id``) in a transfer
    round, or a child's (``child``) in its admission test; ``accepted``: it became the target's."""

    iteration: int
    attempt: int
    source_id: int
    kind: CandidateKind
    score: float
    target_score: float | None
    accepted: bool
    target_id: int | None = None
    child: int | None = None


@dataclass(frozen=True)
class ChildOutcome:
    """A child considered in MUTATE_ENVS, and its fate (``env_id``: the environment it became)."""

    iteration: int
    child: int
    parent_id: int
    encoding: EnvEncoding
    seed: int
    fate: Fate
    parent_score: float | None
    novelty: float | None
    transfer_score: float | None
    env_id: int | None


@dataclass(frozen=True)
class IterationLog:
    """How an iteration went on the machines (not POET state)."""

    finished_at: float
    seconds: float
    episodes: int
    env_steps: int
    workers: int


@dataclass
class IterationRecord:
    """Everything one iteration changed, kept by a store in one transaction."""

    iteration: int
    state: RunState
    changed_pairs: list[Pair]
    scores: list[Score] = field(default_factory=list)
    children: list[ChildOutcome] = field(default_factory=list)
    transfers: list[TransferCandidate] = field(default_factory=list)
    snapshots: list[Pair] = field(default_factory=list)  # agents at the start of the iteration
    log: IterationLog | None = None
