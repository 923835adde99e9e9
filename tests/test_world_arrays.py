"""Lockstep worlds read and driven through Box2D's memory step exactly as through the binding."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import worker  # noqa: F401
from protocol.controller import initial_parameters
from protocol.encoding import EnvEncoding
from worker.physics import world_arrays as world_arrays_module
from worker.physics.box2d_memory import find_layout
from worker.physics.course import build_course
from worker.physics.walker_world import WalkerWorld
from worker.physics.world_arrays import BindingWorlds, MemoryWorlds, verified_layout, world_arrays
from worker.rollouts.policy import BatchedPolicy
from worker.rollouts.rollout import rollout, rollout_batch

COURSE = EnvEncoding.from_dict(
    {"roughness": 1.0, "stump_height": [0.3, 0.8], "gap_width": [0.5, 1.0], "step_height": [0.3, 0.6],
     "step_number": 2}
)


def _walkers(count: int) -> tuple[list[WalkerWorld], np.ndarray]:
    """``count`` walkers on one course, with the contact-flag array they record into."""
    flags = np.zeros((count, 3))
    course = build_course(COURSE, 3)
    return [WalkerWorld(course, flags[row]) for row in range(count)], flags


def test_the_layout_is_found_and_used_here() -> None:
    layout = verified_layout()
    assert layout is not None and layout == find_layout()
    assert isinstance(world_arrays(_walkers(1)[0]), MemoryWorlds)


def test_memory_steps_are_the_bindings_bit_for_bit_while_walkers_drop_out() -> None:
    memory_walkers, memory_flags = _walkers(5)
    binding_walkers, binding_flags = _walkers(5)
    memory = MemoryWorlds(memory_walkers, verified_layout())
    binding = BindingWorlds(binding_walkers)
    rng = np.random.default_rng(7)
    rows = np.arange(5)
    for step in range(400):
        if step in (150, 300):
            rows = rows[1:]  # a walker's episode ended: the others go on
            memory.select(rows)
            binding.select(rows)
        actions = rng.uniform(-1, 1, size=(len(rows), 4))
        commands = np.concatenate([np.sign(actions) * 6.0, 80.0 * np.abs(actions)], axis=1)
        ours, theirs = memory.step(commands), binding.step(commands)
        np.testing.assert_array_equal(ours.view(np.uint32), theirs.view(np.uint32), err_msg=f"step {step}")
        np.testing.assert_array_equal(memory_flags, binding_flags, err_msg=f"step {step}")
    assert memory_flags[:, :2].any(), "no leg ever touched the ground: contacts untested"


def test_new_worlds_put_into_rows_step_as_through_the_binding() -> None:
    memory_walkers, memory_flags = _walkers(4)
    binding_walkers, binding_flags = _walkers(4)
    memory = MemoryWorlds(memory_walkers, verified_layout())
    binding = BindingWorlds(binding_walkers)
    course = build_course(COURSE, 5)
    rng = np.random.default_rng(3)
    for step in range(240):
        if step in (60, 150):  # new episodes in rows 1 and 3, on another course
            rows = np.array([1, 3])
            for worlds, flags in ((memory, memory_flags), (binding, binding_flags)):
                flags[rows] = 0.0
                worlds.replace(rows, [WalkerWorld(course, flags[row]) for row in rows])
        actions = rng.uniform(-1, 1, size=(4, 4))
        commands = np.concatenate([np.sign(actions) * 6.0, 80.0 * np.abs(actions)], axis=1)
        ours, theirs = memory.step(commands), binding.step(commands)
        np.testing.assert_array_equal(ours.view(np.uint32), theirs.view(np.uint32), err_msg=f"step {step}")
        np.testing.assert_array_equal(memory_flags, binding_flags, err_msg=f"step {step}")
    assert memory.worlds[1] is not memory_walkers[1] and memory.worlds[0] is memory_walkers[0]


def _episode_in_the_environment(params: np.ndarray, max_steps: int) -> tuple[float, int, list[int]]:
    """Score and steps through the gymnasium environment, and the steps after which the walker slept."""
    env = gym.make("poet/ObstacleCourse-v0", encoding=EnvEncoding(), seed=1, max_steps=max_steps)
    policy = BatchedPolicy(params)
    observation, _ = env.reset()
    total, asleep = 0.0, []
    for step in range(max_steps):
        observation, reward, terminated, truncated, _ = env.step(policy.act(observation[None])[0])
        total += reward
        if not env.unwrapped.episode.world.hull.awake:
            asleep.append(step)
        if terminated or truncated:
            break
    return total, step + 1, asleep


def test_a_walker_that_falls_asleep_is_woken_as_setting_its_motors_wakes_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    params = initial_parameters(1)
    total, steps, asleep = _episode_in_the_environment(params, 300)
    assert asleep, "the walker never slept: the wake-up is untested"
    result = rollout(params, EnvEncoding(), 1, max_steps=300)
    assert (result.reward, result.steps) == (total, steps)
    monkeypatch.setattr(WalkerWorld, "wake", lambda self: None)
    assert rollout(params, EnvEncoding(), 1, max_steps=300).reward != total, "not waking made no difference"


def test_a_wrong_offset_is_caught_by_the_check() -> None:
    layout = verified_layout()
    wrong = dataclasses.replace(layout, body_angle=layout.body_angle - 4)  # the angle at the step's start
    assert not world_arrays_module._same_steps(wrong)


def test_without_a_layout_the_binding_gives_the_same_rollouts(monkeypatch: pytest.MonkeyPatch) -> None:
    params = np.stack([initial_parameters(seed) for seed in range(4)])
    envs = [(COURSE, seed) for seed in range(4)]
    through_memory = rollout_batch(params, envs, max_steps=300)
    monkeypatch.setattr(world_arrays_module, "verified_layout", lambda: None)
    assert isinstance(world_arrays(_walkers(1)[0]), BindingWorlds)
    assert rollout_batch(params, envs, max_steps=300) == through_memory
