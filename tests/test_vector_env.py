"""The environment as gymnasium sees it: its checker, and ``make_vec``'s lockstep against SyncVectorEnv.

``SyncVectorEnv`` steps K single environments made by ``gymnasium.make``, so its
episodes are the single environment's; the vector entry point must give the same
observations, rewards, ends and infos bit for bit, autoresets included.
"""

from __future__ import annotations

from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv

import worker
from protocol.controller import initial_parameters
from protocol.encoding import EnvEncoding
from worker.environment.vector_env import ObstacleCourseVectorEnv
from worker.rollouts.policy import BatchedPolicy

ENCODINGS = [
    {"stump_height": [0.5, 1.0]},
    EnvEncoding.from_dict({"roughness": 2.0, "gap_width": [0.5, 1.5]}),
    {},
    {"step_height": [0.4, 0.8], "step_number": 2},
]
SEEDS = [3, 1, 4, 1]
MAX_STEPS = 60  # short: every row is truncated or falls, and restarts, several times
STEPS = 160


def test_check_env_passes_and_the_checker_is_on() -> None:
    env = gym.make(worker.ENV_ID, encoding=ENCODINGS[0], seed=3, render_mode="rgb_array")
    assert "PassiveEnvChecker" in str(env)
    check_env(env.unwrapped)


def _sync(mode: AutoresetMode, render_mode: str | None = None) -> SyncVectorEnv:
    makers = [
        partial(gym.make, worker.ENV_ID, encoding=e, seed=s, max_steps=MAX_STEPS, render_mode=render_mode)
        for e, s in zip(ENCODINGS, SEEDS)
    ]
    return SyncVectorEnv(makers, autoreset_mode=mode)


def _lockstep(mode: AutoresetMode, render_mode: str | None = None) -> VectorEnv:
    return gym.make_vec(
        worker.ENV_ID,
        num_envs=len(ENCODINGS),
        vectorization_mode="vector_entry_point",
        encoding=ENCODINGS,
        seed=SEEDS,
        max_steps=MAX_STEPS,
        autoreset_mode=mode,
        render_mode=render_mode,
    )


def _assert_same(ours: object, theirs: object, where: str) -> None:
    """Equal bit for bit: arrays (same dtype), tuples and dicts of them, object arrays of observations."""
    if isinstance(theirs, tuple):
        assert isinstance(ours, tuple) and len(ours) == len(theirs), where
        for i, (a, b) in enumerate(zip(ours, theirs)):
            _assert_same(a, b, f"{where}[{i}]")
    elif isinstance(theirs, dict):
        assert isinstance(ours, dict) and sorted(ours) == sorted(theirs), f"{where}: {sorted(ours)}"
        for key in theirs:
            _assert_same(ours[key], theirs[key], f"{where}[{key}]")
    elif isinstance(theirs, np.ndarray) and theirs.dtype == object:
        assert ours.dtype == object and len(ours) == len(theirs), where
        for a, b in zip(ours, theirs):
            assert (a is None) == (b is None), where
            if b is not None:
                _assert_same(a, b, where)
    else:
        theirs = np.asarray(theirs)
        assert np.asarray(ours).dtype == theirs.dtype, f"{where}: {np.asarray(ours).dtype} != {theirs.dtype}"
        np.testing.assert_array_equal(ours, theirs, err_msg=where)


def _actions(policy: BatchedPolicy, observations: np.ndarray, step: int) -> np.ndarray:
    actions = policy.act(observations)
    actions[2] = (1.0, 1.0, 1.0, -1.0)  # this walker falls in some 40 steps (a termination)
    if step % 7 == 0:
        actions[3] = np.nan if step % 14 == 0 else 2.5  # refused unless restarting; clipped to 1
    return actions


