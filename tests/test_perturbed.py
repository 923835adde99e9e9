"""Worker-side perturbed rollouts and a short ES run on the real walker."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.algorithm.es import ESConfig, es_update, fresh_state
from protocol.controller import initial_parameters
from protocol.encoding import FLAT, EnvEncoding
from protocol.noise_table import NoiseTable, OffsetError, draw_offsets
from protocol.stable_random import StableRandom
from worker.rollouts import rollout as rollout_module
from worker.rollouts.perturbed import perturbed_rollouts
from worker.rollouts.rollout import rollout

TABLE_SIZE = 2**18


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(seed=3, size=TABLE_SIZE, cache_dir=tmp_path_factory.mktemp("noise"))


def test_mirrored_pairs_are_the_plus_and_minus_rollouts(table: NoiseTable) -> None:
    theta = initial_parameters(1)
    offsets = np.array([0, 17, 4000])
    encoding = EnvEncoding.from_dict({"stump_height": [0.2, 0.5]})
    results = perturbed_rollouts(theta, 0.05, offsets, table, encoding, 2, 150)
    assert results.rewards.shape == results.steps.shape == results.reached_end.shape == (3, 2)
    for i, offset in enumerate(offsets):
        eps = table.perturbation(int(offset))
        plus = rollout(theta + 0.05 * eps, encoding, 2, 150)
        minus = rollout(theta - 0.05 * eps, encoding, 2, 150)
        assert (results.rewards[i, 0], results.steps[i, 0]) == (plus.reward, plus.steps)
        assert (results.rewards[i, 1], results.steps[i, 1]) == (minus.reward, minus.steps)


def test_results_do_not_depend_on_lockstep_grouping(
    table: NoiseTable, monkeypatch: pytest.MonkeyPatch
) -> None:
    theta = initial_parameters(2)
    offsets = draw_offsets(StableRandom(0), 5, TABLE_SIZE)
    wide = perturbed_rollouts(theta, 0.1, offsets, table, FLAT, 0, 120)
    monkeypatch.setattr(rollout_module, "LOCKSTEP_WIDTH", 3)
    narrow = perturbed_rollouts(theta, 0.1, offsets, table, FLAT, 0, 120)
    np.testing.assert_array_equal(wide.rewards, narrow.rewards)
    np.testing.assert_array_equal(wide.steps, narrow.steps)


def test_bad_offsets_and_sigma(table: NoiseTable) -> None:
    theta = initial_parameters(0)
    with pytest.raises(OffsetError):
        perturbed_rollouts(theta, 0.1, np.array([TABLE_SIZE]), table, FLAT, 0, 10)
    with pytest.raises(ValueError, match="sigma"):
        perturbed_rollouts(theta, float("nan"), np.array([0]), table, FLAT, 0, 10)


def test_a_few_es_steps_raise_the_score_on_flat_ground(table: NoiseTable) -> None:
    config = ESConfig(population=48)
    rng = StableRandom(11)
    theta, state = initial_parameters(4), fresh_state(config)
    max_steps = 150
    before = rollout(theta, FLAT, 0, max_steps).reward
    for _ in range(8):
        offsets = draw_offsets(rng, config.pairs, TABLE_SIZE)
        results = perturbed_rollouts(theta, state.sigma, offsets, table, FLAT, 0, max_steps)
        theta, state = es_update(theta, state, offsets, results.rewards, table, config)
    after = rollout(theta, FLAT, 0, max_steps).reward
    assert after > before + 5.0, (before, after)
