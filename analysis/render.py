"""``poet render``: an agent walking its course, as an animated GIF, with no display.

Frames come from the environment's own ``render()`` (pygame surfaces, gymnasium's
600x400 view), so the video shows exactly the episode the run scores: the same
course, the same deterministic controller, the same step limit.  Only GIF is
written: no maintained MP4 encoder is among the project's dependencies, and GIF
needs nothing beyond Pillow.  Every ``every``-th step becomes a frame (plus the
first and the last), so a 2000-step episode stays a few hundred frames; the default
frame rate plays it in real time.  Consecutive identical frames are merged by the
GIF writer into one longer frame.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
from PIL import Image

import worker  # noqa: F401  (registers poet/ObstacleCourse-v0)
from analysis.run import Agent, check_output, write_atomically
from worker.policy import BatchedPolicy
from worker.walker_world import FPS


@dataclass
class Walk:
    """One rendered episode: its frames as they are produced, then its outcome."""

    agent: Agent
    max_steps: int
    every: int
    score: float = 0.0
    steps: int = 0
    reached_end: bool = False

    def frames(self) -> Iterator[np.ndarray]:
        """RGB frames of the episode: after reset, every ``every`` steps, and the last."""
        env = gymnasium.make(
            worker.ENV_ID,
            encoding=self.agent.encoding,
            seed=self.agent.seed,
            max_steps=self.max_steps,
            render_mode="rgb_array",
        )
        try:
            yield from self._episode(env)
        finally:
            env.close()

    def _episode(self, env: gymnasium.Env) -> Iterator[np.ndarray]:
        policy = BatchedPolicy(self.agent.theta)
        observation, _ = env.reset()
        yield env.render()
        done = False
        while not done:
            observation, reward, terminated, truncated, info = env.step(policy.act(observation[None])[0])
            self.score += reward
            self.steps += 1
            done = terminated or truncated
            if done or self.steps % self.every == 0:
                yield env.render()
        self.reached_end = info["reached_end"]


def expected_frames(steps: int, every: int) -> int:
    """How many frames ``Walk.frames`` yields for an episode of ``steps`` steps."""
    return 1 + steps // every + (1 if steps % every else 0)


def write_gif(walk: Walk, out: Path, fps: float) -> None:
    """Encode ``walk``'s frames into the GIF ``out`` as they are produced (no RGB frames are kept)."""
    images = (Image.fromarray(frame) for frame in walk.frames())
    duration = round(1000.0 / fps)

    def write(path: Path) -> None:
        first = next(images)
        first.save(path, format="GIF", save_all=True, append_images=images, duration=duration, loop=0)

    write_atomically(out, write)


VIDEO_SUFFIXES = (".gif",)


def render(
    agent: Agent, out: Path, every: int, max_steps: int | None = None, fps: float | None = None
) -> Walk:
    """Render ``agent`` on its course to the GIF ``out``; the episode's outcome is returned."""
    check_output(out, VIDEO_SUFFIXES, "a video")
    walk = Walk(agent, max_steps or agent.max_steps, every)
    write_gif(walk, out, fps or FPS / every)
    return walk
