"""One walker's episode on one course: physics step, observation and reward.

The gymnasium environment's episode; ``worker.environment.walker_rows`` computes the same episodes
for many walkers at once, as arrays, from the same shaping and constants (tests
compare the two bit for bit).  The reward is the paper's: 130 * dx (in 1/SCALE
units) - 5 * d|hull angle| - 0.00035 * applied torque, -100 on a fall (the hull
touches the ground or the walker leaves the course backwards), and the episode ends
at the far end of the course.
"""

from __future__ import annotations

from protocol.encoding import SOLVED_SCORE
from worker.physics.course import FINISH_X, SCALE, Course
from worker.physics.walker_world import MOTORS_TORQUE, Action, WalkerWorld

FALL_REWARD = -100.0
TORQUE_COST = 0.00035 * MOTORS_TORQUE


def shaping(x: float, hull_angle: float) -> float:
    """Progress minus hull tilt; the reward is its change (gymnasium's shaping).

    For floats or float64 arrays alike (the K-walker rows and the lockstep pass arrays).
    """
    return 130.0 * x / SCALE - 5.0 * abs(hull_angle)


class Episode:
    """The running state of one episode; ``reset`` rebuilds the same course and push."""

    def __init__(self, course: Course) -> None:
        self.course = course
        self.world = WalkerWorld(course)
        self.prev_shaping = 0.0
        self.steps = 0
        self.score = 0.0
        self.reached_end = False
        self.done = False

    def start(self, action: Action) -> tuple[float, float, list[float]]:
        """Gymnasium's reset step: advance once and take the reward baseline, scoring nothing.

        Returns hull x, y and the 14 body observations.
        """
        _, x, y, state = self.world.step(action)
        self.prev_shaping = shaping(x, state[0])
        return x, y, state

    def step(self, action: Action) -> tuple[float, float, list[float], float, bool]:
        """One step: hull x, y, the 14 body observations, the reward, whether it ended."""
        effort, x, y, state = self.world.step(action)
        now = shaping(x, state[0])
        reward = now - self.prev_shaping - TORQUE_COST * effort
        self.prev_shaping = now
        terminated = False
        if self.world.fallen or x < 0:
            reward = FALL_REWARD
            terminated = True
        if x > FINISH_X:
            terminated = True
            self.reached_end = True
        self.steps += 1
        self.score += reward
        self.done = terminated
        return x, y, state, reward, terminated

    @property
    def solved(self) -> bool:
        """The paper's success: reached the far end with a score of at least 230."""
        return self.reached_end and self.score >= SOLVED_SCORE
