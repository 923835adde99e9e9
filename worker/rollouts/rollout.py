"""Rollouts: controller parameters on an environment -> total reward, steps, reached end.

``rollout_batch`` steps K walkers in lockstep (``worker.rollouts.lockstep``), each with its
own parameters and course: one batched controller forward pass, state read and
lidar cast per step serve all K, so the Python cost per walker shrinks while Box2D's
physics (one world per walker) stays untouched.  A rollout's result does not depend on the batch it
ran in: every walker has its own world, and the batched computations are row-wise.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol.controller import initial_parameters
from protocol.encoding import DEFAULT_MAX_STEPS, EnvEncoding
from worker.environment.env import check_max_steps, check_seed
from worker.environment.walker_rows import EnvId
from worker.rollouts.lockstep import Lockstep
from worker.rollouts.policy import BatchedPolicy

# Walkers stepped together: wide enough to amortize the batched lidar and controller,
# small enough that one episode's end does not leave most of the batch idle.
LOCKSTEP_WIDTH = 64


@dataclass(frozen=True)
class RolloutResult:
    """The outcome of one deterministic episode."""

    reward: float
    steps: int
    reached_end: bool


def rollout(
    params: np.ndarray, encoding: EnvEncoding | dict, seed: int, max_steps: int = DEFAULT_MAX_STEPS
) -> RolloutResult:
    """One episode of the controller ``params`` on the environment (encoding, seed)."""
    return rollout_batch(np.atleast_2d(params), [(encoding, seed)], max_steps)[0]


def env_ids(envs: Sequence[tuple[EnvEncoding | dict, int]]) -> list[EnvId]:
    """(encoding, seed) pairs with each encoding parsed and each seed checked.

    An encoding may be given as an ``EnvEncoding`` or in its dict form, as everywhere
    else (``rollout``, the gymnasium environment); the lockstep groups walkers by
    course, so it needs the hashable ``EnvEncoding``.
    """
    parsed = []
    for index, env in enumerate(envs):
        if not isinstance(env, (tuple, list)) or len(env) != 2:
            raise ValueError(f"envs[{index}]: expected an (encoding, seed) pair, got {env!r}")
        parsed.append((EnvEncoding.from_dict(env[0]), check_seed(env[1])))
    return parsed


def rollout_batch(
    params: np.ndarray, envs: Sequence[tuple[EnvEncoding | dict, int]], max_steps: int = DEFAULT_MAX_STEPS
) -> list[RolloutResult]:
    """Episodes of K parameter vectors (K, 2804), row k on ``envs[k]`` (or all on one env).

    ``envs`` holds (encoding, seed) pairs, each encoding an ``EnvEncoding`` or its dict
    form; a single pair is used for every row.
    """
    max_steps = check_max_steps(max_steps)
    policy = BatchedPolicy(params)  # checks the parameters before any world is built
    envs = env_ids(envs)
    if len(envs) == 1 and len(policy) > 1:
        envs = list(envs) * len(policy)
    if len(envs) != len(policy):
        raise ValueError(f"rollout_batch: {len(policy)} parameter vectors but {len(envs)} environments")
    if not len(policy):
        return []
    lockstep = Lockstep(policy, envs, max_steps)
    lockstep.run()
    return [
        RolloutResult(score, steps, reached_end)
        for score, steps, reached_end in zip(
            lockstep.score.tolist(), lockstep.steps.tolist(), lockstep.reached_end.tolist()
        )
    ]


def rollout_rows(
    params: np.ndarray, envs: Sequence[tuple[EnvEncoding | dict, int]], max_steps: int
) -> list[RolloutResult]:
    """Episodes of every row (row k on ``envs[k]``), in lockstep groups of ``LOCKSTEP_WIDTH``."""
    results: list[RolloutResult] = []
    for start in range(0, len(params), LOCKSTEP_WIDTH):
        end = start + LOCKSTEP_WIDTH
        results += rollout_batch(params[start:end], envs[start:end], max_steps)
    return results


FINGERPRINT_COURSE = EnvEncoding.from_dict(
    {
        "roughness": 1.0,
        "stump_height": [0.5, 1.0],
        "gap_width": [1.0, 2.0],
        "step_height": [0.4, 0.8],
        "step_number": 2,
    }
)


def rollout_fingerprint() -> str:
    """A hash of a few fixed rollouts: equal on hosts that compute episodes bit for bit alike.

    Episodes run in a fresh world each, so the only way two hosts can disagree is in
    floating point (BLAS kernels, SIMD code paths, another Box2D build); this catches it.
    """
    params = np.stack([initial_parameters(seed) for seed in range(4)])
    results = rollout_batch(params, [(FINGERPRINT_COURSE, seed) for seed in range(4)], 300)
    digest = hashlib.sha256()
    for result in results:
        digest.update(np.array([result.reward, result.steps], dtype="<f8").tobytes())
    return digest.hexdigest()[:32]
