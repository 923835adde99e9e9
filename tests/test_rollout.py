"""Rollouts and the batched controller: equal results however they are batched."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import worker  # noqa: F401
from protocol.controller import PARAMETER_COUNT, ParameterError, initial_parameters
from protocol.encoding import EnvEncoding
from worker.rollouts.policy import BatchedPolicy
from worker.rollouts.rollout import rollout, rollout_batch

COURSE = EnvEncoding.from_dict({"roughness": 1.0, "stump_height": [0.3, 0.8], "gap_width": [0.5, 1.0]})


def test_initial_parameters_are_seeded_normals() -> None:
    params = initial_parameters(5)
    assert params.shape == (PARAMETER_COUNT,) == (2804,)
    np.testing.assert_array_equal(params, initial_parameters(5))
    assert not np.array_equal(params, initial_parameters(6))
    assert abs(params.mean()) < 0.01 and params.std() == pytest.approx(0.1, rel=0.05)


def test_batched_forward_rows_do_not_depend_on_the_batch() -> None:
    params = np.stack([initial_parameters(seed) for seed in range(7)])
    observations = np.random.default_rng(0).normal(size=(7, 24)).astype(np.float32)
    batch = BatchedPolicy(params).act(observations)
    for k in range(7):
        np.testing.assert_array_equal(BatchedPolicy(params[k]).act(observations[k : k + 1])[0], batch[k])
    np.testing.assert_array_equal(
        BatchedPolicy(params).rows(np.array([2, 5])).act(observations[[2, 5]]), batch[[2, 5]]
    )
    assert np.all(np.abs(batch) < 1.0)


def test_forward_pass_is_the_documented_layout() -> None:
    params = initial_parameters(3)
    x = np.random.default_rng(1).normal(size=24)
    w1, b1 = params[:960].reshape(40, 24), params[960:1000]
    w2, b2 = params[1000:2600].reshape(40, 40), params[2600:2640]
    w3, b3 = params[2640:2800].reshape(4, 40), params[2800:]
    expected = np.tanh(w3 @ np.tanh(w2 @ np.tanh(w1 @ x + b1) + b2) + b3)
    np.testing.assert_allclose(BatchedPolicy(params).act(x[None])[0], expected, rtol=1e-12)


def test_rollout_equals_stepping_the_environment() -> None:
    params = initial_parameters(2)
    env = gym.make("poet/ObstacleCourse-v0", encoding=COURSE, seed=4, max_steps=400)
    policy = BatchedPolicy(params)
    observation, _ = env.reset()
    total, steps = 0.0, 0
    while True:
        observation, reward, terminated, truncated, info = env.step(policy.act(observation[None])[0])
        total += reward
        steps += 1
        if terminated or truncated:
            break
    result = rollout(params, COURSE, 4, max_steps=400)
    assert result.reward == total and result.steps == steps
    assert result.reached_end == info["reached_end"]


def test_lockstep_batches_give_each_rollout_its_own_result() -> None:
    params = np.stack([initial_parameters(seed) for seed in range(6)])
    envs = [(COURSE, 1), (COURSE, 2), (EnvEncoding(), 3)] * 2
    batch = rollout_batch(params, envs, max_steps=300)
    alone = [rollout(p, enc, seed, max_steps=300) for p, (enc, seed) in zip(params, envs)]
    assert batch == alone
    shuffled = rollout_batch(params[::-1], envs[::-1], max_steps=300)
    assert shuffled[::-1] == batch
    assert len({r.steps for r in batch}) > 1, "all episodes the same length: lockstep ends untested"


def test_rollout_batch_takes_encodings_as_dicts_like_rollout() -> None:
    params = np.stack([initial_parameters(seed) for seed in range(3)])
    as_dicts = [(COURSE.to_dict(), 1), ({"stump_height": [0.5, 1.0]}, 2), ({}, 3)]
    parsed = [(EnvEncoding.from_dict(encoding), seed) for encoding, seed in as_dicts]
    batch = rollout_batch(params, as_dicts, max_steps=200)
    assert batch == rollout_batch(params, parsed, max_steps=200)
    assert batch[0] == rollout(params[0], COURSE.to_dict(), 1, max_steps=200)


@pytest.mark.parametrize(
    ("envs", "message"),
    [
        ([({"stump_height": [2, 1]}, 0)], "stump_height"),
        ([(COURSE, -1)], "seed"),
        ([COURSE], "envs\\[0\\]: expected an \\(encoding, seed\\) pair"),
    ],
)
def test_rollout_batch_names_a_bad_environment(envs: list, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        rollout_batch(initial_parameters(0)[None], envs, max_steps=10)


def test_one_env_serves_every_row() -> None:
    params = np.stack([initial_parameters(seed) for seed in range(3)])
    assert rollout_batch(params, [(COURSE, 1)], 200) == rollout_batch(params, [(COURSE, 1)] * 3, 200)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_parameters_are_refused(bad: float) -> None:
    params = initial_parameters(0)
    params[1234] = bad
    with pytest.raises(ParameterError, match="non-finite value at index 1234"):
        rollout(params, COURSE, 0)


def test_wrong_parameter_shape_and_arguments() -> None:
    with pytest.raises(ParameterError, match="2804"):
        rollout(np.zeros(10), COURSE, 0)
    with pytest.raises(ValueError, match="max_steps"):
        rollout(initial_parameters(0), COURSE, 0, max_steps=0)
    with pytest.raises(ValueError, match="2 parameter vectors but 3 environments"):
        rollout_batch(np.zeros((2, PARAMETER_COUNT)), [(COURSE, 0)] * 3)
    with pytest.raises(ParameterError, match="2804"):
        rollout_batch(np.zeros((0, 10)), [])
    assert rollout_batch(np.zeros((0, PARAMETER_COUNT)), []) == []


def test_rollout_fingerprint_is_stable_and_reflects_the_episodes(monkeypatch: pytest.MonkeyPatch) -> None:
    from worker.rollouts import rollout as rollout_module

    first = rollout_module.rollout_fingerprint()
    assert first == rollout_module.rollout_fingerprint() and len(first) == 32
    monkeypatch.setattr(rollout_module, "FINGERPRINT_COURSE", EnvEncoding.from_dict({"stump_height": [1, 2]}))
    assert rollout_module.rollout_fingerprint() != first
