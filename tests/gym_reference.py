"""Gymnasium's own BipedalWalker, made to run a course built by this project.

The subclass keeps every line of gymnasium's reset and step (walker, motors, contact
detector, ray-cast lidar, reward) and replaces only what differs by design: the
terrain bodies come from ``terrain_shapes`` in their creation order, clouds are not
drawn, and the random initial push is the environment's ``initial_force``.
"""

from __future__ import annotations

from Box2D.b2 import edgeShape, fixtureDef, polygonShape
from gymnasium.envs.box2d import bipedal_walker as gym_bw


class _FixedPush:
    """Stands in for ``np_random`` in reset: returns the given push for ``uniform``."""

    def __init__(self, force_x: float) -> None:
        self.force_x = force_x

    def uniform(self, low: float, high: float) -> float:
        return self.force_x


class GymCourseWalker(gym_bw.BipedalWalker):
    """gymnasium's BipedalWalker on a given course geometry with a given push."""

    def __init__(self, terrain_shapes, initial_force) -> None:
        super().__init__()
        self.shapes = terrain_shapes
        self.force_x = initial_force[0]

    def _generate_terrain(self, hardcore: bool) -> None:
        self.terrain = []
        for shape in self.shapes:
            if shape.kind == "ground":
                fixture = fixtureDef(
                    shape=edgeShape(vertices=list(shape.vertices)), friction=gym_bw.FRICTION, categoryBits=1
                )
            else:
                polygon = polygonShape(vertices=list(shape.vertices))
                fixture = fixtureDef(shape=polygon, friction=gym_bw.FRICTION)
            self.terrain.append(self.world.CreateStaticBody(fixtures=fixture))
        self._np_random = _FixedPush(self.force_x)

    def _generate_clouds(self) -> None:
        self.cloud_poly = []
