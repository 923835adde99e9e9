"""One ES step of an agent on an environment, with the evaluation of the agent it starts from.

This is the unit of work POET's main loop does for every active pair each iteration and
that the paper's control experiments (``coordinator.experiments``) do for each of their
runs: offsets drawn from the caller's random stream, the mirrored rollouts and one
evaluation put on a ``JobPlan`` (so that many agents' steps share one round trip), and,
once the plan has run, the evaluation and ``es_update``'s new parameters and state.
Drawing, requesting and updating in this one order is what makes a step the same bits
wherever it runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coordinator.algorithm.es import ESConfig, OptimizerState, UpdateResult, es_update
from coordinator.algorithm.job_plan import Evaluation, JobPlan
from protocol.messages import EnvSpec
from protocol.noise_table import NoiseTable, draw_offsets
from protocol.stable_random import StableRandom


@dataclass(frozen=True)
class StepRequest:
    """An ES step on a plan: what it started from and its requests' handles."""

    theta: np.ndarray
    optimizer: OptimizerState
    offsets: np.ndarray
    mirrored: int
    evaluation: int


def request_step(
    plan: JobPlan,
    rng: StableRandom,
    theta: np.ndarray,
    optimizer: OptimizerState,
    env: EnvSpec,
    es: ESConfig,
    table_size: int,
    max_steps: int,
) -> StepRequest:
    """Draw the step's offsets from ``rng`` and put its rollouts and theta's evaluation on ``plan``."""
    offsets = draw_offsets(rng, es.pairs, table_size)
    mirrored = plan.mirrored(theta, optimizer.sigma, offsets, env, max_steps)
    evaluation = plan.evaluate(theta, env, max_steps)
    return StepRequest(theta, optimizer, offsets, mirrored, evaluation)


def step_outcome(
    plan: JobPlan, request: StepRequest, table: NoiseTable, es: ESConfig
) -> tuple[Evaluation, UpdateResult]:
    """After ``plan`` ran: the starting agent's evaluation, and the parameters and state after the step."""
    update = es_update(
        request.theta, request.optimizer, request.offsets, plan.returns(request.mirrored), table, es
    )
    return plan.evaluation(request.evaluation), update
