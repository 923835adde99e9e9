"""One environment family, one novelty measure and one transfer rule of our own, to copy from.

Each is a few lines against its protocol (``poet_zenoh.EnvironmentFamily``,
``NoveltyMeasure``, ``TransferRule``), and ``register_examples`` gives them the names a
run's config uses (``terrain="roughness-ladder"``, ``novelty="mean-distance"``,
``transfer_rule="direct"``).  The tests run POET with each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from coordinator.algorithm.extensions import register_family, register_novelty, register_transfer_rule
from coordinator.algorithm.state import Candidate, CandidateKind
from protocol.encoding import FLAT, MAXIMA, EnvEncoding
from protocol.stable_random import StableRandom

__all__ = ["DirectOnly", "MeanDistance", "RoughnessLadder", "register_examples"]


@dataclass(frozen=True)
class RoughnessLadder:
    """An environment family of one gene: flat ground, then each child rougher than its parent by
    a random amount up to ``step`` (the paper's courses without stumps, gaps or stairs)."""

    step: float = 0.8

    def initial(self) -> EnvEncoding:
        return FLAT

    def mutate(self, parent: EnvEncoding, rng: StableRandom) -> EnvEncoding:
        rougher = round(parent.roughness + rng.uniform(0.0, self.step), 6)
        return EnvEncoding(roughness=min(rougher, MAXIMA["roughness"]))

    def duplicates(self, children: Sequence[EnvEncoding], known: Sequence[EnvEncoding]) -> list[bool]:
        seen, flags = {encoding.roughness for encoding in known}, []
        for child in children:
            flags.append(child.roughness in seen)
            seen.add(child.roughness)
        return flags


class MeanDistance:
    """Novelty as the mean roughness distance to every known environment (not the k nearest)."""

    def novelties(self, candidates: Sequence[EnvEncoding], known: Sequence[EnvEncoding]) -> list[float]:
        if not known:
            return [math.inf] * len(candidates)
        return [math.fsum(abs(c.roughness - k.roughness) for k in known) / len(known) for c in candidates]


class DirectOnly:
    """Transfer without proposals: only the other agents as they are (half a round's rollouts)."""

    kinds = (CandidateKind.DIRECT,)

    def choose(self, own_score: float, candidates: Sequence[Candidate]) -> Candidate | None:
        best = max(candidates, key=lambda candidate: candidate.score)
        return best if best.score > own_score else None


def register_examples() -> None:
    """Give the three their names (again: harmless)."""
    register_family("roughness-ladder", _ladder)
    register_novelty("mean-distance", _mean_distance)
    register_transfer_rule("direct", _direct_only)


def _ladder(config: object) -> RoughnessLadder:
    return RoughnessLadder()


def _mean_distance(config: object) -> MeanDistance:
    return MeanDistance()


def _direct_only(config: object) -> DirectOnly:
    return DirectOnly()
