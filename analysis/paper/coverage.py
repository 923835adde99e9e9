"""Coverage (the paper's §5.3, after Lehman and Stanley 2011) and the Table 2 classes a run solved.

The paper samples 1,000 challenging, 1,000 very challenging and 1,000 extremely
challenging environments "uniformly", and sums over them the normalized distance to
the nearest environment of those classes that a run created and solved: the lower the
sum, the better the run covers the space.  It does not say how a class is sampled; here:

- the space is the paper's E_Max box of the normalized distance: roughness in [0, 8],
  a gap interval ``0 <= lo <= hi <= 8`` and a stump interval ``0 <= lo <= hi <= 3``,
  every sampled course having all three types (stairs have no part in the distance);
- a draw is roughness = 8u and each interval the sorted pair of two uniforms scaled to
  its maximum, which is uniform over the box (the triangle ``lo <= hi`` for intervals);
- draws are classified by ``difficulty_class`` and each kept for its class until the
  class has its count (rejection sampling, so each class is sampled uniformly over its
  part of the box); draws below challenging are dropped.

The draws come from ``StableRandom`` with the fixed ``COVERAGE_SEED``, so the samples,
and with them every coverage, are the same on every host and NumPy release: runs
reported apart are compared on the same 3,000 points.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from analysis.report.summary import EnvSummary, difficulty_counts
from coordinator.algorithm.environments import (
    DIFFICULTY_CLASSES,
    DISTANCE_BETA,
    DISTANCE_MAXIMA,
    difficulty_class,
    distance_vector,
)
from protocol.encoding import EnvEncoding
from protocol.stable_random import StableRandom

COVERAGE_SEED = 2019
SAMPLES_PER_CLASS = 1000
COVERED_CLASSES: tuple[str, ...] = tuple(name for name in DIFFICULTY_CLASSES if name)
ROUGHNESS_MAX, GAP_MAX, STUMP_MAX = DISTANCE_MAXIMA[0], DISTANCE_MAXIMA[1], DISTANCE_MAXIMA[3]
_BATCH = 4096  # draws classified at a time


def _draws(rng: StableRandom, count: int) -> list[EnvEncoding]:
    """``count`` courses drawn uniformly from the E_Max box (5 uniforms each, in order)."""
    u = rng.uniforms(5 * count).reshape(count, 5)
    gaps, stumps = np.sort(u[:, 1:3], axis=1) * GAP_MAX, np.sort(u[:, 3:5], axis=1) * STUMP_MAX
    return [
        EnvEncoding(
            roughness=float(r), gap_width=(float(g[0]), float(g[1])), stump_height=(float(s[0]), float(s[1]))
        )
        for r, g, s in zip(u[:, 0] * ROUGHNESS_MAX, gaps, stumps)
    ]


@functools.cache
def class_samples(
    per_class: int = SAMPLES_PER_CLASS, seed: int = COVERAGE_SEED
) -> dict[str, tuple[EnvEncoding, ...]]:
    """``per_class`` courses of each of the three classes, sampled as the module says."""
    rng = StableRandom(seed)
    kept: dict[str, list[EnvEncoding]] = {name: [] for name in COVERED_CLASSES}
    while any(len(samples) < per_class for samples in kept.values()):
        for encoding in _draws(rng, _BATCH):
            samples = kept.get(difficulty_class(encoding))
            if samples is not None and len(samples) < per_class:
                samples.append(encoding)
    return {name: tuple(samples) for name, samples in kept.items()}


def nearest_distances(points: Sequence[EnvEncoding], others: Sequence[EnvEncoding]) -> np.ndarray:
    """Each point's normalized distance (``normalized_distance``) to the nearest of ``others``."""
    if not others:
        raise ValueError("no environment to measure the distance to")
    a = np.array([distance_vector(point) for point in points]).reshape(len(points), -1)
    b = np.array([distance_vector(other) for other in others])
    gaps = a[:, None, :] - b[None, :, :]
    return np.sqrt(np.sum(gaps * gaps, axis=2)).min(axis=1) / DISTANCE_BETA


def covering(envs: Sequence[EnvSummary]) -> list[EnvSummary]:
    """The environments that count for coverage: created and solved, and at least challenging."""
    return [env for env in envs if env.solved and env.difficulty_class is not None]


@dataclass(frozen=True)
class Coverage:
    """A run's coverage: per sampled class, each sample's distance to its nearest covering env.

    ``nearest`` is None when the run solved no environment of the three classes: there is
    nothing to measure from, and the coverage is undefined (shown as such, not as 0 or inf).
    """

    covering: int
    nearest: dict[str, np.ndarray] | None

    @property
    def per_sample(self) -> np.ndarray | None:
        """Every sample's nearest distance, the classes in Table 2 order (for Mann-Whitney U)."""
        return None if self.nearest is None else np.concatenate([self.nearest[c] for c in COVERED_CLASSES])

    @property
    def total(self) -> float | None:
        """The paper's coverage: the sum of the nearest distances (lower is better covered)."""
        return (
            None
            if self.nearest is None
            else float(sum(float(np.sum(self.nearest[c])) for c in COVERED_CLASSES))
        )


def coverage(envs: Sequence[EnvSummary], samples: dict[str, Sequence[EnvEncoding]] | None = None) -> Coverage:
    """The coverage of a run's environments over ``samples`` (default: ``class_samples()``)."""
    samples = class_samples() if samples is None else samples
    solved = [env.encoding for env in covering(envs)]
    if not solved:
        return Coverage(0, None)
    return Coverage(len(solved), {name: nearest_distances(samples[name], solved) for name in COVERED_CLASSES})


def solved_percentages(envs: Sequence[EnvSummary]) -> dict[str | None, float] | None:
    """Per Table 2 class (None: below challenging), its share of the solved environments in %.

    The paper's bar plot of POET against POET without transfer gives "the percentage of
    environments of different difficulty levels created and solved"; the whole is every
    environment the run solved.  A run that solved none has no shares (None), not 0% of
    every class: its group's spread leaves it out, as it does a run without coverage.
    """
    solved = [env for env in envs if env.solved]
    if not solved:
        return None
    return {name: 100.0 * n / len(solved) for name, n in difficulty_counts(solved).items()}
