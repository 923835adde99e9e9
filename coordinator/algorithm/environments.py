"""Pure environment-generation logic of POET: mutation, novelty, the minimal criterion, admission.

Everything here is a deterministic function of its arguments (randomness comes only from the
``StableRandom`` passed in), so the main loop can record its inputs and a resumed run makes
exactly the same decisions.  Nothing here runs rollouts: the loop evaluates agents and hands
the scores to these functions.

One reproduction step (MUTATE_ENVS, paper supplement) composes as::

    parents = choose_parents(eligible_parents(scores), max_children, rng)
    children = [mutate(encoding_of[p], rng, obstacles, mutated_types) for p in parents]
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
from enum import StrEnum

import numpy as np

from protocol.encoding import (
    GENE_KEYS,
    GENE_VECTOR_NAMES,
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

# How the obstacle types a child mutates are picked (``--mutated-types``).  "some" is the
# paper's "independently picking ... some or all": each allowed type with probability 1/2,
# redrawn until at least one is picked.  "all" mutates every allowed type every time, as the
# authors' code does.
MUTATED_TYPES = ("some", "all")
TYPE_PICK_PROBABILITY = 0.5

# Interval genes live on a grid of their mutation step; rounding after every move keeps a
# value reached by different paths the same float, so duplicate detection by equality works.
_GRID_DECIMALS = 10

# Obstacle names of the ``--obstacles`` setting and the genes of each.  Types, not genes, are
# picked, so stairs (two genes) are picked as often as any other type.
OBSTACLE_GENES: dict[str, tuple[str, ...]] = {
    "roughness": ("roughness",),
    "stump": ("stump_height",),
    "gap": ("gap_width",),
    "stairs": ("step_height", "step_number"),
}

# Novelty measures every gene in its mean mutation step (Table 1: 0.2 for stump and step
# heights, 0.4 for gap widths, 1 for the step number, 0.3 = the mean of uniform(0, 0.6) for
# roughness), so one mutation moves a child about one unit whichever gene it moves.
NOVELTY_UNITS = np.array(
    [
        ROUGHNESS_STEP_MAX / 2
        if name == "roughness"
        else MUTATION_STEPS[name.removesuffix("_lo").removesuffix("_hi")]
        for name in GENE_VECTOR_NAMES
    ]
)
_STEP_NUMBER_ENTRY = GENE_VECTOR_NAMES.index("step_number")

GeneValue = float | int | Interval | None


class Fate(StrEnum):
    """What became of a child in MUTATE_ENVS (stored as its value in ``children.fate``)."""

    DUPLICATE = "duplicate"
    FAILED_MC = "failed_mc"
    FAILED_MC_AFTER_TRANSFER = "failed_mc_after_transfer"
    ADMITTED = "admitted"
    OVER_CAP = "over_cap"


CHILD_FATES = tuple(Fate)

# Table 2 of the paper: top of the stump-height range, top of the gap-width range, roughness.
DIFFICULTY_THRESHOLDS = {"stump_height": 2.4, "gap_width": 6.0, "roughness": 4.5}
DIFFICULTY_CLASSES: tuple[str | None, ...] = (
    None,
    "challenging",
    "very challenging",
    "extremely challenging",
)


# --- which obstacle types may mutate ----------------------------------------------------------


@dataclass(frozen=True)
class ObstacleSet:
    """The obstacle types that may mutate in a run (a run setting; default all four)."""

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
    def types(self) -> tuple[str, ...]:
        """The allowed types in ``OBSTACLE_GENES`` order (the order random draws use)."""
        return tuple(name for name in OBSTACLE_GENES if name in self.names)

    def __str__(self) -> str:
        """The canonical ``--obstacles`` text, so equal sets are stored as equal strings."""
        return ",".join(self.types)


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


def mutate(
    parent: EnvEncoding, rng: StableRandom, allowed: ObstacleSet = ALL_OBSTACLES, mutated_types: str = "some"
) -> EnvEncoding:
    """A child of ``parent``: every picked obstacle type takes one mutation step of Table 1.

    A picked type that the parent lacks starts at Table 1's initial values (stairs: both
    genes at once).  Otherwise one of its genes "either adds or subtracts" its step: the move
    is drawn uniformly among that type's one-step moves that keep every gene in range
    (``_moves``).  Every gene in range has such a move, so a picked type always changes.
    Random draws, in order: the type picks (``_pick_types``), then for each picked type in
    ``OBSTACLE_GENES`` order roughness's step size and one choice among the valid moves; a
    type that starts draws nothing.
    """
    values = {gene: getattr(parent, gene) for gene in GENE_KEYS}
    for name in _pick_types(allowed, mutated_types, rng):
        values.update(_mutate_type(name, values, rng))
    return EnvEncoding(**values)


def _pick_types(allowed: ObstacleSet, mutated_types: str, rng: StableRandom) -> tuple[str, ...]:
    """The types to mutate: all of them, or each with probability 1/2 until one is picked."""
    if mutated_types == "all":
        return allowed.types
    if mutated_types != "some":
        raise ValueError(f"mutated types must be one of {', '.join(MUTATED_TYPES)}, got {mutated_types!r}")
    while True:
        picked = tuple(name for name in allowed.types if rng.random() < TYPE_PICK_PROBABILITY)
        if picked:
            return picked


def _mutate_type(name: str, values: Mapping[str, GeneValue], rng: StableRandom) -> dict[str, GeneValue]:
    """The genes of type ``name`` that change: its initial values, or one gene's one-step move."""
    genes = OBSTACLE_GENES[name]
    if name != "roughness" and values[genes[0]] is None:
        return {gene: INITIAL_VALUES[gene] for gene in genes}
    moves = [move for gene in genes for move in _moves(gene, values[gene], rng)]
    gene, value = moves[rng.integers(0, len(moves))]
    return {gene: value}


