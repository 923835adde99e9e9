"""``poet/ObstacleCourse-v0`` as a gymnasium ``VectorEnv``: K courses stepped in lockstep.

    envs = gymnasium.make_vec("poet/ObstacleCourse-v0", num_envs=K,
                              vectorization_mode="vector_entry_point", encoding=..., seed=...)

``SyncVectorEnv`` steps K environments one after the other, each with its own Python
calls per step.  This one steps them as the worker's lockstep does
(``worker.environment.walker_rows.WalkerRows``): one batched motor write, state read and lidar cast
for all K walkers, each still in its own Box2D world.  Every row computes exactly the
single environment's episode (the same operations in the same order), so the results
equal ``SyncVectorEnv``'s of the same environments bit for bit, observations, rewards,
ends and infos alike, in each of gymnasium 1.x's autoreset modes
(``tests/test_vector_env.py``).

``encoding`` and ``seed`` are one value for every row or a sequence of K, one per
row.  ``reset(seed=s)`` follows gymnasium's vector convention: an int gives row i
the seed s + i, a list one seed per row, None keeps each row's course; a row's seed
is its course's identity, as for the single environment.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from protocol.encoding import DEFAULT_MAX_STEPS, SOLVED_SCORE, EnvEncoding
from worker.environment.env import (
    action_space,
    check_max_steps,
    check_seed,
    observation_space,
)
from worker.environment.episode import shaping
from worker.environment.walker_rows import EnvId, WalkerRows, outcome
from worker.physics.walker_world import FPS

_INFO_TYPES = {"score": np.float64, "steps": np.int64, "reached_end": np.bool_, "solved": np.bool_}


def _per_row(name: str, value: Any, count: int) -> list[Any]:
    """``value`` for each of ``count`` rows: a list or tuple of ``count``, or one value for all."""
    if isinstance(value, (list, tuple)):
        if len(value) != count:
            raise ValueError(f"{name}: expected one value or {count} (num_envs), got {len(value)}")
        return list(value)
    return [value] * count


def _autoreset_mode(mode: Any) -> AutoresetMode:
    try:
        return mode if isinstance(mode, AutoresetMode) else AutoresetMode(mode)
    except ValueError:
        known = ", ".join(m.value for m in AutoresetMode)
        raise ValueError(f"autoreset_mode: expected one of {known}, got {mode!r}") from None


class ObstacleCourseVectorEnv(VectorEnv):
    """K obstacle courses, one walker each, stepped together (see the module docstring)."""

    def __init__(
        self,
        num_envs: int,
        encoding: EnvEncoding | dict | None | Sequence[EnvEncoding | dict | None] = None,
        seed: int | Sequence[int] = 0,
        max_steps: int = DEFAULT_MAX_STEPS,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected a positive integer, got {num_envs!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: only 'rgb_array' is supported, got {render_mode!r}")
        self.num_envs = num_envs
        self.encodings = [
            EnvEncoding.from_dict({} if e is None else e) for e in _per_row("encoding", encoding, num_envs)
        ]
        self.course_seeds = [check_seed(s) for s in _per_row("seed", seed, num_envs)]
        self.max_steps = check_max_steps(max_steps)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.render_mode = render_mode
        self.metadata = {
            "render_modes": ["rgb_array"],
            "render_fps": FPS,
            "autoreset_mode": self.autoreset_mode,
        }
        self.single_observation_space = observation_space()
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rows: WalkerRows | None = None
        self._renderers: dict[int, Any] = {}
        self._all = np.arange(num_envs)
        self._observations = np.zeros((num_envs, 24), dtype=np.float32)
        self._prev_shaping = np.zeros(num_envs)
        self._score = np.zeros(num_envs)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._reached_end = np.zeros(num_envs, dtype=bool)
        self._ended = np.zeros(num_envs, dtype=bool)  # rows whose episode ended at the last step

    @property
    def envs(self) -> list[EnvId]:
        """Each row's environment: (encoding, seed)."""
        return list(zip(self.encodings, self.course_seeds))

    # ------------------------------------------------------------ reset

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start new episodes in every row, or in the rows of ``options["reset_mask"]``."""
        rows = self._reset_rows(options)
        seeds = self._reset_seeds(seed)
        changed = False
        for row in rows.tolist():
            if seeds[row] is not None and seeds[row] != self.course_seeds[row]:
                self.course_seeds[row], changed = seeds[row], True
        if self._rows is None:
            self._rows = WalkerRows(self.envs)
        elif changed:
            self._rows.set_courses(self.envs)
        self._start(rows)
        return self._observations.copy(), self._infos(rows)

    def _reset_rows(self, options: dict[str, Any] | None) -> np.ndarray:
        """The rows to reset: all, or those of a ``reset_mask`` (a bool array of num_envs)."""
        mask = (options or {}).get("reset_mask")
        if mask is None:
            return self._all
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
            raise ValueError(f"options['reset_mask']: expected a bool array of shape ({self.num_envs},)")
        if not mask.any():
            raise ValueError("options['reset_mask']: no row is True")
        if self._rows is None:
            raise RuntimeError("reset with a reset_mask before the first reset()")
        return np.flatnonzero(mask)

    def _reset_seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, np.ndarray):
            seed = seed.tolist()
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            return [check_seed(seed + i) for i in range(self.num_envs)]
        seeds = _per_row("seed", list(seed) if isinstance(seed, Sequence) else seed, self.num_envs)
        return [None if s is None else check_seed(s) for s in seeds]

    def _start(self, rows: np.ndarray) -> None:
        """Gymnasium's reset step in these rows: new worlds, a zero action, a reward baseline."""
        self._rows.restart(rows)
        first = self._rows.advance(rows, np.zeros((len(rows), 4)))
        self._observations[rows] = first.observations
        self._prev_shaping[rows] = shaping(first.x, first.hull_angle)
        self._score[rows] = 0.0
        self._steps[rows] = 0
        self._reached_end[rows] = False
        self._ended[rows] = False

    # ------------------------------------------------------------ step

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One step of every row, with gymnasium's autoreset (``metadata["autoreset_mode"]``)."""
        if self._rows is None:
            raise RuntimeError("step() called before reset()")
        values = np.array(actions, dtype=np.float64)
        restarting = self._ended.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else None
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            raise RuntimeError(
                f"step() on finished episodes (rows {np.flatnonzero(self._ended).tolist()}); with autoreset "
                "disabled, reset them first with reset(options={'reset_mask': ...})"
            )
        acting = self._all if restarting is None else np.flatnonzero(~restarting)
        if values.shape != (self.num_envs, 4) or not np.isfinite(values[acting]).all():
            raise ValueError(f"actions: expected ({self.num_envs}, 4) finite numbers, got {actions!r}")
        if restarting is not None and restarting.any():
            self._rows.restart(np.flatnonzero(restarting))
            values[restarting] = 0.0
        rewards, terminated, truncated = self._advance(values, restarting)
        infos = self._infos(self._all)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and self._ended.any():
            ended = np.flatnonzero(self._ended)
            infos.update(self._finals(ended, infos))
            self._start(ended)
            infos.update(self._infos(self._all))
        return self._observations.copy(), rewards, terminated, truncated, infos

    def _advance(
        self, actions: np.ndarray, restarting: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step every row; rows in ``restarting`` take their reset step instead (NEXT_STEP)."""
        step = self._rows.advance(self._all, actions)
        result = outcome(step, self._prev_shaping)
        self._observations[:] = step.observations
        self._prev_shaping = result.shaping
        self._score += result.reward
        self._steps += 1
        self._reached_end |= result.at_end
        terminated = result.fallen | result.at_end
        truncated = ~terminated & (self._steps >= self.max_steps)
        rewards = result.reward
        if restarting is not None and restarting.any():
            rewards[restarting] = 0.0
            terminated[restarting] = truncated[restarting] = False
            self._score[restarting] = 0.0
            self._steps[restarting] = 0
            self._reached_end[restarting] = False
        self._ended = terminated | truncated
        return rewards, terminated, truncated

    # ------------------------------------------------------------ infos

    def _info_values(self) -> dict[str, np.ndarray]:
        """The single environment's info (score so far, steps, reached_end, solved) of every row."""
        return {
            "score": self._score.copy(),
            "steps": self._steps.copy(),
            "reached_end": self._reached_end.copy(),
            "solved": self._reached_end & (self._score >= SOLVED_SCORE),
        }

    def _infos(self, rows: np.ndarray) -> dict[str, Any]:
        """Infos as ``VectorEnv`` batches them: each key with its ``_key`` mask of the rows that have it."""
        values = self._info_values()
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[rows] = True
        infos: dict[str, Any] = {}
        for key, dtype in _INFO_TYPES.items():
            array = np.zeros(self.num_envs, dtype=dtype)
            array[rows] = values[key][rows]
            infos[key], infos[f"_{key}"] = array, mask.copy()
        return infos

    def _finals(self, ended: np.ndarray, infos: dict[str, Any]) -> dict[str, Any]:
        """SAME_STEP's ``final_obs`` and ``final_info`` of the rows that ended (before their reset)."""
        final_obs = np.full(self.num_envs, None, dtype=object)
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[ended] = True
        final_info: dict[str, Any] = {}
        for row in ended.tolist():
            final_obs[row] = self._observations[row].copy()
        for key, dtype in _INFO_TYPES.items():
            array = np.zeros(self.num_envs, dtype=dtype)
            array[ended] = infos[key][ended]
            final_info[key], final_info[f"_{key}"] = array, mask.copy()
        return {
            "final_obs": final_obs,
            "_final_obs": mask.copy(),
            "final_info": final_info,
            "_final_info": mask,
        }

    # ------------------------------------------------------------ render

    def render(self) -> tuple[np.ndarray, ...] | None:
        """Each row's frame (400, 600, 3), as the single environment draws it (render_mode "rgb_array")."""
        if self.render_mode != "rgb_array" or self._rows is None:
            return None
        from worker.environment.render import CourseRenderer

        frames = []
        for row, world in enumerate(self._rows.worlds.worlds):
            course = self._rows.courses[self._rows.course_index[row]]
            renderer = self._renderers.get(row)
            if renderer is None or renderer.course is not course:
                renderer = self._renderers[row] = CourseRenderer(course)
            frames.append(renderer.frame(world, self._observations[row, 14:]))
        return tuple(frames)
