"""The eval suites hold what their names say: Table 2's classes, single obstacles, extremes, and
dcd's zero-shot levels, mapped onto our course and scored by dcd's rule."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from poet_command import csv_rows, poet

from analysis.evaluation import dcd, suites
from analysis.evaluation.evaluate import EpisodeResult, evaluate, format_table
from analysis.export import save_agent
from coordinator.algorithm.environments import difficulty_class
from coordinator.storage.reader import Agent
from protocol.encoding import FLAT, INTERVAL_GENES, EnvEncoding
from worker.physics.course import TERRAIN_STEP, build_course


def test_table2_tests_are_of_the_class_they_are_named_after() -> None:
    classes = [test.name.split(":")[0] for test in suites.TABLE2]
    assert [difficulty_class(test.encoding) for test in suites.TABLE2] == classes
    assert sorted(set(classes)) == ["challenging", "extremely challenging", "very challenging"]


def test_extreme_tests_are_extremely_challenging() -> None:
    assert all(difficulty_class(test.encoding) == "extremely challenging" for test in suites.EXTREME)


def test_single_obstacle_tests_have_one_obstacle_type_of_one_size() -> None:
    sizes: dict[str, set[float]] = {}
    for test in suites.SINGLE:
        (kind,) = test.encoding.obstacle_types
        low, high = getattr(test.encoding, kind)
        assert low == high and test.encoding.roughness == 0.0, test.name
        sizes.setdefault(kind, set()).add(high)
    assert set(sizes) == set(INTERVAL_GENES) and all(len(s) >= 3 for s in sizes.values())


def test_gymnasium_tests_name_registered_walkers_and_every_suite_starts_with_the_agents_genes() -> None:
    assert [gym.spec(test.gym_id).entry_point for test in suites.GYMNASIUM] == [
        "gymnasium.envs.box2d.bipedal_walker:BipedalWalker"
    ] * 2
    own = EnvEncoding.from_dict({"roughness": 1.5})
    for name, tests in suites.SUITES.items():
        first, *rest = suites.suite(name, own)
        assert first.name == suites.OWN and first.encoding == own and tuple(rest) == tests
    assert suites.SUITES["full"] == suites.GYMNASIUM + suites.TABLE2 + suites.SINGLE + suites.EXTREME


# ------------------------------------------------------------------ dcd's zero-shot suites


def test_dcd_levels_have_dcds_values() -> None:
    """Written out from dcd's walker_test_envs.py and eval.py (72991be), not from the module under test."""
    stump_shape = {"stump_width": (1, 2), "stump_float": (0, 1)}
    assert dcd.BIPEDAL_MED == (
        dcd.DcdLevel("BipedalWalker-Med-Stairs-v0", stair_height=(2, 2), stair_width=(4, 5), stair_steps=5),
        dcd.DcdLevel("BipedalWalker-Med-PitGap-v0", pit_gap=(5, 5)),
        dcd.DcdLevel("BipedalWalker-Med-StumpHeight-v0", stump_height=(2, 2), **stump_shape),
        dcd.DcdLevel("BipedalWalker-Med-Roughness-v0", ground_roughness=5),
    )
    roses = {
        "1a": (5.6, (2.4, 2.82), (4.48, 6.4)),
        "1b": (5.44, (1.8, 2.82), (4.48, 6.72)),
        "2a": (7.2, (1.98, 2.82), (5.6, 7.2)),
        "2b": (5.76, (2.16, 2.76), (1.6, 7.2)),
        "3a": (5.28, (1.98, 2.76), (4.8, 7.2)),
        "3b": (4.8, (2.4, 2.76), (4.8, 4.48)),  # reversed, as dcd passes it
    }
    assert dcd.POET_ROSES == tuple(
        dcd.DcdLevel(
            f"BipedalWalker-POET-Rose-{rose}-v0", r, pit_gap=pits, stump_height=stumps, **stump_shape
        )
        for rose, (r, stumps, pits) in roses.items()
    )
    assert [test.name for test in suites.DCD_BIPEDAL] == [
        "BipedalWalker-v3",
        "BipedalWalkerHardcore-v3",
        "BipedalWalker-Med-Stairs-v0",
        "BipedalWalker-Med-PitGap-v0",
        "BipedalWalker-Med-StumpHeight-v0",
        "BipedalWalker-Med-Roughness-v0",
    ]
    assert [test.gym_id for test in suites.DCD_BIPEDAL[:2]] == [
        "BipedalWalker-v3",
        "BipedalWalkerHardcore-v3",
    ]
    assert all(test.encoding is None for test in suites.DCD_BIPEDAL[:2])
    assert [test.name for test in suites.DCD_POET_ROSE] == [f"BipedalWalker-POET-Rose-{r}-v0" for r in roses]
    for name in ("dcd-bipedal", "dcd-poet-rose"):
        assert suites.rule(name) is suites.DCD_RULE and suites.default_seeds(name) == 100
        assert {test.group for test in suites.SUITES[name]} == {name}
        assert suites.suite(name, FLAT)[0].rule is suites.DCD_RULE  # own genes by the suite's rule too
    assert suites.rule("full") is suites.PAPER_RULE and suites.default_seeds("full") == 5


