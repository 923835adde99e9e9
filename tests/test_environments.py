"""Environment generation: obstacle sets, mutation, novelty, the MC, admission, parents, archive."""

from __future__ import annotations

import math
from collections import Counter

import pytest

from coordinator.algorithm.environments import (
    ALL_OBSTACLES,
    CHILD_FATES,
    OBSTACLE_GENES,
    Fate,
    ObstacleSet,
    choose_parents,
    combine_fates,
    difficulty,
    difficulty_class,
    duplicate_flags,
    eligible_parents,
    minimal_criterion,
    mutate,
    next_to_transfer,
    normalized_distance,
    novelties,
    novelty,
    oldest_to_archive,
    parse_obstacles,
    rank_by_novelty,
    screen_children,
    select_admitted,
)
from protocol.encoding import FLAT, GENE_KEYS, MAXIMA, MUTATION_STEPS, EnvEncoding
from protocol.stable_random import StableRandom

PICK, SKIP = 0.1, 0.9  # a type pick draw below / above 1/2

STUMP = parse_obstacles("stump")
GAP = parse_obstacles("gap")
ROUGH = parse_obstacles("roughness")
STAIRS = parse_obstacles("stairs")
TYPE_OF = {gene: name for name, genes in OBSTACLE_GENES.items() for gene in genes}

# No gene of MIDDLE sits at a bound, so every picked type has all of its moves.
MIDDLE = EnvEncoding(
    roughness=2.0, stump_height=(1.0, 2.0), gap_width=(2.0, 4.0), step_height=(1.0, 2.0), step_number=5
)


class ScriptedRandom:
    """Hands out a fixed list of random() values, mapped to uniform/integers as StableRandom does.

    ``ranges`` records the size of every ``integers`` draw: how many moves a choice had.
    """

    def __init__(self, values: list[float]) -> None:
        self._values = list(values)
        self.ranges: list[int] = []

    def random(self) -> float:
        if not self._values:
            raise AssertionError("mutation drew more random numbers than scripted")
        return self._values.pop(0)

    def uniform(self, low: float, high: float) -> float:
        return low + (high - low) * self.random()

    def integers(self, low: int, high: int) -> int:
        self.ranges.append(high - low)
        return low + math.floor(self.random() * (high - low))

    def assert_done(self) -> None:
        assert self._values == [], f"unused scripted draws {self._values}"


def choice(index: int, count: int) -> float:
    """The random() value with which ``integers(0, count)`` gives ``index``."""
    return (index + 0.5) / count


def scripted_mutate(
    parent: EnvEncoding, allowed: ObstacleSet, values: list[float], mutated_types: str = "some"
) -> EnvEncoding:
    rng = ScriptedRandom(values)
    child = mutate(parent, rng, allowed, mutated_types)  # type: ignore[arg-type]
    rng.assert_done()
    return child


def reachable(parent: EnvEncoding, allowed: ObstacleSet, before: list[float]) -> list[EnvEncoding]:
    """Every child of the last choice after the draws ``before``, in the order of its moves."""
    probe = ScriptedRandom([*before, 0.0])
    mutate(parent, probe, allowed)  # type: ignore[arg-type]
    count = probe.ranges[-1]
    return [scripted_mutate(parent, allowed, [*before, choice(i, count)]) for i in range(count)]


def changed_genes(parent: EnvEncoding, child: EnvEncoding) -> set[str]:
    return {gene for gene in GENE_KEYS if getattr(parent, gene) != getattr(child, gene)}


def present_types(encoding: EnvEncoding) -> set[str]:
    return {name for name, genes in OBSTACLE_GENES.items() if getattr(encoding, genes[0]) not in (None, 0.0)}


def step_count(gene: str, old, new) -> list[float]:
    """How many mutation steps each changed entry of one gene moved (roughness: 1 if below 0.6)."""
    if gene == "roughness":
        delta = abs(new - old)
        return [] if delta == 0 else [1.0 if delta < 0.6 else delta]
    if gene == "step_number":
        return [float(abs(new - old))] if new != old else []
    step = MUTATION_STEPS[gene]
    return [round(abs(a - b) / step, 9) for a, b in zip(old, new) if a != b]


