"""K walkers as rows of arrays: each its own course and world, all advanced by one call.

Per step, one batched motor write, each world's Box2D step, one batched state read,
one batched lidar cast and the rewards of all rows stepped, in NumPy: the Python cost
per walker-step is a few operations' share, while every walker keeps its own world,
untouched physics and row-wise arithmetic.  ``worker.rollouts.lockstep`` drives the
rows with controllers, ``worker.environment.vector_env`` with a caller's actions.
An episode is the one ``worker.environment.episode.Episode`` computes for the gymnasium
environment, bit for bit (``tests/test_rollout.py``, ``tests/test_world_arrays.py``):
the same operations in the same order, in float64, rounded to float32 where
gymnasium's observation is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol.encoding import EnvEncoding
from worker.environment.env import course_and_windows
from worker.environment.episode import FALL_REWARD, TORQUE_COST, shaping
from worker.physics.contact_flags import HULL_FLAG, LEG_FLAGS
from worker.physics.course import FINISH_X
from worker.physics.lidar import Lidar
from worker.physics.walker_world import (
    ANGULAR_VELOCITY_SCALE,
    MOTORS_TORQUE,
    SPEED_HIP,
    SPEED_KNEE,
    VELOCITY_X_SCALE,
    VELOCITY_Y_SCALE,
    WalkerWorld,
)
from worker.physics.world_arrays import HULL_X, HULL_Y, world_arrays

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


@dataclass
class Advance:
    """What one step of some rows gives: their observations and what their rewards need."""

    observations: np.ndarray  # (n, 24) float32, as gymnasium observes
    x: np.ndarray  # hull x
    hull_angle: np.ndarray  # as observed
    magnitudes: np.ndarray  # |actions| clipped to 1 (the torque cost's)
    flags: np.ndarray  # the contact flags after the step (``worker.physics.contact_flags``)


class WalkerRows:
    """K walkers, each in its own world on its own course, driven and observed as arrays.

    Worlds, observations and rewards, shared by ``worker.rollouts.lockstep.Lockstep``
    (a policy's rollouts, rows dropping out as their episodes end) and
    ``worker.environment.vector_env`` (gymnasium's vector API, rows restarted in place).
    Every operation is row-wise, so a row's episode is the same whichever rows are
    stepped beside it.
    """

    def __init__(self, envs: Sequence[EnvId]) -> None:
        self.contact_flags = np.zeros((len(envs), 3))
        self.set_courses(envs)
        self.worlds = world_arrays(
            [WalkerWorld(self.courses[c], self.contact_flags[row]) for row, c in enumerate(self.course_index)]
        )
        self._selected = np.arange(len(envs))

    def set_courses(self, envs: Sequence[EnvId]) -> None:
        """Which course each row is on (its world is built by ``__init__`` or ``restart``)."""
        unique = list(dict.fromkeys(envs))
        built = [course_and_windows(encoding, seed) for encoding, seed in unique]
        self.courses = [course for course, _ in built]
        self.lidar = Lidar([windows for _, windows in built])
        self.course_index = np.array([unique.index(env) for env in envs], dtype=np.int64)

    def restart(self, rows: np.ndarray) -> None:
        """New worlds for these rows: their next ``advance`` is a new episode's first step."""
        self.contact_flags[rows] = 0.0
        new = [WalkerWorld(self.courses[self.course_index[row]], self.contact_flags[row]) for row in rows]
        self.worlds.replace(rows, new)

    def advance(self, rows: np.ndarray, actions: np.ndarray) -> Advance:
        """Drive and step these rows' walkers (actions (n, 4), float64) once, observe them."""
        if rows is not self._selected:
            self.worlds.select(rows)
            self._selected = rows
        commands = np.empty((len(actions), 8))
        speeds, torques = commands[:, :4], commands[:, 4:]
        np.sign(actions, out=speeds)
        speeds *= _SPEEDS
        speeds += 0.0  # no motor speed of -0.0: gymnasium's is 0.0 for a zero action
        magnitudes = np.minimum(np.abs(actions), 1.0)
        np.multiply(MOTORS_TORQUE, magnitudes, out=torques)
        box2d = self.worlds.step(commands)
        flags = self.contact_flags[rows]
        state = np.empty((len(box2d), 14))
        state[:, _STATE_COLUMNS] = box2d[:, _BOX2D_COLUMNS]
        state[:, _CONTACTS] = flags[:, LEG_FLAGS]
        state *= _FACTORS
        state[:, _KNEES] += 1.0
        state /= _DIVISORS
        x, y = box2d[:, HULL_X].astype(np.float64), box2d[:, HULL_Y].astype(np.float64)
        observations = np.empty((len(box2d), 24), dtype=np.float32)
        observations[:, :14] = state
        observations[:, 14:] = self.lidar.cast(self.course_index[rows], x, y)
        return Advance(observations, x, state[:, _OBSERVED_HULL_ANGLE], magnitudes, flags)


@dataclass
class Outcome:
    """One step's rewards, and which episodes it ended and how."""

    reward: np.ndarray
    shaping: np.ndarray  # the next step's baseline
    fallen: np.ndarray
    at_end: np.ndarray


def outcome(step: Advance, prev_shaping: np.ndarray) -> Outcome:
    """The rewards of a step from the episodes' previous shaping (``episode``'s, as arrays)."""
    now = shaping(step.x, step.hull_angle)
    magnitudes = step.magnitudes
    effort = magnitudes[:, 0] + magnitudes[:, 1] + magnitudes[:, 2] + magnitudes[:, 3]
    reward = now - prev_shaping - TORQUE_COST * effort
    fallen = (step.flags[:, HULL_FLAG] > 0) | (step.x < 0)
    reward[fallen] = FALL_REWARD
    return Outcome(reward, now, fallen, step.x > FINISH_X)
