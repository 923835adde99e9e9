"""The gymnasium environment ``poet/ObstacleCourse-v0``.

An environment's identity is (encoding, seed): every reset rebuilds the same course
in a fresh Box2D world and applies the same initial push, so every episode of a
deterministic controller is the same episode.  ``reset(seed=N)`` switches the
environment to seed N for this and later resets.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from protocol.encoding import DEFAULT_MAX_STEPS, EnvEncoding
from worker.environment.episode import Episode
from worker.physics.course import Course, TerrainShape, build_course
from worker.physics.lidar import CourseWindows, Lidar
from worker.physics.walker_world import FPS

_OBS_HIGH = np.array(
    [math.pi, 5.0, 5.0, 5.0, math.pi, 5.0, math.pi, 5.0, 5.0, math.pi, 5.0, math.pi, 5.0, 5.0] + [1.0] * 10,
    dtype=np.float32,
)
_OBS_LOW = -_OBS_HIGH
_OBS_LOW[[8, 13]] = 0.0
_OBS_LOW[14:] = -1.0
_ZERO_ACTION = (0.0, 0.0, 0.0, 0.0)


def observation_space() -> spaces.Box:
    """Gymnasium's BipedalWalker observations: hull and joints (14), then 10 lidar fractions."""
    return spaces.Box(_OBS_LOW, _OBS_HIGH, dtype=np.float32)


def action_space() -> spaces.Box:
    """The four motors' speed and torque, each in [-1, 1]."""
    return spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)


@lru_cache(maxsize=64)
def course_and_windows(encoding: EnvEncoding, seed: int) -> tuple[Course, CourseWindows]:
    """The course of (encoding, seed) with its lidar windows, built once per process."""
    course = build_course(encoding, seed)
    return course, CourseWindows(course)


def check_seed(seed: Any) -> int:
    """An environment seed: a non-negative integer below 2**63."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise ValueError(f"seed: expected an integer in [0, 2**63), got {seed!r}")
    return int(seed)


def check_max_steps(max_steps: Any) -> int:
    """An episode step limit: a positive integer."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive integer, got {max_steps!r}")
    return int(max_steps)


def first_observation(episode: Episode, lidar: Lidar, course_index: int = 0) -> np.ndarray:
    """Start an episode as gymnasium does (one zero-action step) and observe."""
    x, y, state = episode.start(_ZERO_ACTION)
    fractions = lidar.cast(np.array([course_index]), np.array([x]), np.array([y]))[0]
    return np.array(state + fractions.tolist(), dtype=np.float32)


class ObstacleCourseEnv(gym.Env):
    """A POET obstacle course for gymnasium's bipedal walker."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        encoding: EnvEncoding | dict | None = None,
        seed: int = 0,
        max_steps: int = DEFAULT_MAX_STEPS,
        render_mode: str | None = None,
    ) -> None:
        self.encoding = EnvEncoding.from_dict({} if encoding is None else encoding)
        self.course_seed = check_seed(seed)
        max_steps = check_max_steps(max_steps)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: only 'rgb_array' is supported, got {render_mode!r}")
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.action_space = action_space()
        self.observation_space = observation_space()
        self.episode: Episode | None = None
        self._renderer = None
        self._load_course()

    def _load_course(self) -> None:
        self.course, windows = course_and_windows(self.encoding, self.course_seed)
        self._lidar = Lidar([windows])
        self._last_lidar = np.ones(10)

    @property
    def terrain_shapes(self) -> tuple[TerrainShape, ...]:
        """The course's static shapes in creation order, for rebuilding it elsewhere."""
        return self.course.shapes

    @property
    def initial_force(self) -> tuple[float, float]:
        """The force applied to the hull's center at reset (x, y), in Box2D units."""
        return (self.course.initial_force, 0.0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None and seed != self.course_seed:
            self.course_seed = check_seed(seed)
            self._load_course()
        self.episode = Episode(self.course)
        observation = first_observation(self.episode, self._lidar)
        self._last_lidar = observation[14:]
        return observation, self._info()

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("step() called before reset()")
        if self.episode.done or self.episode.steps >= self.max_steps:
            raise RuntimeError("step() called on a finished episode; call reset()")
        values = np.asarray(action, dtype=np.float64).reshape(-1)
        if values.shape != (4,) or not np.isfinite(values).all():
            raise ValueError(f"action: expected 4 finite numbers, got {action!r}")
        x, y, state, reward, terminated = self.episode.step(tuple(values.tolist()))
        fractions = self._lidar.cast_one(x, y)
        truncated = not terminated and self.episode.steps >= self.max_steps
        observation = np.array(state + fractions.tolist(), dtype=np.float32)
        self._last_lidar = observation[14:]  # drawn as observed, after reset and steps alike
        return observation, reward, terminated, truncated, self._info()

    def _info(self) -> dict[str, Any]:
        episode = self.episode
        return {
            "score": episode.score,
            "steps": episode.steps,
            "reached_end": episode.reached_end,
            "solved": episode.solved,
        }

    def render(self):
        if self.render_mode != "rgb_array" or self.episode is None:
            return None
        if self._renderer is None:
            from worker.environment.render import CourseRenderer

            self._renderer = CourseRenderer(self.course)
        return self._renderer.frame(self.episode.world, self._last_lidar)