def _genes(name: str) -> EnvEncoding:
    (test,) = [test for test in suites.DCD_BIPEDAL + suites.DCD_POET_ROSE if test.name == name]
    return test.encoding


def test_dcd_pit_gap_is_our_gap_width_walls_one_plus_the_gap_apart() -> None:
    genes = _genes("BipedalWalker-Med-PitGap-v0")
    assert genes == EnvEncoding(gap_width=(5.0, 5.0))
    walls = [shape.vertices[0][0] for shape in build_course(genes, 0).shapes if shape.kind == "gap"]
    assert len(walls) >= 8 and {round(b - a, 9) for a, b in zip(walls[::2], walls[1::2])} == {
        round(6 * TERRAIN_STEP, 9)
    }  # dcd: the right wall 1 + U(5, 5) steps right of the left one


def test_dcd_stumps_are_our_one_step_stumps_on_the_ground() -> None:
    genes = _genes("BipedalWalker-Med-StumpHeight-v0")
    assert genes == EnvEncoding(stump_height=(2.0, 2.0))
    course = build_course(genes, 0)
    stumps = [shape.vertices for shape in course.shapes if shape.kind == "stump"]
    ground = dict(course.ground)
    assert len(stumps) >= 8
    for (x0, y0), (x1, _), (_, y2), _ in stumps:  # randint(1, 2) wide, randint(0, 1) above the ground
        assert (round(x1 - x0, 9), round(y2 - y0, 9), y0) == (
            round(TERRAIN_STEP, 9),
            round(2 * TERRAIN_STEP, 9),
            ground[x0],
        )
    with pytest.raises(ValueError, match="stump_width randint"):
        dcd.course_genes(dataclasses.replace(dcd.MED_STUMP_HEIGHT, stump_width=(1, 3)))
    with pytest.raises(ValueError, match="stump_float randint"):
        dcd.course_genes(dataclasses.replace(dcd.MED_STUMP_HEIGHT, stump_float=(0, 2)))


def test_dcd_stairs_are_our_staircases_of_its_highest_climb() -> None:
    """dcd's randint(5) steps climb at most 3 (its first step is flush with the ground): ours climb 3."""
    genes = _genes("BipedalWalker-Med-Stairs-v0")
    assert genes == EnvEncoding(step_height=(2.0, 2.0), step_number=3)
    blocks = [shape.vertices for shape in build_course(genes, 0).shapes if shape.kind == "stair"]
    assert len(blocks) >= 9 and len(blocks) % 3 == 0
    for staircase in zip(blocks[::3], blocks[1::3], blocks[2::3]):
        tops = [block[2][1] for block in staircase]
        assert {round(abs(b - a), 9) for a, b in zip(tops, tops[1:])} == {round(2 * TERRAIN_STEP, 9)}
        assert {round(block[1][0] - block[0][0], 9) for block in staircase} == {round(4 * TERRAIN_STEP, 9)}
    with pytest.raises(ValueError, match="stair_width randint"):
        dcd.course_genes(dataclasses.replace(dcd.MED_STAIRS, stair_width=(4, 6)))