def _moves(gene: str, value: GeneValue, rng: StableRandom) -> list[tuple[str, GeneValue]]:
    """``(gene, new value)`` for each one-step move of ``gene`` that stays in range.

    Roughness adds or subtracts one uniform(0, 0.6) step (drawn here) within [0, 10]; from
    flat ground only the addition is valid, which is Table 1's initial uniform(0, 0.6).  The
    step number adds or subtracts 1 within [1, 9].  An interval moves its lo or its hi end by
    one step, keeping ``0 <= lo <= hi <= max``.
    """
    top = MAXIMA[gene]
    if gene == "roughness":
        step = rng.uniform(0.0, ROUGHNESS_STEP_MAX)
        return [(gene, moved) for moved in (value + step, value - step) if 0.0 <= moved <= top]
    if gene == "step_number":
        return [(gene, moved) for moved in (value + 1, value - 1) if 1 <= moved <= top]
    step, (lo, hi) = MUTATION_STEPS[gene], value
    candidates = (
        (on_grid(lo - step), hi),
        (on_grid(lo + step), hi),
        (lo, on_grid(hi - step)),
        (lo, on_grid(hi + step)),
    )
    return [(gene, (a, b)) for a, b in candidates if 0.0 <= a <= b <= top]


def on_grid(value: float) -> float:
    """An interval end moved by steps, rounded so that every path to it gives the same float."""
    return round(value, _GRID_DECIMALS)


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
) -> list[Fate | None]:
    """Per child: ``DUPLICATE``, ``FAILED_MC`` (parent's agent on the child) or None (survives).

    Duplicates are screened first so the loop need not evaluate them: their score may be None.
    """
    if len(duplicates) != len(parent_scores):
        raise ValueError(f"{len(duplicates)} duplicate flags but {len(parent_scores)} scores")
    fates: list[Fate | None] = []
    for index, (duplicate, score) in enumerate(zip(duplicates, parent_scores)):
        if duplicate:
            fates.append(Fate.DUPLICATE)
        elif score is None:
            raise ValueError(f"child {index} is not a duplicate but has no score")
        else:
            fates.append(None if minimal_criterion(score, lower, upper) else Fate.FAILED_MC)
    return fates