@pytest.mark.parametrize("mode", list(AutoresetMode), ids=lambda mode: mode.value)
def test_make_vec_episodes_equal_the_single_environments(mode: AutoresetMode) -> None:
    ours, theirs = _lockstep(mode), _sync(mode)
    assert isinstance(ours.unwrapped, ObstacleCourseVectorEnv)
    assert ours.metadata["autoreset_mode"] == theirs.metadata["autoreset_mode"] == mode
    assert ours.single_observation_space == theirs.single_observation_space
    assert ours.action_space == theirs.action_space
    policy = BatchedPolicy(np.stack([initial_parameters(seed) for seed in range(len(ENCODINGS))]))
    observations, info = ours.reset()
    _assert_same((observations, info), theirs.reset(), "reset")
    seen = {"terminated": 0, "truncated": 0}
    for step in range(STEPS):
        if step == 100:  # new courses in every row: row i gets seed 20 + i
            _assert_same(ours.reset(seed=20), theirs.reset(seed=20), f"reset at step {step}")
        actions = _actions(policy, observations, step)
        restarting = getattr(theirs, "_autoreset_envs", np.zeros(len(actions), dtype=bool))
        if np.isnan(actions[~restarting]).any() or mode == AutoresetMode.DISABLED and restarting.any():
            with pytest.raises((ValueError, RuntimeError)):
                ours.step(actions)
            actions[3] = 0.5
        if mode == AutoresetMode.DISABLED and restarting.any():
            options = {"reset_mask": restarting.copy()}
            _assert_same(ours.reset(options=options), theirs.reset(options=options), f"masked reset {step}")
        result = ours.step(actions)
        _assert_same(result, theirs.step(actions), f"step {step} ({mode.value})")
        observations = result[0]
        seen["terminated"] += int(result[2].sum())
        seen["truncated"] += int(result[3].sum())
    assert ours.unwrapped.course_seeds == [20, 21, 22, 23]
    assert seen["terminated"] >= 2 and seen["truncated"] >= 4, seen


def test_frames_are_the_single_environments() -> None:
    ours, theirs = (
        _lockstep(AutoresetMode.NEXT_STEP, "rgb_array"),
        _sync(AutoresetMode.NEXT_STEP, "rgb_array"),
    )
    ours.reset()
    theirs.reset()
    for step in range(3):
        for a, b in zip(ours.render(), theirs.render()):
            assert a.shape == (400, 600, 3)
            np.testing.assert_array_equal(a, b, err_msg=f"frame after {step * 5} steps")
        for _ in range(5):
            actions = np.full((len(ENCODINGS), 4), 0.4)
            ours.step(actions)
            theirs.step(actions)


def test_one_encoding_and_seed_serve_every_row_as_in_sync_mode() -> None:
    kwargs = {"encoding": ENCODINGS[0], "seed": 5, "max_steps": 30}
    ours = gym.make_vec(worker.ENV_ID, num_envs=3, **kwargs)  # the vector entry point by default
    theirs = gym.make_vec(worker.ENV_ID, num_envs=3, vectorization_mode="sync", **kwargs)
    assert isinstance(ours, ObstacleCourseVectorEnv) and isinstance(theirs, SyncVectorEnv)
    _assert_same(ours.reset(), theirs.reset(), "reset")
    actions = np.tile([0.3, -0.2, 0.5, 0.1], (3, 1))
    for step in range(40):
        _assert_same(ours.step(actions), theirs.step(actions), f"step {step}")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"num_envs": 2, "encoding": [{}, {}, {}]}, "encoding: expected one value or 2"),
        ({"num_envs": 2, "encoding": {"gap_width": [3, 1]}}, "gap_width"),
        ({"num_envs": 2, "seed": [1, -1]}, "seed"),
        ({"num_envs": 2, "max_steps": 0}, "max_steps"),
        ({"num_envs": 2, "autoreset_mode": "Sometimes"}, "autoreset_mode: expected one of NextStep"),
        ({"num_envs": 2, "render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_arguments_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ObstacleCourseVectorEnv(**kwargs)


def test_misuse_is_refused() -> None:
    envs = ObstacleCourseVectorEnv(2)
    with pytest.raises(RuntimeError, match="before reset"):
        envs.step(np.zeros((2, 4)))
    envs.reset()
    with pytest.raises(ValueError, match=r"actions: expected \(2, 4\)"):
        envs.step(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.zeros(2, dtype=bool)})
    with pytest.raises(ValueError, match="seed"):
        envs.reset(seed=[1, 2, 3])