def test_dcd_roughness_and_roses_carry_over_with_the_reversed_pit_sorted() -> None:
    assert _genes("BipedalWalker-Med-Roughness-v0") == EnvEncoding(roughness=5.0)
    assert _genes("BipedalWalker-POET-Rose-1a-v0") == EnvEncoding(
        5.6, stump_height=(2.4, 2.82), gap_width=(4.48, 6.4)
    )
    assert _genes("BipedalWalker-POET-Rose-3b-v0") == EnvEncoding(
        4.8, stump_height=(2.4, 2.76), gap_width=(4.48, 4.8)
    )


def test_dcd_solved_is_a_return_above_230_wherever_the_walker_ended() -> None:
    dcd_test, paper_test = suites.DCD_POET_ROSE[0], suites.TABLE2[0]
    for score, reached_end, dcd_solved, paper_solved in [
        (230.0, True, False, True),
        (np.nextafter(230.0, 231.0), False, True, False),
        (300.0, False, True, False),
        (229.9, True, False, False),
    ]:
        assert suites.DCD_RULE.passes(score, reached_end) is dcd_solved
        assert suites.PAPER_RULE.passes(score, reached_end) is paper_solved
        assert EpisodeResult(dcd_test, 0, 2000, score, 2000, reached_end).solved is dcd_solved
        assert EpisodeResult(paper_test, 0, 2000, score, 2000, reached_end).solved is paper_solved


def test_dcd_suites_score_a_fixed_agent_the_same_twice_with_the_suites_mean() -> None:
    agent = Agent(np.random.default_rng(3).normal(0.0, 0.3, 2804), FLAT, 0, 60, None, None, "end")
    for name in ("dcd-bipedal", "dcd-poet-rose"):
        first, again = (evaluate([agent], name, 2, max_steps=60)[0] for _ in range(2))
        assert first.episodes == again.episodes and format_table(first) == format_table(again)
        assert [(e.test.name, e.seed) for e in first.episodes] == [
            (test.name, seed) for test in suites.suite(name, FLAT) for seed in (0, 1)
        ]
        levels = first.summaries()[1:]
        mean = first.suite_mean()
        assert mean == (6, np.mean([s.mean for s in levels]), np.mean([s.solved / 2 for s in levels]))
        assert format_table(first).splitlines()[-1] == (
            f"suite mean over 6 tests (own genes not counted): score {mean.score:.1f}, solved rate "
            f"{mean.solved_rate:.1%} (solved: a return above 230, dcd's rule)"
        )


def test_poet_eval_runs_the_suites_own_number_of_seeds_unless_told(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """dcd's suites default to 100 seeds (above); three here, to keep the test short."""
    monkeypatch.setitem(suites.SUITE_SEEDS, "dcd-poet-rose", 3)
    agent = tmp_path / "agent.npz"
    save_agent(Agent(np.zeros(2804), FLAT, 0, 2000, None, None, "end"), agent)
    for extra, seeds in (((), 3), (("--seeds", 2), 2)):
        out = tmp_path / f"{seeds}.csv"
        code, text, err = poet(
            "eval", "--agent", agent, "--suite", "dcd-poet-rose", "--max-steps", 5, "--out", out, *extra
        )
        assert code == 0, err
        assert [(row["test"], int(row["seed"])) for row in csv_rows(out)] == [
            (test.name, seed) for test in suites.suite("dcd-poet-rose", FLAT) for seed in range(seeds)
        ]
        assert f"seeds 0-{seeds - 1}" in text and "suite mean over 6 tests" in text
