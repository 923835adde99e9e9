"""``poet render``: agents walking their courses, as an animated GIF or an MP4, with no display.

Frames come from the environment's own ``render()`` (pygame surfaces, gymnasium's
600x400 view), so the video shows exactly the episode the run scores: the same
course, the same deterministic controller, the same step limit.  Every ``every``-th
step becomes a frame (plus the first and the last), so a 2000-step episode stays a
few hundred frames; the default frame rate plays it in real time.  ``analysis.video.encode``
encodes them (MP4 needs the ``video`` extra).

A grid puts several agents side by side (every active pair of a run): each tile is a
walk at half size, labelled with its environment; a walk that ended holds its last
frame until the longest one ends.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import gymnasium
import numpy as np
from PIL import Image, ImageDraw

import worker  # noqa: F401  (registers poet/ObstacleCourse-v0)
from analysis.video.encode import write_video
from coordinator.storage.reader import Agent
from worker.physics.walker_world import FPS, VIEWPORT_H, VIEWPORT_W
from worker.rollouts.policy import BatchedPolicy

TILE = (VIEWPORT_W // 2, VIEWPORT_H // 2)  # (width, height) of a grid's tile
LABEL = (0, 0, 0)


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


def frame_rate(every: int, fps: int | None) -> Fraction:
    """``fps``, or real time: the walker's 50 steps per second over a frame every ``every`` steps."""
    return Fraction(fps) if fps else Fraction(FPS, every)


def render(agent: Agent, out: Path, every: int, max_steps: int | None = None, fps: int | None = None) -> Walk:
    """Render ``agent`` on its course to ``out`` (.gif or .mp4); the episode's outcome is returned."""
    walk = Walk(agent, max_steps or agent.max_steps, every)
    write_video(walk.frames(), out, frame_rate(every, fps))
    return walk


def grid_shape(count: int) -> tuple[int, int]:
    """(rows, columns) of a grid for ``count`` tiles: as square as can be, wider than tall."""
    columns = math.ceil(math.sqrt(count))
    return math.ceil(count / columns), columns


def _tile(frame: np.ndarray, label: str) -> Image.Image:
    image = Image.fromarray(frame).resize(TILE, Image.Resampling.BOX)
    ImageDraw.Draw(image).text((6, 4), label, fill=LABEL)
    return image


def grid_frames(walks: Sequence[Walk]) -> Iterator[np.ndarray]:
    """Frames of every walk tiled in a grid, row by row; an ended walk holds its last frame."""
    rows, columns = grid_shape(len(walks))
    streams = [walk.frames() for walk in walks]
    labels = [
        walk.agent.describe() if walk.agent.env_id is None else f"env {walk.agent.env_id}" for walk in walks
    ]
    tiles: list[Image.Image | None] = [None] * len(walks)
    canvas = Image.new("RGB", (columns * TILE[0], rows * TILE[1]), (255, 255, 255))
    while True:
        advanced = False
        for i, stream in enumerate(streams):
            frame = next(stream, None)
            if frame is not None:
                tiles[i], advanced = _tile(frame, labels[i]), True
        if not advanced:
            return
        for i, tile in enumerate(tiles):
            canvas.paste(tile, ((i % columns) * TILE[0], (i // columns) * TILE[1]))
        yield np.asarray(canvas).copy()


def render_grid(
    agents: Sequence[Agent], out: Path, every: int, max_steps: int | None = None, fps: int | None = None
) -> list[Walk]:
    """Render ``agents`` side by side to ``out``; each walk's outcome is returned."""
    walks = [Walk(agent, max_steps or agent.max_steps, every) for agent in agents]
    write_video(grid_frames(walks), out, frame_rate(every, fps))
    return walks
