"""What a direct-path run reports: the closest-to-target environment it reached, and the closest it solved.

*Reached* is the rule by which a run moves on: an evaluation on the environment scored at
least the reproduction threshold (200), the paper's "reaches the reproduction eligibility
threshold".  The paper's significance tests are on "the distance between the closest
environment reached by the control and the POET-generated target", so the report's
figures and tests use this one.  *Solved* is POET's (230 and the far end): a run moves
on at 200, so it rarely solves an environment before the target, and the closest solved
one is shown beside.  Both start at flat ground (the path's first environment) and keep
the later of equally close ones (further along the path).

This module is the one home of the rule: the direct-path runs apply it as they go, and a
database from before the reached columns existed is given them from its recorded scores.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from coordinator.algorithm.environments import normalized_distance
from protocol.encoding import FLAT, EnvEncoding


def reaches(score: float, threshold: float) -> bool:
    """Whether a score reached its environment: the reproduction threshold, at which a run moves on."""
    return score >= threshold


def closer(distance: float, best: float) -> bool:
    """Whether an environment at ``distance`` replaces the closest so far (ties: the later one)."""
    return distance <= best


def flat_start(target: EnvEncoding) -> tuple[EnvEncoding, float]:
    """Before anything is reached (or solved) the closest is flat ground, where every run starts."""
    return FLAT, normalized_distance(FLAT, target)


def closest_reached(
    path: Sequence[EnvEncoding], scores: Iterable[tuple[int, float]], target: EnvEncoding, threshold: float
) -> tuple[EnvEncoding, float]:
    """The closest environment of ``path`` that a run's ``scores`` ((env index, score), in ES step
    order) reached, flat ground if none: what the run would have recorded step by step."""
    encoding, distance = flat_start(target)
    for index, score in scores:
        here = normalized_distance(path[index], target)
        if reaches(score, threshold) and closer(here, distance):
            encoding, distance = path[index], here
    return encoding, distance
