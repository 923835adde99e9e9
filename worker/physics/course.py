"""Builds an obstacle course's static geometry from an (encoding, seed) pair.

The course keeps the structure of gymnasium's BipedalWalker terrain (paper §4.1):
200 ground points one terrain step (14/30 m) apart, a flat start pad, then grass runs
of 5-9 steps alternating with obstacles whose type is drawn uniformly from the types
the encoding makes present.  Sizes are in terrain steps, drawn uniformly from the
gene's interval for every instance:

* stump: one step wide, ``U(stump_height)`` steps high, standing on the ground;
* gap: a pit 4 steps deep whose walls are ``U(gap_width)`` steps apart;
* stairs: ``step_number`` steps, each 4 terrain steps deep and ``U(step_height)``
  steps high, going up or down with equal chance.

Roughness ``r`` scales every height change of the grass (``y += r * velocity``), so
0 is flat and 1 is gymnasium's ordinary course.  The ground polyline runs beneath
every obstacle, hidden inside its polygons, so the surface the walker meets is the
obstacle's.  Everything is drawn from ``StableRandom(seed)``, so every host builds
the same course, and the initial push on the hull is the stream's last draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.encoding import EnvEncoding
from protocol.stable_random import StableRandom

SCALE = 30.0
TERRAIN_STEP = 14 / SCALE
TERRAIN_LENGTH = 200
TERRAIN_HEIGHT = 400 / SCALE / 4
TERRAIN_GRASS = 10
TERRAIN_STARTPAD = 20
FINISH_X = (TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP
INITIAL_RANDOM = 5.0
PIT_DEPTH = 4
STAIR_DEPTH = 4
# A stump lower than this (1 cm) is not built: Box2D would weld its vertices into
# an invalid polygon, and it is indistinguishable from the ground anyway.
MIN_STUMP_HEIGHT = 0.01

Point = tuple[float, float]


@dataclass(frozen=True)
class TerrainShape:
    """One static shape of the course: an edge (2 vertices) or a convex polygon."""

    kind: str  # "ground" (edge), "stump", "gap" (pit wall) or "stair"
    vertices: tuple[Point, ...]


@dataclass(frozen=True)
class Obstacle:
    """One obstacle instance: its type, its sampled size (terrain steps) and where it starts."""

    kind: str  # "stump_height", "gap_width" or "step_height"
    size: float
    x: float


@dataclass(frozen=True)
class Course:
    """Everything a world needs to build one course, in Box2D creation order."""

    shapes: tuple[TerrainShape, ...]
    obstacles: tuple[Obstacle, ...]
    ground: tuple[Point, ...]
    initial_force: float

    def __hash__(self) -> int:
        # Every world of a course looks its fixture definitions up by the course: hash
        # the hundreds of shapes once, not once per world.
        cached = self.__dict__.get("_hash")
        if cached is None:
            cached = hash((self.shapes, self.obstacles, self.ground, self.initial_force))
            object.__setattr__(self, "_hash", cached)
        return cached


def _box(x0: float, x1: float, y0: float, y1: float) -> tuple[Point, ...]:
    """A counter-clockwise rectangle."""
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


class _CourseBuilder:
    """Walks along the course appending ground heights and obstacle polygons."""

    def __init__(self, encoding: EnvEncoding, rng: StableRandom) -> None:
        self.encoding = encoding
        self.rng = rng
        self.heights: list[float] = []
        self.polygons: list[TerrainShape] = []
        self.obstacles: list[Obstacle] = []
        self.velocity = 0.0
        self.y = TERRAIN_HEIGHT

    @property
    def index(self) -> int:
        return len(self.heights)

    def grass(self, count: int) -> None:
        """Append up to ``count`` grass points (fewer at the course's end)."""
        for _ in range(min(count, TERRAIN_LENGTH - self.index)):
            self.velocity = 0.8 * self.velocity + 0.01 * _sign(TERRAIN_HEIGHT - self.y)
            if self.index > TERRAIN_STARTPAD:
                self.velocity += self.rng.uniform(-1.0, 1.0) / SCALE
            self.y += self.encoding.roughness * self.velocity
            self.heights.append(self.y)

    def obstacle(self, kind: str) -> None:
        """Place one obstacle of ``kind`` at the current point, if it fits before the finish."""
        low, high = getattr(self.encoding, kind)
        size = self.rng.uniform(low, high)
        x0 = self.index * TERRAIN_STEP
        if kind == "stump_height":
            span = self._stump(x0, size)
        elif kind == "gap_width":
            span = self._pit(x0, size)
        else:
            span = self._stairs(x0, size)
        self.obstacles.append(Obstacle(kind, size, x0))
        self.heights.extend(span)
        self.y = span[-1]

    def fits(self, kind: str) -> bool:
        """Whether the longest instance of ``kind`` ends before the finish line.

        One that would not is skipped (the authors' code places it): the episode ends at the
        finish, so the walker would never have to cross it whole.
        """
        if kind == "stump_height":
            longest = 2
        elif kind == "gap_width":
            longest = math.ceil(1.0 + self.encoding.gap_width[1]) + 2
        else:
            longest = self.encoding.step_number * STAIR_DEPTH + 1
        return self.index + longest <= TERRAIN_LENGTH - TERRAIN_GRASS

    def _stump(self, x0: float, size: float) -> list[float]:
        height = size * TERRAIN_STEP
        if height >= MIN_STUMP_HEIGHT:
            self.polygons.append(
                TerrainShape("stump", _box(x0, x0 + TERRAIN_STEP, self.y, self.y + height))
            )
        return [self.y, self.y]

    def _pit(self, x0: float, size: float) -> list[float]:
        top, bottom = self.y, self.y - PIT_DEPTH * TERRAIN_STEP
        right_wall = x0 + (1.0 + size) * TERRAIN_STEP
        low_points = math.ceil(1.0 + size)
        self.polygons.append(TerrainShape("gap", _box(x0, x0 + TERRAIN_STEP, bottom, top)))
        right_end = x0 + (low_points + 1) * TERRAIN_STEP
        self.polygons.append(TerrainShape("gap", _box(right_wall, right_end, bottom, top)))
        return [top] + [bottom] * low_points + [top]

    def _stairs(self, x0: float, size: float) -> list[float]:
        steps = self.encoding.step_number
        direction = 1.0 if self.rng.random() > 0.5 else -1.0
        rise = direction * size * TERRAIN_STEP
        start, end = self.y, self.y + steps * rise
        bottom = min(start, end) - TERRAIN_STEP
        first_top = start + rise if direction > 0 else start
        depth = STAIR_DEPTH * TERRAIN_STEP
        for s in range(steps):
            left = x0 + s * depth
            block = _box(left, left + depth, bottom, first_top + s * rise)
            self.polygons.append(TerrainShape("stair", block))
        hidden = start if direction > 0 else end
        return [start] + [hidden] * (steps * STAIR_DEPTH - 1) + [end]


def _sign(value: float) -> float:
    return (value > 0) - (value < 0)


def build_course(encoding: EnvEncoding, seed: int) -> Course:
    """The course of (encoding, seed): identical for identical inputs, on every host."""
    rng = StableRandom(seed)
    builder = _CourseBuilder(encoding, rng)
    builder.grass(TERRAIN_STARTPAD)
    types = encoding.obstacle_types
    while builder.index < TERRAIN_LENGTH:
        if types:
            kind = types[rng.integers(0, len(types))]
            if builder.fits(kind):
                builder.obstacle(kind)
        builder.grass(rng.integers(TERRAIN_GRASS // 2, TERRAIN_GRASS))
    ground = tuple((i * TERRAIN_STEP, y) for i, y in enumerate(builder.heights[:TERRAIN_LENGTH]))
    edges = tuple(TerrainShape("ground", (a, b)) for a, b in zip(ground[:-1], ground[1:]))
    force = rng.uniform(-INITIAL_RANDOM, INITIAL_RANDOM)
    return Course(tuple(builder.polygons) + edges, tuple(builder.obstacles), ground, force)
