"""Pure environment-generation logic of POET: mutation, novelty, the minimal criterion, admission.

Everything here is a deterministic function of its arguments (randomness comes only from the
``StableRandom`` passed in), so the main loop can record its inputs and a resumed run makes
exactly the same decisions.  Nothing here runs rollouts: the loop evaluates agents and hands
the scores to these functions.

One reproduction step (MUTATE_ENVS, paper supplement) composes as::

    parents = choose_parents(eligible_parents(scores), max_children, rng)
    children = [mutate(encoding_of[p], rng, obstacles) for p in parents]
    duplicates = duplicate_flags(children, active_and_archived)
    # evaluate the parent's agent on every non-duplicate child (None for duplicates)
    screened = screen_children(duplicates, parent_scores)
    survivors = [i for i, fate in enumerate(screened) if fate is None]
    ranked = [survivors[j] for j in rank_by_novelty([children[i] for i in survivors], existing)]
    transferred = []
    while (child := next_to_transfer(ranked, transferred, max_admitted)) is not None:
        transferred.append(best_score_of_transfer_test(child))      # EVALUATE_CANDIDATES
    fates = combine_fates(screened, select_admitted(ranked, transferred, max_admitted))
    archive(oldest_to_archive(active_ids_after_admission, capacity))
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from protocol.encoding import (
    GENE_KEYS,
    INITIAL_VALUES,
    MAXIMA,
    MUTATION_STEPS,
    ROUGHNESS_STEP_MAX,
    EnvEncoding,
    Interval,
)
from protocol.stable_random import StableRandom

# The paper's defaults (MUTATE_ENVS and §4.2); the run configuration may override them.
DEFAULT_MC_LOWER = 50.0
DEFAULT_MC_UPPER = 300.0
DEFAULT_REPRO_THRESHOLD = 200.0
DEFAULT_NOVELTY_K = 5

# "independently picking ... some or all the available parameters": each allowed gene is
# picked with this probability, and the draw is repeated until at least one gene is picked.
GENE_PICK_PROBABILITY = 0.5

# Interval genes live on a grid of their mutation step; rounding after every move keeps a
# value reached by different paths the same float, so duplicate detection by equality works.
_GRID_DECIMALS = 10

# Obstacle names of the ``--obstacles`` setting and the genes each one lets mutate.
OBSTACLE_GENES: dict[str, tuple[str, ...]] = {
    "roughness": ("roughness",),
    "stump": ("stump_height",),
    "gap": ("gap_width",),
    "stairs": ("step_height", "step_number"),
}

# Fates recorded for parents (NOT_ELIGIBLE) and children (all others).
NOT_ELIGIBLE = "not_eligible"
DUPLICATE = "duplicate"
FAILED_MC = "failed_mc"
FAILED_MC_AFTER_TRANSFER = "failed_mc_after_transfer"
ADMITTED = "admitted"
OVER_CAP = "over_cap"
FATES = (NOT_ELIGIBLE, DUPLICATE, FAILED_MC, FAILED_MC_AFTER_TRANSFER, ADMITTED, OVER_CAP)
CHILD_FATES = FATES[1:]

# Table 2 of the paper: top of the stump-height range, top of the gap-width range, roughness.
DIFFICULTY_THRESHOLDS = {"stump_height": 2.4, "gap_width": 6.0, "roughness": 4.5}
DIFFICULTY_CLASSES: tuple[str | None, ...] = (
    None,
    "challenging",
    "very challenging",
    "extremely challenging",
)


# --- which genes may mutate -------------------------------------------------------------------


@dataclass(frozen=True)
class ObstacleSet:
    """The obstacle types whose genes may mutate in a run (a run setting; default all)."""

    names: frozenset[str] = frozenset(OBSTACLE_GENES)

    def __post_init__(self) -> None:
        names = frozenset(self.names)
        if not names:
            raise ValueError(f"obstacle set is empty; choose from {', '.join(OBSTACLE_GENES)}")
        unknown = sorted(names.difference(OBSTACLE_GENES))
        if unknown:
            raise ValueError(
                f"unknown obstacle type(s) {', '.join(unknown)}; known types are {', '.join(OBSTACLE_GENES)}"
            )
        object.__setattr__(self, "names", names)

    @property
    def genes(self) -> tuple[str, ...]:
        """The genes that may mutate, in ``GENE_KEYS`` order (the order random draws use)."""
        allowed = {gene for name in self.names for gene in OBSTACLE_GENES[name]}
        return tuple(gene for gene in GENE_KEYS if gene in allowed)

    def __str__(self) -> str:
        """The canonical ``--obstacles`` text, so equal sets are stored as equal strings."""
        return ",".join(name for name in OBSTACLE_GENES if name in self.names)


ALL_OBSTACLES = ObstacleSet()


def parse_obstacles(text: str) -> ObstacleSet:
    """Parse ``--obstacles`` text such as ``"stump,gap,roughness"`` (commas, spaces allowed)."""
    parts = [part.strip() for part in text.split(",")]
    if all(not part for part in parts):
        raise ValueError(f"--obstacles is empty; choose from {', '.join(OBSTACLE_GENES)}")
    if any(not part for part in parts):
        raise ValueError(f"--obstacles {text!r} has an empty name between commas")
    return ObstacleSet(frozenset(parts))


# --- mutation (§4.2, Table 1) -----------------------------------------------------------------


def mutate(parent: EnvEncoding, rng: StableRandom, allowed: ObstacleSet = ALL_OBSTACLES) -> EnvEncoding:
    """A child of ``parent``: some or all allowed genes mutated per Table 1.

    Random draws, in order: the gene picks (one ``random()`` per allowed gene, repeated until
    one is picked), then each picked gene's draws in ``GENE_KEYS`` order.  A child can still
    equal its parent when every picked gene is pinned at a bound; the duplicate screen drops it.
    """
    values = {gene: getattr(parent, gene) for gene in GENE_KEYS}
    for gene in _pick_genes(allowed.genes, rng):
        if gene == "roughness":
            values[gene] = _mutate_roughness(values[gene], rng)
        elif gene == "step_number":
            values[gene] = _mutate_step_number(values[gene], rng)
        else:
            values[gene] = _mutate_interval(gene, values[gene], rng)
    if values["step_number"] is not None and values["step_height"] is None:
        # A stair count without a stair height is not a valid encoding: stairs appear whole.
        values["step_height"] = INITIAL_VALUES["step_height"]
    return EnvEncoding(**values)


def _pick_genes(genes: Sequence[str], rng: StableRandom) -> tuple[str, ...]:
    """Each gene independently with probability 1/2, redrawn until at least one is picked."""
    while True:
        picked = tuple(gene for gene in genes if rng.random() < GENE_PICK_PROBABILITY)
        if picked:
            return picked


def _random_sign(rng: StableRandom) -> int:
    return 1 if rng.random() < 0.5 else -1


def _mutate_roughness(value: float, rng: StableRandom) -> float:
    """0 (flat) starts at U(0, 0.6); otherwise add or subtract U(0, 0.6), clipped to [0, 10]."""
    if value == 0.0:
        return rng.uniform(0.0, ROUGHNESS_STEP_MAX)
    sign = _random_sign(rng)
    return min(max(value + sign * rng.uniform(0.0, ROUGHNESS_STEP_MAX), 0.0), MAXIMA["roughness"])


def _mutate_interval(gene: str, interval: Interval | None, rng: StableRandom) -> Interval:
    """Absent starts at Table 1's initial interval; else lo and hi each move by -step, 0 or +step.

    The two moves are redrawn while both are 0.  Each end is clipped to [0, max]; when the lo
    end passes the hi end the pair is sorted, which keeps both ends on the step grid.
    """
    if interval is None:
        return INITIAL_VALUES[gene]
    step, top = MUTATION_STEPS[gene], MAXIMA[gene]
    lo_move, hi_move = _interval_moves(rng)
    lo = _moved(interval[0], lo_move * step, top)
    hi = _moved(interval[1], hi_move * step, top)
    return (min(lo, hi), max(lo, hi))


def _interval_moves(rng: StableRandom) -> tuple[int, int]:
    while True:
        lo_move, hi_move = rng.integers(-1, 2), rng.integers(-1, 2)
        if lo_move or hi_move:
            return lo_move, hi_move


def _moved(value: float, delta: float, top: float) -> float:
    return min(max(round(value + delta, _GRID_DECIMALS), 0.0), top)


def _mutate_step_number(value: int | None, rng: StableRandom) -> int:
    """Absent starts at 1; otherwise +1 or -1, clipped to [1, 9]."""
    if value is None:
        return int(INITIAL_VALUES["step_number"])
    return min(max(value + _random_sign(rng), 1), int(MAXIMA["step_number"]))


# --- duplicates and the minimal criterion -------------------------------------------------------


def duplicate_flags(children: Sequence[EnvEncoding], existing: Iterable[EnvEncoding]) -> list[bool]:
    """Per child: its genes equal an existing (active or archived) env's or an earlier child's."""
    seen = set(existing)
    flags = []
    for child in children:
        flags.append(child in seen)
        seen.add(child)
    return flags


def minimal_criterion(score: float, lower: float = DEFAULT_MC_LOWER, upper: float = DEFAULT_MC_UPPER) -> bool:
    """Not too hard, not too easy: ``lower <= score <= upper`` (inclusive; NaN fails)."""
    return lower <= score <= upper


def screen_children(
    duplicates: Sequence[bool],
    parent_scores: Sequence[float | None],
    lower: float = DEFAULT_MC_LOWER,
    upper: float = DEFAULT_MC_UPPER,
) -> list[str | None]:
    """Per child: ``DUPLICATE``, ``FAILED_MC`` (parent's agent on the child) or None (survives).

    Duplicates are screened first so the loop need not evaluate them: their score may be None.
    """
    if len(duplicates) != len(parent_scores):
        raise ValueError(f"{len(duplicates)} duplicate flags but {len(parent_scores)} scores")
    fates: list[str | None] = []
    for index, (duplicate, score) in enumerate(zip(duplicates, parent_scores)):
        if duplicate:
            fates.append(DUPLICATE)
        elif score is None:
            raise ValueError(f"child {index} is not a duplicate but has no score")
        else:
            fates.append(None if minimal_criterion(score, lower, upper) else FAILED_MC)
    return fates


# --- novelty (supplement, "Producing New Environments") ------------------------------------------


def novelties(
    candidates: Sequence[EnvEncoding], others: Sequence[EnvEncoding], k: int = DEFAULT_NOVELTY_K
) -> list[float]:
    """Each candidate's novelty against ``others`` (all active and archived environments).

    Novelty is the mean L2 distance between gene vectors to the k nearest others (all of them
    when fewer than k); with no others every candidate is maximally novel (``inf``).
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if not others:
        return [math.inf] * len(candidates)
    matrix = np.array([other.gene_vector() for other in others])
    return [_mean_nearest(candidate.gene_vector(), matrix, k) for candidate in candidates]


def novelty(candidate: EnvEncoding, others: Sequence[EnvEncoding], k: int = DEFAULT_NOVELTY_K) -> float:
    """One candidate's novelty; see ``novelties``."""
    return novelties([candidate], others, k)[0]


def _mean_nearest(vector: np.ndarray, matrix: np.ndarray, k: int) -> float:
    """Mean distance to the k nearest rows, identical on every host.

    Novelty decides which child is admitted, so its value must not depend on NumPy's SIMD
    summation order: the squares are added column by column and the mean uses ``math.fsum``.
    Equal distances are interchangeable, so ties among neighbours cannot change the result.
    """
    squares = (matrix - vector) ** 2
    total = squares[:, 0].copy()
    for column in range(1, squares.shape[1]):
        total += squares[:, column]
    nearest = np.sort(np.sqrt(total))[:k]
    return math.fsum(nearest.tolist()) / len(nearest)


def rank_by_novelty(
    candidates: Sequence[EnvEncoding], others: Sequence[EnvEncoding], k: int = DEFAULT_NOVELTY_K
) -> list[int]:
    """Indices into ``candidates``, most novel first; equal novelty keeps the earlier candidate first."""
    values = novelties(candidates, others, k)
    return sorted(range(len(values)), key=lambda index: -values[index])


# --- admission after the transfer test (MUTATE_ENVS, its loop over ranked children) ---


def next_to_transfer(
    ranked: Sequence[int],
    transferred_scores: Sequence[float],
    max_admitted: int,
    lower: float = DEFAULT_MC_LOWER,
    upper: float = DEFAULT_MC_UPPER,
) -> int | None:
    """The child whose transfer test is needed next, or None when admission is decided.

    ``transferred_scores[i]`` is the best score of the transfer test on ``ranked[i]``; tests
    stop once ``max_admitted`` children passed the MC again (MUTATE_ENVS's break).
    """
    return _walk_ranked(ranked, transferred_scores, max_admitted, lower, upper)[1]


def select_admitted(
    ranked: Sequence[int],
    transferred_scores: Sequence[float],
    max_admitted: int,
    lower: float = DEFAULT_MC_LOWER,
    upper: float = DEFAULT_MC_UPPER,
) -> list[tuple[int, str]]:
    """``(child, fate)`` for every ranked child, in novelty order.

    In order each tested child is ``ADMITTED`` if its best transferred score passes the MC,
    else ``FAILED_MC_AFTER_TRANSFER``; once ``max_admitted`` are admitted the rest are
    ``OVER_CAP`` (scores given for them are ignored, as MUTATE_ENVS would not test them).
    """
    decided, needed = _walk_ranked(ranked, transferred_scores, max_admitted, lower, upper)
    if needed is not None:
        raise ValueError(f"admission is not decided: child {needed} needs its transfer test first")
    return decided


def _walk_ranked(
    ranked: Sequence[int], scores: Sequence[float], max_admitted: int, lower: float, upper: float
) -> tuple[list[tuple[int, str]], int | None]:
    """The fates decided by ``scores`` and the first ranked child still lacking a score."""
    if max_admitted < 0:
        raise ValueError(f"max_admitted must not be negative, got {max_admitted}")
    if len(scores) > len(ranked):
        raise ValueError(f"{len(scores)} transfer scores for {len(ranked)} ranked children")
    decided: list[tuple[int, str]] = []
    admitted = 0
    for position, child in enumerate(ranked):
        if admitted >= max_admitted:
            decided.append((child, OVER_CAP))
        elif position >= len(scores):
            return decided, child
        elif minimal_criterion(scores[position], lower, upper):
            decided.append((child, ADMITTED))
            admitted += 1
        else:
            decided.append((child, FAILED_MC_AFTER_TRANSFER))
    return decided, None


def combine_fates(screened: Sequence[str | None], decided: Iterable[tuple[int, str]]) -> list[str]:
    """Every child's fate, in creation order: the screen's, else the admission step's."""
    admission = dict(decided)
    fates = []
    for child, screen_fate in enumerate(screened):
        fate = admission.pop(child, None)
        if (screen_fate is None) == (fate is None):
            raise ValueError(f"child {child} needs exactly one fate: screen {screen_fate}, admission {fate}")
        fates.append(screen_fate or fate)
    if admission:
        raise ValueError(f"admission fates for unknown children {sorted(admission)}")
    return fates


# --- parents and the archive -----------------------------------------------------------------------


def eligible_parents(scores: Mapping[int, float], threshold: float = DEFAULT_REPRO_THRESHOLD) -> list[int]:
    """Ids of the environments whose paired agent scores at least ``threshold``, sorted."""
    return sorted(env_id for env_id, score in scores.items() if score >= threshold)


def choose_parents(eligible: Iterable[int], count: int, rng: StableRandom) -> list[int]:
    """``count`` parents drawn uniformly with replacement from ``eligible`` (sorted first, so
    the draw does not depend on the caller's ordering)."""
    pool = sorted(eligible)
    if count < 0:
        raise ValueError(f"count must not be negative, got {count}")
    if count and not pool:
        raise ValueError("no eligible parents to choose from")
    return [pool[rng.integers(0, len(pool))] for _ in range(count)]


def oldest_to_archive(active_ids_in_creation_order: Sequence[int], capacity: int) -> list[int]:
    """The oldest active ids that must move to the archive to get back within ``capacity``."""
    if capacity < 1:
        raise ValueError(f"capacity must be at least 1, got {capacity}")
    excess = len(active_ids_in_creation_order) - capacity
    return list(active_ids_in_creation_order[: max(excess, 0)])


# --- difficulty (Table 2) ----------------------------------------------------------------------


def difficulty(encoding: EnvEncoding) -> int:
    """How many of Table 2's three conditions hold (0-3)."""
    conditions = (
        encoding.stump_height is not None
        and encoding.stump_height[1] >= DIFFICULTY_THRESHOLDS["stump_height"],
        encoding.gap_width is not None and encoding.gap_width[1] >= DIFFICULTY_THRESHOLDS["gap_width"],
        encoding.roughness >= DIFFICULTY_THRESHOLDS["roughness"],
    )
    return sum(conditions)


def difficulty_class(encoding: EnvEncoding) -> str | None:
    """The paper's class name for ``difficulty`` (None when no condition holds)."""
    return DIFFICULTY_CLASSES[difficulty(encoding)]
