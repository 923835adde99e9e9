"""The gymnasium environment: registration, identity, episode ends and rendering."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import worker  # noqa: F401
from protocol.controller import initial_parameters
from protocol.encoding import EncodingError, EnvEncoding
from worker.physics.course import FINISH_X
from worker.rollouts.policy import BatchedPolicy

STUMPS = {"stump_height": [0.5, 1.0]}


def _episode(env: gym.Env, params: np.ndarray, limit: int = 300) -> tuple[list[np.ndarray], list[float]]:
    policy = BatchedPolicy(params)
    observation, _ = env.reset()
    observations, rewards = [observation], []
    for _ in range(limit):
        observation, reward, terminated, truncated, _ = env.step(policy.act(observation[None])[0])
        observations.append(observation)
        rewards.append(reward)
        if terminated or truncated:
            break
    return observations, rewards


def test_module_form_registers_without_import() -> None:
    env = gym.make("worker:poet/ObstacleCourse-v0", encoding=STUMPS, seed=3)
    observation, info = env.reset()
    assert observation.shape == (24,) and observation.dtype == np.float32
    assert env.observation_space.contains(observation)
    assert info == {"score": 0.0, "steps": 0, "reached_end": False, "solved": False}


def test_every_reset_replays_the_same_episode() -> None:
    env = gym.make("poet/ObstacleCourse-v0", encoding=STUMPS, seed=3)
    first = _episode(env, initial_parameters(1))
    second = _episode(env, initial_parameters(1))
    other = gym.make("poet/ObstacleCourse-v0", encoding=EnvEncoding.from_dict(STUMPS), seed=3)
    third = _episode(other, initial_parameters(1))
    assert len(first[1]) > 10
    for a, b, c in zip(first[0], second[0], third[0]):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert first[1] == second[1] == third[1]


def test_seed_changes_course_and_push() -> None:
    a = gym.make("poet/ObstacleCourse-v0", encoding=STUMPS, seed=3).unwrapped
    b = gym.make("poet/ObstacleCourse-v0", encoding=STUMPS, seed=4).unwrapped
    assert a.terrain_shapes != b.terrain_shapes
    assert a.initial_force != b.initial_force
    a.reset(seed=4)
    assert a.terrain_shapes == b.terrain_shapes and a.initial_force == b.initial_force


def test_step_limit_truncates() -> None:
    env = gym.make("poet/ObstacleCourse-v0", seed=0, max_steps=25)
    env.reset()
    for step in range(25):
        _, _, terminated, truncated, info = env.step(np.full(4, 0.3))
        assert not terminated
        assert truncated == (step == 24)
    assert info["steps"] == 25
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(np.zeros(4))


def test_fall_ends_with_minus_100() -> None:
    env = gym.make("poet/ObstacleCourse-v0", seed=0)
    env.reset()
    for _ in range(500):  # no motor torque: the legs fold and the hull hits the ground
        _, reward, terminated, _, info = env.step(np.zeros(4))
        if terminated:
            break
    assert terminated and reward == -100.0
    assert not info["reached_end"] and not info["solved"]


def test_reaching_the_end_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    env = gym.make("poet/ObstacleCourse-v0", seed=0).unwrapped
    env.reset()
    monkeypatch.setattr("worker.environment.episode.FINISH_X", 0.0)  # the finish line under the walker
    _, _, terminated, _, info = env.step(np.zeros(4))
    assert terminated and info["reached_end"]
    assert FINISH_X > 80


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"encoding": {"stump_height": [2, 1]}}, "stump_height"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"max_steps": 0}, "max_steps"),
        ({"render_mode": "ansi"}, "render_mode"),
    ],
)
def test_bad_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises((ValueError, EncodingError), match=message):
        gym.make("poet/ObstacleCourse-v0", **kwargs)


def test_bad_action_is_refused() -> None:
    env = gym.make("poet/ObstacleCourse-v0", seed=0)
    env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(3))


def test_rgb_frames_show_the_walker_moving() -> None:
    env = gym.make("poet/ObstacleCourse-v0", encoding=STUMPS, seed=1, render_mode="rgb_array")
    env.reset()
    first = env.render()
    for _ in range(30):
        env.step(np.array([0.8, -0.5, -0.8, 0.5]))
    later = env.render()
    assert first.shape == (400, 600, 3) and first.dtype == np.uint8
    assert len(np.unique(first.reshape(-1, 3), axis=0)) > 4  # sky, ground, walker, lidar
    assert (first != later).any()
