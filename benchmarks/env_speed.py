"""Environment steps per second on one core, against gymnasium's Hardcore walker.

Prints one JSON line.  All three figures come from the same run, measured in
interleaved rounds (each as long as one lockstep batch), with the same controllers
(N(0, 0.1^2) parameters, 24-40-40-4 tanh, NumPy) and episodes of at most 2,000 steps
with their resets included:

* ``single_steps_per_s``: ``gymnasium.make("poet/ObstacleCourse-v0")`` stepped one
  course at a time through the gymnasium API;
* ``lockstep_steps_per_s``: K walkers stepped in lockstep (``rollout_batch``, as a
  worker runs them; K = 64 by default, the worker's width), each round on a new course;
* ``gymnasium_hardcore_steps_per_s``: gymnasium's ``BipedalWalkerHardcore-v3``
  (unwrapped).

The course is the Hardcore course's obstacle mix in this project's genes: stumps
1-2 steps high, gaps 2-3 steps wide, stairs of 4 steps 1 step high, roughness 1.
``worker_rss_mib`` is the resident memory of a fresh process holding one
environment and a controller after 200 steps.  ``*_box2d_step_us`` is the time spent
inside ``b2World.Step`` per step (measured in a separate, instrumented pass): the same
physics in both, plus the contact-listener callbacks Box2D makes into Python from
inside the step (gymnasium's cost a few microseconds a step; ours next to nothing).
``physics_bound_vs_gymnasium`` (gymnasium's time per step over ours inside
``b2World.Step``) is what this environment would reach with no Python around its
physics at all.

    python -m benchmarks.env_speed [--rounds 6] [--lockstep 64] [--max-steps 2000] [--physics-seconds 2]
        [--smoke]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

import Box2D
import gymnasium as gym
import numpy as np

import worker  # noqa: F401  (registers poet/ObstacleCourse-v0)
from benchmarks import smoke
from protocol.controller import initial_parameters
from protocol.encoding import EnvEncoding
from worker.rollouts.policy import BatchedPolicy
from worker.rollouts.rollout import LOCKSTEP_WIDTH, rollout_batch

HARDCORE_LIKE = EnvEncoding.from_dict(
    {"roughness": 1.0, "stump_height": [1.0, 2.0], "gap_width": [2.0, 3.0], "step_height": [1.0, 1.0],
     "step_number": 4}
)
MAX_STEPS = 2000
KEYS = (  # the JSON line's (benchmarks.smoke)
    "benchmark",
    "single_steps_per_s",
    "lockstep_steps_per_s",
    "lockstep_k",
    "gymnasium_hardcore_steps_per_s",
    "single_vs_gymnasium",
    "lockstep_vs_gymnasium",
    "ours_box2d_step_us",
    "gymnasium_box2d_step_us",
    "physics_bound_vs_gymnasium",
    "worker_rss_mib",
)
SMOKE = {"rounds": 1, "lockstep": 2, "max_steps": 50, "physics_seconds": 0.02}


class _Tally:
    """Steps and seconds accumulated by one kind of measurement over the rounds."""

    def __init__(self) -> None:
        self.steps = 0
        self.seconds = 0.0
        self.episodes = 0

    @property
    def rate(self) -> float:
        return self.steps / self.seconds


def _episodes(
    env: gym.Env,
    controllers: list[BatchedPolicy],
    seconds: float,
    tally: _Tally,
    seeded: bool = False,
    max_steps: int = MAX_STEPS,
) -> None:
    """Whole episodes through the gymnasium API for ``seconds``, cycling through controllers.

    ``seeded`` resets with the episode's number as seed: gymnasium's Hardcore walker
    draws a new course at every reset, and so the same courses come in every run of
    the benchmark (ours replays its one course; the lockstep's are numbered too).
    """
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        policy = controllers[tally.episodes % len(controllers)]
        observation, _ = env.reset(seed=tally.episodes) if seeded else env.reset()
        for _ in range(max_steps):
            observation, _, terminated, truncated, _ = env.step(policy.act(observation[None])[0])
            tally.steps += 1
            if terminated or truncated:
                break
        tally.episodes += 1
    tally.seconds += time.perf_counter() - start


def _lockstep_batch(params: np.ndarray, tally: _Tally, max_steps: int = MAX_STEPS) -> float:
    """One lockstep batch of every controller on a new course; returns its duration."""
    start = time.perf_counter()
    results = rollout_batch(params, [(HARDCORE_LIKE, tally.episodes)], max_steps)
    duration = time.perf_counter() - start
    tally.steps += sum(r.steps for r in results)
    tally.seconds += duration
    tally.episodes += 1
    return duration


_RSS_PROBE = """
import gymnasium as gym, worker
from protocol.controller import initial_parameters
from worker.rollouts.policy import BatchedPolicy
from benchmarks.env_speed import HARDCORE_LIKE
env = gym.make("poet/ObstacleCourse-v0", encoding=HARDCORE_LIKE, seed=0)
policy = BatchedPolicy(initial_parameters(0))
observation, _ = env.reset()
for _ in range(200):
    observation, *_ = env.step(policy.act(observation[None])[0])
with open("/proc/self/status") as status:
    print(next(int(line.split()[1]) for line in status if line.startswith("VmRSS")))
"""


def worker_rss_mib() -> float:
    """Resident memory of a fresh process with one environment and controller loaded."""
    kib = subprocess.run([sys.executable, "-c", _RSS_PROBE], capture_output=True, text=True, check=True)
    return int(kib.stdout.strip()) / 1024


def box2d_step_us(run: Callable[[], object]) -> float:
    """Mean time inside ``b2World.Step`` while ``run()`` steps environments."""
    # The class holds a binding wrapper; reading it through the class gives the plain
    # function, which is what we call, and the wrapper is what we put back.
    descriptor = vars(Box2D.b2World)["Step"]
    original = Box2D.b2World.Step
    spent = [0.0, 0]

    def timed(world: Box2D.b2World, *args: float) -> None:
        start = time.perf_counter()
        original(world, *args)
        spent[0] += time.perf_counter() - start
        spent[1] += 1

    Box2D.b2World.Step = timed
    try:
        run()
    finally:
        Box2D.b2World.Step = descriptor
    return spent[0] / max(spent[1], 1) * 1e6


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=6, help="interleaved rounds of the three measurements")
    parser.add_argument(
        "--lockstep", type=int, default=LOCKSTEP_WIDTH, help="walkers stepped together (the worker's)"
    )
    parser.add_argument("--max-steps", type=int, default=MAX_STEPS, help="an episode's step limit")
    parser.add_argument(
        "--physics-seconds", type=float, default=2.0, help="gymnasium's instrumented pass (b2World.Step)"
    )
    args = smoke.parse_args(parser, SMOKE, argv)
    steps = args.max_steps
    params = np.stack([initial_parameters(seed) for seed in range(args.lockstep)])
    controllers = [BatchedPolicy(p) for p in params]
    ours = gym.make("poet/ObstacleCourse-v0", encoding=HARDCORE_LIKE, seed=0, max_steps=steps)
    hardcore = gym.make("BipedalWalkerHardcore-v3").unwrapped
    single, reference, lockstep = _Tally(), _Tally(), _Tally()
    for _ in range(args.rounds):
        # Interleaved, each for as long as one lockstep batch took: slow drifts of this
        # shared machine's speed then affect all three alike, and the ratios hold.
        duration = _lockstep_batch(params, lockstep, steps)
        _episodes(ours, controllers, duration, single, max_steps=steps)
        _episodes(hardcore, controllers, duration, reference, seeded=True, max_steps=steps)
    ours_physics = box2d_step_us(lambda: _lockstep_batch(params, _Tally(), steps))
    reference_physics = box2d_step_us(
        lambda: _episodes(hardcore, controllers, args.physics_seconds, _Tally(), seeded=True, max_steps=steps)
    )
    print(json.dumps({
        "benchmark": "env_speed",
        "single_steps_per_s": round(single.rate),
        "lockstep_steps_per_s": round(lockstep.rate),
        "lockstep_k": args.lockstep,
        "gymnasium_hardcore_steps_per_s": round(reference.rate),
        "single_vs_gymnasium": round(single.rate / reference.rate, 2),
        "lockstep_vs_gymnasium": round(lockstep.rate / reference.rate, 2),
        "ours_box2d_step_us": round(ours_physics, 1),
        "gymnasium_box2d_step_us": round(reference_physics, 1),
        "physics_bound_vs_gymnasium": round(1e6 / reference.rate / ours_physics, 2),
        "worker_rss_mib": round(worker_rss_mib(), 1),
    }))


if __name__ == "__main__":
    main()