# --- novelty (supplement, "Producing New Environments") ------------------------------------------


def novelties(
    candidates: Sequence[EnvEncoding], others: Sequence[EnvEncoding], k: int = DEFAULT_NOVELTY_K
) -> list[float]:
    """Each candidate's novelty against ``others`` (all active and archived environments).

    Novelty is the mean L2 distance between ``novelty_vector``s to the k nearest others (all
    of them when fewer than k); with no others every candidate is maximally novel (``inf``).
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if not others:
        return [math.inf] * len(candidates)
    matrix = np.array([novelty_vector(other) for other in others])
    return [_mean_nearest(novelty_vector(candidate), matrix, k) for candidate in candidates]


def novelty_vector(encoding: EnvEncoding) -> np.ndarray:
    """The gene vector in ``NOVELTY_UNITS``, the step number counted from Table 1's initial 1.

    A course without stairs counts as one step of height 0, so the step number adds nothing
    until a staircase gets its second step: a first stump, gap or staircase is 2 units from
    flat ground (the top of Table 1's initial interval is two steps), a first roughness
    uniform(0, 2).  Unscaled, a first staircase was 1.08 from flat ground against a gap's
    0.8 and a stump's 0.4, and stairs children won every novelty ranking.
    """
    vector = encoding.gene_vector()
    if encoding.step_number is None:
        vector[_STEP_NUMBER_ENTRY] = INITIAL_VALUES["step_number"]
    return vector / NOVELTY_UNITS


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
) -> list[tuple[int, Fate]]:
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
) -> tuple[list[tuple[int, Fate]], int | None]:
    """The fates decided by ``scores`` and the first ranked child still lacking a score."""
    if max_admitted < 0:
        raise ValueError(f"max_admitted must not be negative, got {max_admitted}")
    if len(scores) > len(ranked):
        raise ValueError(f"{len(scores)} transfer scores for {len(ranked)} ranked children")
    decided: list[tuple[int, Fate]] = []
    admitted = 0
    for position, child in enumerate(ranked):
        if admitted >= max_admitted:
            decided.append((child, Fate.OVER_CAP))
        elif position >= len(scores):
            return decided, child
        elif minimal_criterion(scores[position], lower, upper):
            decided.append((child, Fate.ADMITTED))
            admitted += 1
        else:
            decided.append((child, Fate.FAILED_MC_AFTER_TRANSFER))
    return decided, None


def combine_fates(screened: Sequence[Fate | None], decided: Iterable[tuple[int, Fate]]) -> list[Fate]:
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


# --- distance between courses (the direct-path section) ---------------------------------------

# The paper's E_Max for its normalized distance: roughness 8, gap 8, stump 3 (both interval
# ends); beta = sqrt(5) makes the distance from flat ground to E_Max exactly 1.  Only these
# five genes count: the paper defines the distance on its stumps-gaps-roughness runs.
DISTANCE_MAXIMA = np.array([8.0, 8.0, 8.0, 3.0, 3.0])
DISTANCE_BETA = math.sqrt(5.0)


def distance_vector(encoding: EnvEncoding) -> np.ndarray:
    """Roughness, gap (lo, hi), stump (lo, hi) over the paper's maxima; absent genes are 0."""
    gap = encoding.gap_width or (0.0, 0.0)
    stump = encoding.stump_height or (0.0, 0.0)
    return np.array([encoding.roughness, *gap, *stump]) / DISTANCE_MAXIMA


def normalized_distance(a: EnvEncoding, b: EnvEncoding) -> float:
    """The paper's normalized distance ||(e(a) - e(b)) / e(E_Max)||_2 / beta."""
    return float(np.linalg.norm(distance_vector(a) - distance_vector(b)) / DISTANCE_BETA)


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
