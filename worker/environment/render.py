"""Draws a course and its walker to RGB frames with no display (pygame surfaces).

The view is gymnasium's: 600x400 pixels, 30 pixels per metre, following the hull.
"""

from __future__ import annotations

import os

import numpy as np

from worker.physics.course import FINISH_X, SCALE, TERRAIN_STEP, Course
from worker.physics.walker_world import VIEWPORT_H, VIEWPORT_W, WalkerWorld

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402  (the prompt must be hidden before the import)

SKY = (215, 215, 255)
GROUND = (102, 153, 76)
GRASS_EDGE = (76, 204, 76)
OBSTACLE = (255, 255, 255)
OBSTACLE_EDGE = (153, 153, 153)
HULL = (127, 51, 229)
LEGS = ((178, 101, 152), (128, 51, 102))
LIDAR = (255, 0, 0)
FLAG = (230, 51, 0)
_BOTTOM = -20.0  # metres: ground polygons reach below any view


class CourseRenderer:
    """Renders frames of one course; the static geometry is converted once."""

    def __init__(self, course: Course) -> None:
        self.course = course
        self.ground = [
            [(x0, y0), (x1, y1), (x1, _BOTTOM), (x0, _BOTTOM)]
            for (x0, y0), (x1, y1) in zip(course.ground[:-1], course.ground[1:])
        ]
        self.obstacles = [shape.vertices for shape in course.shapes if shape.kind != "ground"]
        self.surface = pygame.Surface((VIEWPORT_W, VIEWPORT_H))

    def frame(self, world: WalkerWorld, lidar: np.ndarray | None = None) -> np.ndarray:
        """An RGB frame (400, 600, 3) of the walker on its course."""
        scroll = world.hull.position.x - VIEWPORT_W / SCALE / 5

        def screen(points):
            return [((x - scroll) * SCALE, VIEWPORT_H - y * SCALE) for x, y in points]

        surface = self.surface
        surface.fill(SKY)
        left, right = scroll - 1.0, scroll + VIEWPORT_W / SCALE + 1.0
        for poly in self.ground:
            if poly[1][0] >= left and poly[0][0] <= right:
                pygame.draw.polygon(surface, GROUND, screen(poly))
                pygame.draw.line(surface, GRASS_EDGE, *screen(poly[:2]), 2)
        for poly in self.obstacles:
            if max(x for x, _ in poly) >= left and min(x for x, _ in poly) <= right:
                pygame.draw.polygon(surface, OBSTACLE, screen(poly))
                pygame.draw.polygon(surface, OBSTACLE_EDGE, screen(poly), 1)
        self._draw_flag(surface, screen)
        if lidar is not None:
            self._draw_lidar(surface, screen, world, lidar)
        self._draw_walker(surface, screen, world)
        return np.array(pygame.surfarray.pixels3d(surface)).transpose(1, 0, 2).copy()

    def _draw_flag(self, surface, screen) -> None:
        x = FINISH_X
        y = self.course.ground[min(round(x / TERRAIN_STEP), len(self.course.ground) - 1)][1]
        pygame.draw.line(surface, (0, 0, 0), *screen([(x, y), (x, y + 50 / SCALE)]), 2)
        pygame.draw.polygon(surface, FLAG, screen([(x, y + 50 / SCALE), (x, y + 40 / SCALE),
                                                   (x + 25 / SCALE, y + 45 / SCALE)]))

    def _draw_lidar(self, surface, screen, world: WalkerWorld, lidar: np.ndarray) -> None:
        from worker.physics.lidar import RAY_DX, RAY_DY

        x, y = world.hull.position.x, world.hull.position.y
        for dx, dy, fraction in zip(RAY_DX, RAY_DY, lidar):
            pygame.draw.line(surface, LIDAR, *screen([(x, y), (x + fraction * dx, y + fraction * dy)]), 1)

    def _draw_walker(self, surface, screen, world: WalkerWorld) -> None:
        bodies = [(leg, LEGS[i % 2]) for i, leg in enumerate(world.legs)] + [(world.hull, HULL)]
        for body, color in bodies:
            for fixture in body.fixtures:
                points = screen([tuple(body.transform * v) for v in fixture.shape.vertices])
                pygame.draw.polygon(surface, color, points)
                pygame.draw.polygon(surface, (0, 0, 0), points, 1)
