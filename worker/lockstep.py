"""K walkers stepped in lockstep, each with its own controller and course, as arrays.

Per step, one batched controller forward pass, one batched motor write, each world's
Box2D step, one batched state read, one batched lidar cast and the rewards of all
live walkers in NumPy: the Python cost per walker-step is a few operations' share,
while every walker keeps its own world, untouched physics and row-wise arithmetic.
An episode is the one ``worker.episode.Episode`` computes for the gymnasium
environment, bit for bit (``tests/test_rollout.py``, ``tests/test_world_arrays.py``):
the same operations in the same order, in float64, rounded to float32 where
gymnasium's observation is.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from protocol.encoding import EnvEncoding
from worker.contact_flags import HULL_FLAG, LEG_FLAGS
from worker.course import FINISH_X
from worker.env import course_and_windows
from worker.episode import FALL_REWARD, TORQUE_COST, shaping
from worker.lidar import Lidar
from worker.policy import BatchedPolicy
from worker.walker_world import (
    ANGULAR_VELOCITY_SCALE,
    MOTORS_TORQUE,
    SPEED_HIP,
    SPEED_KNEE,
    VELOCITY_X_SCALE,
    VELOCITY_Y_SCALE,
    WalkerWorld,
)
from worker.world_arrays import HULL_X, HULL_Y, world_arrays

EnvId = tuple[EnvEncoding, int]

_SPEEDS = np.array([SPEED_HIP, SPEED_KNEE, SPEED_HIP, SPEED_KNEE])
# Observation columns: where each of Box2D's numbers (``WalkerWorld.observe``) goes,
# the contact flags, and the factors, offsets and divisors gymnasium applies to them.
_BOX2D_COLUMNS = [0, 1, 2, 3, 6, 7, 8, 9, 10, 11, 12, 13]
_STATE_COLUMNS = [0, 1, 2, 3, 4, 6, 9, 11, 5, 7, 10, 12]
_CONTACTS = [8, 13]
_OBSERVED_HULL_ANGLE = 0
_FACTORS = np.ones(14)
_FACTORS[[1, 2, 3]] = ANGULAR_VELOCITY_SCALE, VELOCITY_X_SCALE, VELOCITY_Y_SCALE
_KNEES = [6, 11]
_DIVISORS = np.ones(14)
_DIVISORS[[5, 10, 7, 12]] = SPEED_HIP, SPEED_HIP, SPEED_KNEE, SPEED_KNEE


class Lockstep:
    """K episodes advanced together until every one has ended; then ``score`` etc. hold them.

    Row k is ``policy``'s k-th controller on ``envs[k]``.
    """

    def __init__(self, policy: BatchedPolicy, envs: Sequence[EnvId], max_steps: int) -> None:
        unique = list(dict.fromkeys(envs))
        built = [course_and_windows(encoding, seed) for encoding, seed in unique]
        self.lidar = Lidar([windows for _, windows in built])
        self.course_index = np.array([unique.index(env) for env in envs], dtype=np.int64)
        k = len(envs)
        self.max_steps = max_steps
        self.contact_flags = np.zeros((k, 3))
        self.worlds = world_arrays(
            [WalkerWorld(built[c][0], self.contact_flags[row]) for row, c in enumerate(self.course_index)]
        )
        self.policy = policy
        self.live = np.arange(k)
        self.score = np.zeros(k)
        self.steps = np.zeros(k, dtype=np.int64)
        self.reached_end = np.zeros(k, dtype=bool)
        self.observations = np.empty((k, 24), dtype=np.float32)
        # Gymnasium's reset step: zero action, a reward baseline, nothing scored.
        x, hull_angle, _, _ = self._advance(np.zeros((k, 4)))
        self.prev_shaping = shaping(x, hull_angle)

    def _advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Drive and step the live walkers, observe them.

        Returns hull x, hull angle, |actions| clipped to 1 and the contact flags.
        """
        commands = np.empty((len(actions), 8))
        speeds, torques = commands[:, :4], commands[:, 4:]
        np.sign(actions, out=speeds)
        speeds *= _SPEEDS
        speeds += 0.0  # no motor speed of -0.0: gymnasium's is 0.0 for a zero action
        magnitudes = np.minimum(np.abs(actions), 1.0)
        np.multiply(MOTORS_TORQUE, magnitudes, out=torques)
        box2d = self.worlds.step(commands)
        flags = self.contact_flags[self.live]
        state = np.empty((len(box2d), 14))
        state[:, _STATE_COLUMNS] = box2d[:, _BOX2D_COLUMNS]
        state[:, _CONTACTS] = flags[:, LEG_FLAGS]
        state *= _FACTORS
        state[:, _KNEES] += 1.0
        state /= _DIVISORS
        x, y = box2d[:, HULL_X].astype(np.float64), box2d[:, HULL_Y].astype(np.float64)
        self.observations[:, :14] = state
        self.observations[:, 14:] = self.lidar.cast(self.course_index, x, y)
        return x, state[:, _OBSERVED_HULL_ANGLE], magnitudes, flags

    def step(self) -> None:
        """Advance every live episode by one step, score it, and drop those that ended."""
        x, hull_angle, magnitudes, flags = self._advance(self.policy.act(self.observations))
        now = shaping(x, hull_angle)
        effort = magnitudes[:, 0] + magnitudes[:, 1] + magnitudes[:, 2] + magnitudes[:, 3]
        reward = now - self.prev_shaping - TORQUE_COST * effort
        self.prev_shaping = now
        fallen = (flags[:, HULL_FLAG] > 0) | (x < 0)
        reward[fallen] = FALL_REWARD
        at_end = x > FINISH_X
        self.score[self.live] += reward
        self.steps[self.live] += 1
        self.reached_end[self.live] |= at_end
        ended = fallen | at_end | (self.steps[self.live] >= self.max_steps)
        if ended.any():
            keep = np.flatnonzero(~ended)
            self.live = self.live[keep]
            self.worlds.select(self.live)
            self.course_index = self.course_index[keep]
            self.observations = self.observations[keep]
            self.prev_shaping = self.prev_shaping[keep]
            self.policy = self.policy.rows(keep)

    def run(self) -> None:
        """Step until every episode has ended."""
        while len(self.live):
            self.step()
