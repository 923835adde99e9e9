"""K episodes of K controllers stepped in lockstep until every one has ended.

Each step is one batched controller forward pass over the live rows of a
``WalkerRows`` (``worker.environment.walker_rows``), so the walkers' physics and
rewards stay those of the gymnasium environment, bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from worker.environment.episode import shaping
from worker.environment.walker_rows import EnvId, WalkerRows, outcome
from worker.rollouts.policy import BatchedPolicy


class Lockstep:
    """K episodes advanced together until every one has ended; then ``score`` etc. hold them.

    Row k is ``policy``'s k-th controller on ``envs[k]``.
    """

    def __init__(self, policy: BatchedPolicy, envs: Sequence[EnvId], max_steps: int) -> None:
        k = len(envs)
        self.rows = WalkerRows(envs)
        self.max_steps = max_steps
        self.policy = policy
        self.live = np.arange(k)
        self.score = np.zeros(k)
        self.steps = np.zeros(k, dtype=np.int64)
        self.reached_end = np.zeros(k, dtype=bool)
        # Gymnasium's reset step: zero action, a reward baseline, nothing scored.
        first = self.rows.advance(self.live, np.zeros((k, 4)))
        self.observations = first.observations
        self.prev_shaping = shaping(first.x, first.hull_angle)

    def step(self) -> None:
        """Advance every live episode by one step, score it, and drop those that ended."""
        step = self.rows.advance(self.live, self.policy.act(self.observations))
        result = outcome(step, self.prev_shaping)
        self.observations, self.prev_shaping = step.observations, result.shaping
        self.score[self.live] += result.reward
        self.steps[self.live] += 1
        self.reached_end[self.live] |= result.at_end
        ended = result.fallen | result.at_end | (self.steps[self.live] >= self.max_steps)
        if ended.any():
            keep = np.flatnonzero(~ended)
            self.live = self.live[keep]
            self.observations = self.observations[keep]
            self.prev_shaping = self.prev_shaping[keep]
            self.policy = self.policy.rows(keep)

    def run(self) -> None:
        """Step until every episode has ended."""
        while len(self.live):
            self.step()
