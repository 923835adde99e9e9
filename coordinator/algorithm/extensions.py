"""POET's three points of extension: an environment family, a novelty measure, a transfer rule.

Each is a small protocol; a run names the ones it uses in its config (``terrain``,
``novelty``, ``transfer_rule``), looked up here by name, so that a resumed run uses the
same ones.  The built-in ones are the paper's: Table 1's obstacle courses, novelty as
the mean distance to the k nearest environments' encodings, and POET's transfer (the
best candidate, direct or proposed, replaces the agent if it beats it).  A user's own
is registered under a name (``register_family`` and its siblings) before a run that
names it is made or resumed; ``poet_zenoh.examples`` has one of each.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from coordinator.algorithm import environments
from coordinator.algorithm.state import Candidate, CandidateKind
from protocol.encoding import FLAT, EnvEncoding
from protocol.stable_random import StableRandom

if TYPE_CHECKING:  # the config names the extensions; the extensions are made from it
    from coordinator.config import PoetConfig


class EnvironmentFamily(Protocol):
    """How a kind of environment starts, mutates and is told apart from the others."""

    def initial(self) -> EnvEncoding:
        """The run's first environment."""

    def mutate(self, parent: EnvEncoding, rng: StableRandom) -> EnvEncoding:
        """A child of ``parent``; every random draw from ``rng`` (the run's seeded stream)."""

    def duplicates(self, children: Sequence[EnvEncoding], known: Sequence[EnvEncoding]) -> list[bool]:
        """Per child: whether it repeats a known environment or an earlier child (not admitted)."""


class NoveltyMeasure(Protocol):
    """How novel each candidate environment is against the known ones (higher: more novel)."""

    def novelties(self, candidates: Sequence[EnvEncoding], known: Sequence[EnvEncoding]) -> list[float]:
        """One value per candidate, a function of its arguments alone (the run stays reproducible)."""


class TransferRule(Protocol):
    """Which agents a target tries (``kinds``) and which, if any, replaces its own."""

    kinds: tuple[CandidateKind, ...]

    def choose(self, own_score: float, candidates: Sequence[Candidate]) -> Candidate | None:
        """The candidate that replaces the target's agent (scored ``own_score``), or None."""


@dataclass(frozen=True)
class Table1Courses:
    """The paper's obstacle courses (Table 1): flat ground first, the run's obstacle types mutated."""

    allowed: environments.ObstacleSet
    mutated_types: str

    def initial(self) -> EnvEncoding:
        return FLAT

    def mutate(self, parent: EnvEncoding, rng: StableRandom) -> EnvEncoding:
        return environments.mutate(parent, rng, self.allowed, self.mutated_types)

    def duplicates(self, children: Sequence[EnvEncoding], known: Sequence[EnvEncoding]) -> list[bool]:
        return environments.duplicate_flags(children, known)


@dataclass(frozen=True)
class NearestEncodings:
    """The paper's novelty: mean distance of the encodings to the ``k`` nearest known ones."""

    k: int

    def novelties(self, candidates: Sequence[EnvEncoding], known: Sequence[EnvEncoding]) -> list[float]:
        return environments.novelties(candidates, known, self.k)


class BestCandidate:
    """POET's transfer: the best-scoring candidate, direct or proposed, if it beats the agent;
    ties go to the earliest candidate (a fixed order)."""

    kinds = (CandidateKind.DIRECT, CandidateKind.PROPOSAL)

    def choose(self, own_score: float, candidates: Sequence[Candidate]) -> Candidate | None:
        best = max(candidates, key=lambda candidate: candidate.score)
        return best if best.score > own_score else None


FAMILIES: dict[str, Callable[[PoetConfig], EnvironmentFamily]] = {
    "table1": lambda config: Table1Courses(
        environments.parse_obstacles(config.obstacles), config.mutated_types
    ),
}
NOVELTY_MEASURES: dict[str, Callable[[PoetConfig], NoveltyMeasure]] = {
    "params": lambda config: NearestEncodings(config.novelty_k),
}
TRANSFER_RULES: dict[str, Callable[[PoetConfig], TransferRule]] = {
    "original": lambda config: BestCandidate(),
}


def register_family(name: str, make: Callable[[PoetConfig], EnvironmentFamily]) -> None:
    """Make ``terrain = name`` a run's environment family: ``make(config)`` builds it."""
    _register(FAMILIES, "environment family", name, make)


def register_novelty(name: str, make: Callable[[PoetConfig], NoveltyMeasure]) -> None:
    """Make ``novelty = name`` a run's novelty measure: ``make(config)`` builds it."""
    _register(NOVELTY_MEASURES, "novelty measure", name, make)


def register_transfer_rule(name: str, make: Callable[[PoetConfig], TransferRule]) -> None:
    """Make ``transfer_rule = name`` a run's transfer rule: ``make(config)`` builds it."""
    _register(TRANSFER_RULES, "transfer rule", name, make)


def _register(table: dict, what: str, name: str, make: Callable) -> None:
    if not isinstance(name, str) or not name or name in table and table[name] is not make:
        raise ValueError(f"{what} {name!r}: the name is empty or taken")
    table[name] = make
