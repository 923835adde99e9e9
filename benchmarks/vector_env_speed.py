"""``make_vec``'s lockstep vector environment against ``SyncVectorEnv`` of the same environment.

Prints one JSON line: environment steps per second (``num_envs`` per ``step`` call)
of ``gymnasium.make_vec("poet/ObstacleCourse-v0", vectorization_mode="vector_entry_point")``
and of ``SyncVectorEnv`` over ``gymnasium.make`` of the same K courses (the Hardcore
obstacle mix of ``benchmarks.env_speed``, K seeds), both with gymnasium's default
NEXT_STEP autoreset and the same batched controllers (N(0, 0.1^2) parameters), whose
forward pass is in both figures.  The two are measured in interleaved rounds of equal
length, so that the shared machine's drifts hit both alike.  Both step the same
episodes bit for bit (``tests/test_vector_env.py``).

    python -m benchmarks.vector_env_speed [--num-envs 16] [--seconds 4] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from functools import partial

import gymnasium as gym
import numpy as np
from gymnasium.vector import SyncVectorEnv, VectorEnv

import worker
from benchmarks import smoke
from benchmarks.env_speed import HARDCORE_LIKE, MAX_STEPS
from protocol.controller import initial_parameters
from worker.rollouts.policy import BatchedPolicy

ROUNDS = 4
KEYS = (  # the JSON line's (benchmarks.smoke)
    "benchmark",
    "num_envs",
    "vector_entry_point_steps_per_s",
    "sync_vector_env_steps_per_s",
    "vector_entry_point_vs_sync",
)
SMOKE = {"num_envs": 2, "seconds": 0.04}


def _steps(envs: VectorEnv, policy: BatchedPolicy, seconds: float, state: dict) -> tuple[int, float]:
    """Step ``envs`` for ``seconds`` from its last observations; (environment steps, seconds)."""
    observations, calls = state["observations"], 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        observations = envs.step(policy.act(observations))[0]
        calls += 1
    state["observations"] = observations
    return calls * envs.num_envs, time.perf_counter() - start


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=16, help="environments stepped together (K)")
    parser.add_argument("--seconds", type=float, default=4.0, help="measuring time, split between the two")
    args = smoke.parse_args(parser, SMOKE, argv)
    k, seeds = args.num_envs, list(range(args.num_envs))
    ours = gym.make_vec(
        worker.ENV_ID,
        num_envs=k,
        vectorization_mode="vector_entry_point",
        encoding=HARDCORE_LIKE,
        seed=seeds,
        max_steps=MAX_STEPS,
    )
    sync = SyncVectorEnv(
        [partial(gym.make, worker.ENV_ID, encoding=HARDCORE_LIKE, seed=s, max_steps=MAX_STEPS) for s in seeds]
    )
    policy = BatchedPolicy(np.stack([initial_parameters(seed) for seed in seeds]))
    totals = {"vector_entry_point": [0, 0.0], "sync": [0, 0.0]}
    states = {
        name: {"observations": envs.reset()[0]}
        for name, envs in (("vector_entry_point", ours), ("sync", sync))
    }
    for _ in range(ROUNDS):
        for name, envs in (("vector_entry_point", ours), ("sync", sync)):
            steps, seconds = _steps(envs, policy, args.seconds / ROUNDS / 2, states[name])
            totals[name][0] += steps
            totals[name][1] += seconds
    rates = {name: steps / seconds for name, (steps, seconds) in totals.items()}
    print(
        json.dumps(
            {
                "benchmark": "vector_env_speed",
                "num_envs": k,
                "vector_entry_point_steps_per_s": round(rates["vector_entry_point"]),
                "sync_vector_env_steps_per_s": round(rates["sync"]),
                "vector_entry_point_vs_sync": round(rates["vector_entry_point"] / rates["sync"], 2),
            }
        )
    )


if __name__ == "__main__":
    main()
