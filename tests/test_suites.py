"""The eval suites hold what their names say: Table 2's classes, single obstacles, extremes."""

from __future__ import annotations

import gymnasium as gym

from analysis.evaluation import suites
from coordinator.algorithm.environments import difficulty_class
from protocol.encoding import INTERVAL_GENES, EnvEncoding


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