# --- obstacle sets ---------------------------------------------------------------------------------


def test_default_obstacle_set_allows_every_type() -> None:
    assert ObstacleSet().types == ("roughness", "stump", "gap", "stairs")
    assert ALL_OBSTACLES == parse_obstacles("roughness,stump,gap,stairs")


def test_parse_obstacles_keeps_the_types_in_canonical_order() -> None:
    paper_second_experiment = parse_obstacles(" stump, gap ,roughness")
    assert paper_second_experiment.types == ("roughness", "stump", "gap")
    assert STAIRS.types == ("stairs",)
    assert str(paper_second_experiment) == "roughness,stump,gap"
    assert parse_obstacles(str(paper_second_experiment)) == paper_second_experiment


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("stump,wall,bumps", "unknown obstacle type(s) bumps, wall"),
        ("Stump", "unknown obstacle type(s) Stump"),
        ("", "empty"),
        (" , ", "empty"),
        ("stump,,gap", "empty name between commas"),
    ],
)
def test_parse_obstacles_errors_name_the_problem(text: str, message: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_obstacles(text)
    assert message in str(info.value)
    assert "roughness, stump, gap, stairs" in str(info.value) or "between commas" in str(info.value)


def test_empty_obstacle_set_is_refused() -> None:
    with pytest.raises(ValueError, match="empty"):
        ObstacleSet(frozenset())


# --- mutation: first mutations -----------------------------------------------------------------------


def test_first_mutation_sets_table_1_initial_values() -> None:
    assert scripted_mutate(FLAT, STUMP, [PICK]) == EnvEncoding(stump_height=(0.0, 0.4))
    assert scripted_mutate(FLAT, GAP, [PICK]) == EnvEncoding(gap_width=(0.0, 0.8))
    # Stairs start whole: both of their genes at once, no further draw.
    assert scripted_mutate(FLAT, STAIRS, [PICK]) == EnvEncoding(step_height=(0.0, 0.4), step_number=1)


def test_first_roughness_mutation_is_uniform_up_to_0_6() -> None:
    assert scripted_mutate(FLAT, ROUGH, [PICK, 0.5, choice(0, 1)]).roughness == pytest.approx(0.3)
    values = [mutate(FLAT, StableRandom(seed), ROUGH).roughness for seed in range(300)]
    assert all(0.0 <= value < 0.6 for value in values)
    assert min(values) < 0.05 and max(values) > 0.55


# --- mutation: later mutations -------------------------------------------------------------------------


def test_roughness_adds_or_subtracts_a_uniform_step() -> None:
    parent = EnvEncoding(roughness=2.0)
    assert [child.roughness for child in reachable(parent, ROUGH, [PICK, 0.5])] == pytest.approx([2.3, 1.7])


def test_a_roughness_move_out_of_0_to_10_is_not_taken() -> None:
    assert [c.roughness for c in reachable(EnvEncoding(roughness=9.9), ROUGH, [PICK, 0.5])] == [9.6]
    assert [c.roughness for c in reachable(EnvEncoding(roughness=0.1), ROUGH, [PICK, 0.5])] == [0.4]


def test_a_roughness_move_onto_0_or_10_is_taken() -> None:
    # A draw of 0.5 is a step of exactly 0.3: the moves land on the range's ends, which are valid.
    assert [c.roughness for c in reachable(EnvEncoding(roughness=0.3), ROUGH, [PICK, 0.5])] == [0.6, 0.0]
    assert [c.roughness for c in reachable(EnvEncoding(roughness=9.7), ROUGH, [PICK, 0.5])] == [
        10.0,
        9.7 - 0.3,
    ]


def test_roughness_steps_stay_below_0_6_in_both_directions() -> None:
    parent = EnvEncoding(roughness=5.0)
    deltas = [mutate(parent, StableRandom(seed), ROUGH).roughness - 5.0 for seed in range(400)]
    assert all(0.0 < abs(delta) < 0.6 for delta in deltas)
    assert sum(delta > 0 for delta in deltas) > 150 and sum(delta < 0 for delta in deltas) > 150


def test_an_interval_moves_one_end_by_exactly_one_step() -> None:
    assert reachable(EnvEncoding(stump_height=(0.4, 1.0)), STUMP, [PICK]) == [
        EnvEncoding(stump_height=(0.2, 1.0)),
        EnvEncoding(stump_height=(0.6, 1.0)),
        EnvEncoding(stump_height=(0.4, 0.8)),
        EnvEncoding(stump_height=(0.4, 1.2)),
    ]
    gaps = [child.gap_width for child in reachable(EnvEncoding(gap_width=(0.8, 2.0)), GAP, [PICK])]
    assert gaps == [(0.4, 2.0), (1.2, 2.0), (0.8, 1.6), (0.8, 2.4)]


def test_interval_moves_that_break_0_lo_hi_max_are_not_taken() -> None:
    def stumps(lo: float, hi: float) -> list[tuple[float, float]]:
        return [child.stump_height for child in reachable(EnvEncoding(stump_height=(lo, hi)), STUMP, [PICK])]

    assert stumps(0.0, 0.4) == [(0.2, 0.4), (0.0, 0.2), (0.0, 0.6)]
    assert stumps(0.6, 0.6) == [(0.4, 0.6), (0.6, 0.8)]
    assert stumps(4.8, 5.0) == [(4.6, 5.0), (5.0, 5.0), (4.8, 4.8)]
    assert stumps(5.0, 5.0) == [(4.8, 5.0)]
    assert stumps(0.0, 0.0) == [(0.0, 0.2)]
    gaps = [child.gap_width for child in reachable(EnvEncoding(gap_width=(9.6, 10.0)), GAP, [PICK])]
    assert gaps == [(9.2, 10.0), (10.0, 10.0), (9.6, 9.6)]


def test_stairs_move_one_of_their_genes_and_the_step_number_stays_in_1_to_9() -> None:
    def stairs(number: int) -> EnvEncoding:
        return EnvEncoding(step_height=(0.0, 0.4), step_number=number)

    heights = [(0.2, 0.4), (0.0, 0.2), (0.0, 0.6)]
    moved = [EnvEncoding(step_height=height, step_number=3) for height in heights]
    assert reachable(stairs(3), STAIRS, [PICK]) == [*moved, stairs(4), stairs(2)]
    assert [child.step_number for child in reachable(stairs(9), STAIRS, [PICK])] == [9, 9, 9, 8]
    assert [child.step_number for child in reachable(stairs(1), STAIRS, [PICK])] == [1, 1, 1, 2]
    # Onto the ends of 1 to 9: taken.
    assert [child.step_number for child in reachable(stairs(2), STAIRS, [PICK])] == [2, 2, 2, 3, 1]
    assert [child.step_number for child in reachable(stairs(8), STAIRS, [PICK])] == [8, 8, 8, 9, 7]


def test_grid_values_do_not_drift_along_mutation_paths() -> None:
    hi_up = [PICK, choice(2, 3)]  # from (0, x): lo up, hi down, hi up
    up_ten = EnvEncoding(stump_height=(0.0, 0.4))
    for _ in range(10):
        up_ten = scripted_mutate(up_ten, STUMP, hi_up)
    assert up_ten.stump_height == (0.0, 2.4)
    down = scripted_mutate(scripted_mutate(up_ten, STUMP, hi_up), STUMP, [PICK, choice(1, 3)])
    assert down == up_ten and hash(down) == hash(up_ten)


def test_every_picked_type_moves_one_gene_by_exactly_one_step() -> None:
    """10,000 children of MIDDLE (no gene at a bound): each changed type changed exactly one
    gene by exactly one step, and nothing else changed.  (Today's main moved both ends of an
    interval by -step, 0 or +step each.)"""
    rng = StableRandom(21)
    for _ in range(10_000):
        child = mutate(MIDDLE, rng)
        for name, genes in OBSTACLE_GENES.items():
            moves = [step_count(gene, getattr(MIDDLE, gene), getattr(child, gene)) for gene in genes]
            assert sum(moves, []) in ([], [1.0]), (name, MIDDLE, child)
    # Roughness moves by uniform(0, 0.6): its "one step" is checked above as a nonzero move.


def test_random_walks_stay_valid_and_on_the_step_grid() -> None:
    rng = StableRandom(11)
    encoding = FLAT
    for _ in range(3000):
        child = mutate(encoding, rng)
        for gene in ("stump_height", "gap_width", "step_height"):
            interval, old = getattr(child, gene), getattr(encoding, gene)
            if interval is None:
                continue
            step = MUTATION_STEPS[gene]
            assert 0.0 <= interval[0] <= interval[1] <= MAXIMA[gene]
            assert all(value == round(round(value / step) * step, 10) for value in interval)
            if old is not None:
                assert step_count(gene, old, interval) in ([], [1.0])
        if child.step_number is not None:
            assert 1 <= child.step_number <= 9 and child.step_height is not None
        assert child != encoding
        encoding = child


# --- mutation: which types change -----------------------------------------------------------------------


def test_disallowed_types_never_change() -> None:
    allowed = parse_obstacles("stump,gap")
    for seed in range(300):
        child = mutate(MIDDLE, StableRandom(seed), allowed)
        assert changed_genes(MIDDLE, child) <= {"stump_height", "gap_width"}
        assert changed_genes(MIDDLE, child)
    no_stairs = parse_obstacles("roughness,stump,gap")
    for seed in range(300):
        child = mutate(FLAT, StableRandom(seed), no_stairs)
        assert child.step_height is None and child.step_number is None


def test_each_obstacle_type_is_picked_equally_often() -> None:
    """Over 10,000 children of flat ground with all four types allowed, every type appears in
    P(picked | at least one of four picked) = 0.5 / (1 - 1/16) = 0.533 of them.  One binomial
    standard deviation is 0.005; the bounds are 5 of them, and the seed is fixed (the run is
    deterministic), so the test cannot flake.  Stairs, two genes, used to appear in 0.77."""
    draws = 10_000
    rng = StableRandom(5)
    counts: Counter[str] = Counter()
    sizes: Counter[int] = Counter()
    for _ in range(draws):
        present = present_types(mutate(FLAT, rng))
        counts.update(present)
        sizes[len(present)] += 1
    assert set(counts) == set(OBSTACLE_GENES)
    assert all(abs(counts[name] / draws - 0.5 / (1 - 1 / 16)) < 0.025 for name in OBSTACLE_GENES), counts
    assert sizes[0] == 0 and all(sizes[n] > 100 for n in (1, 2, 3, 4)), sizes


def test_mutated_types_all_mutates_every_allowed_type_without_pick_draws() -> None:
    # The only draws: roughness's step and its one valid move (up); the other types start.
    child = scripted_mutate(FLAT, ALL_OBSTACLES, [0.5, choice(0, 1)], "all")
    assert child == EnvEncoding(
        roughness=0.3, stump_height=(0.0, 0.4), gap_width=(0.0, 0.8), step_height=(0.0, 0.4), step_number=1
    )
    rng = StableRandom(8)
    for _ in range(200):
        changed = changed_genes(MIDDLE, mutate(MIDDLE, rng, ALL_OBSTACLES, "all"))
        assert {TYPE_OF[gene] for gene in changed} == set(OBSTACLE_GENES)
    with pytest.raises(ValueError, match="mutated types must be one of some, all, got 'most'"):
        mutate(FLAT, StableRandom(0), ALL_OBSTACLES, "most")


# --- duplicates and the minimal criterion -----------------------------------------------------------


def test_duplicates_against_existing_and_earlier_children() -> None:
    a = EnvEncoding(stump_height=(0.0, 0.4))
    b = EnvEncoding(gap_width=(0.0, 0.8))
    same_as_a = EnvEncoding.from_dict({"stump_height": [0, 0.4]})
    assert duplicate_flags([a, b, same_as_a, FLAT, b], [FLAT]) == [False, False, True, True, True]
    assert duplicate_flags([], [FLAT]) == []


def test_minimal_criterion_bounds_are_inclusive() -> None:
    assert minimal_criterion(50.0) and minimal_criterion(300.0) and minimal_criterion(175.0)
    assert not minimal_criterion(49.999) and not minimal_criterion(300.001)
    assert not minimal_criterion(float("nan"))
    assert minimal_criterion(25.0, lower=25.0, upper=340.0) and not minimal_criterion(341.0, 25.0, 340.0)


def test_screen_children_in_the_papers_order() -> None:
    duplicates = [True, False, False, False, False, True]
    scores = [None, 49.0, 50.0, 300.5, 300.0, 150.0]
    assert screen_children(duplicates, scores) == [
        Fate.DUPLICATE,
        Fate.FAILED_MC,
        None,
        Fate.FAILED_MC,
        None,
        Fate.DUPLICATE,
    ]
    assert screen_children([False], [30.0], lower=25.0) == [None]


def test_screen_children_refuses_missing_scores() -> None:
    with pytest.raises(ValueError, match="child 1 is not a duplicate"):
        screen_children([True, False], [None, None])
    with pytest.raises(ValueError, match="2 duplicate flags but 1 scores"):
        screen_children([True, False], [None])


# --- novelty -------------------------------------------------------------------------------------------


def test_novelty_is_the_mean_distance_to_the_k_nearest() -> None:
    # In units of mean mutation steps (roughness 0.3, stump 0.2, gap 0.4, step height 0.2):
    candidate = EnvEncoding(roughness=0.9, stump_height=(0.0, 0.8))  # (3, 0, 4, 0, ...)
    others = [
        FLAT,  # distance 5
        EnvEncoding(roughness=0.9),  # 4
        EnvEncoding(roughness=0.9, stump_height=(0.0, 0.8), gap_width=(0.0, 0.4)),  # 1
        EnvEncoding(roughness=0.9, stump_height=(0.0, 0.8), step_height=(0.0, 0.6), step_number=1),  # 3
        EnvEncoding(roughness=2.7, stump_height=(0.0, 0.8), gap_width=(3.2, 3.2)),  # sqrt(36 + 128) = 12.8
        EnvEncoding(roughness=0.9, stump_height=(0.0, 0.8), gap_width=(0.0, 0.8)),  # 2
    ]
    assert novelty(candidate, others, k=1) == pytest.approx(1.0)
    assert novelty(candidate, others, k=3) == pytest.approx(2.0)
    assert novelty(candidate, others) == pytest.approx(3.0)  # k = 5: (1 + 2 + 3 + 4 + 5) / 5
    assert novelty(candidate, others, k=6) == pytest.approx((15 + math.sqrt(164)) / 6)


def test_novelty_with_fewer_than_k_others_uses_all_of_them() -> None:
    candidate = EnvEncoding(roughness=1.2)  # 4 units
    assert novelty(candidate, [FLAT, EnvEncoding(roughness=0.6)], k=5) == 3.0


def test_novelty_measures_every_gene_in_its_mean_mutation_step() -> None:
    """A first stump, gap or staircase is 2 units from flat ground (two steps up to the top of
    Table 1's initial interval); a further step of any gene is one unit.  Raw gene values gave
    a first staircase 1.08, a gap 0.8, a stump 0.4: stairs children won every ranking."""
    stump = EnvEncoding(stump_height=(0.0, 0.4))
    gap = EnvEncoding(gap_width=(0.0, 0.8))
    stairs = EnvEncoding(step_height=(0.0, 0.4), step_number=1)
    assert novelties([stump, gap, stairs, EnvEncoding(roughness=0.6)], [FLAT]) == [2.0, 2.0, 2.0, 2.0]
    second_step = EnvEncoding(step_height=(0.0, 0.4), step_number=2)
    assert novelty(second_step, [stairs]) == 1.0
    assert novelty(EnvEncoding(gap_width=(0.0, 1.2)), [gap]) == pytest.approx(1.0)
    assert novelty(EnvEncoding(stump_height=(0.2, 0.4)), [stump]) == pytest.approx(1.0)
    assert novelty(EnvEncoding(roughness=0.3), [FLAT]) == 1.0
    # First children of every type tie, so creation order (not the type) decides.
    assert rank_by_novelty([stump, gap, stairs], [FLAT]) == [0, 1, 2]


def test_novelty_with_no_others_is_infinite() -> None:
    assert novelty(FLAT, []) == math.inf
    assert novelties([FLAT, MIDDLE], []) == [math.inf, math.inf]


def test_novelty_refuses_k_below_1() -> None:
    with pytest.raises(ValueError, match="k must be at least 1"):
        novelty(FLAT, [FLAT], k=0)


def test_novelties_agree_with_novelty() -> None:
    candidates = [FLAT, MIDDLE, EnvEncoding(roughness=1.0)]
    others = [EnvEncoding(roughness=0.5), EnvEncoding(gap_width=(0.0, 0.8))]
    assert novelties(candidates, others, 1) == [novelty(c, others, 1) for c in candidates]


def test_rank_by_novelty_breaks_ties_by_creation_order() -> None:
    others = [FLAT]
    candidates = [
        EnvEncoding(roughness=0.3),  # 1 unit from FLAT
        EnvEncoding(roughness=0.6),  # 2
        EnvEncoding(stump_height=(0.0, 0.2)),  # also 1
        EnvEncoding(gap_width=(0.0, 0.8)),  # also 2
        EnvEncoding(roughness=0.15),  # 0.5
    ]
    assert rank_by_novelty(candidates, others) == [1, 3, 0, 2, 4]
    assert rank_by_novelty(candidates, []) == [0, 1, 2, 3, 4]
    assert rank_by_novelty([], others) == []


# --- admission after the transfer test ---------------------------------------------------------------


def test_transfer_tests_go_in_novelty_order_until_the_cap() -> None:
    ranked = [4, 1, 3, 0]
    assert next_to_transfer(ranked, [], 1) == 4
    assert next_to_transfer(ranked, [20.0], 1) == 1
    assert next_to_transfer(ranked, [20.0, 100.0], 1) is None
    assert select_admitted(ranked, [20.0, 100.0], 1) == [
        (4, Fate.FAILED_MC_AFTER_TRANSFER),
        (1, Fate.ADMITTED),
        (3, Fate.OVER_CAP),
        (0, Fate.OVER_CAP),
    ]


def test_several_admitted_and_the_mc_after_transfer() -> None:
    ranked = [4, 1, 3, 0, 2]
    scores = [20.0, 100.0, 400.0, 300.0]
    assert next_to_transfer(ranked, scores, 2) is None
    assert select_admitted(ranked, scores, 2) == [
        (4, Fate.FAILED_MC_AFTER_TRANSFER),
        (1, Fate.ADMITTED),
        (3, Fate.FAILED_MC_AFTER_TRANSFER),
        (0, Fate.ADMITTED),
        (2, Fate.OVER_CAP),
    ]
    assert select_admitted([7], [30.0], 1, lower=25.0) == [(7, Fate.ADMITTED)]


def test_all_tested_when_none_pass() -> None:
    ranked = [2, 0, 1]
    assert next_to_transfer(ranked, [10.0, 500.0], 1) == 1
    assert next_to_transfer(ranked, [10.0, 500.0, 0.0], 1) is None
    assert select_admitted(ranked, [10.0, 500.0, 0.0], 1) == [
        (c, Fate.FAILED_MC_AFTER_TRANSFER) for c in ranked
    ]
    assert select_admitted([], [], 1) == [] and next_to_transfer([], [], 1) is None


def test_scores_beyond_the_cap_are_ignored() -> None:
    fates = select_admitted([0, 1, 2], [100.0, 100.0, 100.0], 1)
    assert fates == [(0, Fate.ADMITTED), (1, Fate.OVER_CAP), (2, Fate.OVER_CAP)]
    assert select_admitted([0, 1], [], 0) == [(0, Fate.OVER_CAP), (1, Fate.OVER_CAP)]


def test_select_admitted_refuses_undecided_or_inconsistent_input() -> None:
    with pytest.raises(ValueError, match="child 1 needs its transfer test"):
        select_admitted([0, 1], [10.0], 1)
    with pytest.raises(ValueError, match="3 transfer scores for 2 ranked"):
        select_admitted([0, 1], [10.0, 10.0, 10.0], 1)
    with pytest.raises(ValueError, match="max_admitted"):
        next_to_transfer([0], [], -1)


def test_combine_fates_in_creation_order() -> None:
    screened = [Fate.DUPLICATE, None, Fate.FAILED_MC, None]
    decided = [(3, Fate.ADMITTED), (1, Fate.OVER_CAP)]
    assert combine_fates(screened, decided) == [Fate.DUPLICATE, Fate.OVER_CAP, Fate.FAILED_MC, Fate.ADMITTED]
    with pytest.raises(ValueError, match="child 1 needs exactly one fate"):
        combine_fates(screened, [(3, Fate.ADMITTED)])
    with pytest.raises(ValueError, match="child 0 needs exactly one fate"):
        combine_fates(screened, [(0, Fate.ADMITTED), (1, Fate.ADMITTED), (3, Fate.ADMITTED)])
    with pytest.raises(ValueError, match="unknown children"):
        combine_fates(screened, [(1, Fate.ADMITTED), (3, Fate.ADMITTED), (9, Fate.ADMITTED)])


def test_fate_constants() -> None:
    assert set(CHILD_FATES) == {"duplicate", "failed_mc", "failed_mc_after_transfer", "admitted", "over_cap"}


def test_one_reproduction_composes_end_to_end() -> None:
    """The composition of the module docstring, with made-up scores standing in for rollouts."""
    rng = StableRandom(3)
    stump, gap, both = (
        EnvEncoding(stump_height=(0.0, 0.4)),
        EnvEncoding(gap_width=(0.0, 0.8)),
        EnvEncoding(stump_height=(0.0, 0.4), gap_width=(0.0, 0.8)),
    )
    existing = {0: FLAT, 1: stump}
    parents = choose_parents(eligible_parents({0: 260.0, 1: 120.0}), 12, rng)
    assert parents == [0] * 12
    children = [mutate(existing[p], rng, parse_obstacles("stump,gap")) for p in parents]
    assert set(children) == {stump, gap, both}  # the only children flat ground can have
    duplicates = duplicate_flags(children, existing.values())
    # Stand-in for the parent's agent on each child: both obstacles at once are too hard.
    parent_scores = [None if dup else (40.0 if c == both else 150.0) for c, dup in zip(children, duplicates)]
    screened = screen_children(duplicates, parent_scores)
    survivors = [i for i, fate in enumerate(screened) if fate is None]
    order = rank_by_novelty([children[i] for i in survivors], list(existing.values()))
    ranked = [survivors[j] for j in order]
    transferred: list[float] = []
    tested = []
    while (child := next_to_transfer(ranked, transferred, 1)) is not None:
        tested.append(child)
        transferred.append(200.0)
    fates = combine_fates(screened, select_admitted(ranked, transferred, 1))
    first_gap, first_both = children.index(gap), children.index(both)
    assert ranked == [first_gap] and tested == [first_gap]
    assert fates[first_gap] == Fate.ADMITTED and fates[first_both] == Fate.FAILED_MC
    others = [fate for i, fate in enumerate(fates) if i not in (first_gap, first_both)]
    assert others == [Fate.DUPLICATE] * (len(children) - 2)


# --- parents and the archive -------------------------------------------------------------------------


def test_eligible_parents_reach_the_threshold_sorted() -> None:
    assert eligible_parents({3: 200.0, 1: 250.0, 2: 199.99, 7: float("nan"), 5: 300.0}) == [1, 3, 5]
    assert eligible_parents({3: 200.0, 1: 250.0}, threshold=100.0) == [1, 3]
    assert eligible_parents({}) == []


def test_choose_parents_uniformly_with_replacement() -> None:
    chosen = choose_parents([4, 8, 15], 3000, StableRandom(9))
    counts = Counter(chosen)
    assert set(counts) == {4, 8, 15}
    assert all(900 < count < 1100 for count in counts.values()), counts
    assert choose_parents([4], 5, StableRandom(0)) == [4] * 5


def test_choose_parents_is_deterministic_and_order_independent() -> None:
    assert choose_parents([15, 4, 8], 20, StableRandom(2)) == choose_parents([4, 8, 15], 20, StableRandom(2))
    assert choose_parents([], 0, StableRandom(2)) == []
    with pytest.raises(ValueError, match="no eligible parents"):
        choose_parents([], 1, StableRandom(2))


def test_oldest_are_archived_when_over_capacity() -> None:
    active = [5, 2, 9, 11]
    assert oldest_to_archive(active, 3) == [5]
    assert oldest_to_archive(active, 2) == [5, 2]
    assert oldest_to_archive(active, 4) == [] and oldest_to_archive(active, 20) == []
    with pytest.raises(ValueError, match="capacity"):
        oldest_to_archive(active, 0)


# --- difficulty ----------------------------------------------------------------------------------------


def test_difficulty_classes_of_table_2() -> None:
    assert difficulty(FLAT) == 0 and difficulty_class(FLAT) is None
    assert difficulty(EnvEncoding(stump_height=(0.0, 2.2), gap_width=(0.0, 5.6), roughness=4.49)) == 0
    challenging = EnvEncoding(stump_height=(1.0, 2.4))
    assert difficulty(challenging) == 1 and difficulty_class(challenging) == "challenging"
    very = EnvEncoding(gap_width=(0.0, 6.0), roughness=4.5)
    assert difficulty(very) == 2 and difficulty_class(very) == "very challenging"
    extremely = EnvEncoding(stump_height=(2.4, 3.0), gap_width=(6.0, 6.4), roughness=7.0)
    assert difficulty(extremely) == 3 and difficulty_class(extremely) == "extremely challenging"
    # Only the top of each range counts.
    assert difficulty(EnvEncoding(stump_height=(2.4, 2.4))) == 1
    assert difficulty(EnvEncoding(step_height=(5.0, 5.0), step_number=9)) == 0


def test_mutated_grid_values_reach_the_difficulty_thresholds_exactly() -> None:
    gap = EnvEncoding(gap_width=(0.0, 0.8))
    for _ in range(13):
        gap = scripted_mutate(gap, GAP, [PICK, choice(2, 3)])  # hi up (lo up, hi down, hi up)
    assert gap.gap_width == (0.0, 6.0) and difficulty(gap) == 1


def test_the_normalized_distance_is_the_papers_formula_on_hand_worked_courses() -> None:
    """Flat to E_Max is 1; one gene's distance is its share of the maximum over sqrt(5)."""
    e_max = EnvEncoding(roughness=8.0, stump_height=(3.0, 3.0), gap_width=(8.0, 8.0))
    assert normalized_distance(FLAT, e_max) == pytest.approx(1.0)
    assert normalized_distance(e_max, FLAT) == normalized_distance(FLAT, e_max)
    # gap (0, 4): (0.5 of the maximum in one entry) / sqrt(5)
    assert normalized_distance(FLAT, EnvEncoding(gap_width=(0.0, 4.0))) == pytest.approx(0.5 / math.sqrt(5))
    # stump (1.5, 1.5) and roughness 4: sqrt(0.5**2 + 0.5**2 + 0.5**2) / sqrt(5)
    course = EnvEncoding(roughness=4.0, stump_height=(1.5, 1.5))
    assert normalized_distance(course, FLAT) == pytest.approx(math.sqrt(0.75 / 5))
    # stairs are not in the paper's distance: an absent stump counts as (0, 0)
    assert normalized_distance(EnvEncoding(step_height=(0.0, 0.4)), FLAT) == 0.0
