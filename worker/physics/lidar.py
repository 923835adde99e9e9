"""The walker's 10 lidar rays, computed from the course's static geometry in NumPy.

Gymnasium casts each ray with ``world.RayCast`` and a Python callback per fixture,
which costs more than the physics step itself.  The lidar only ever hits static
terrain, whose geometry is known when the course is built, so the same answer (the
fraction of the ray's length to the nearest hit, 1.0 when nothing is hit) is computed
here as ray-segment intersections, vectorized over rays and over many walkers.

It follows Box2D's ray-cast semantics: edges are hit from either side; a polygon is
hit only where the ray enters it, so for each ray only the polygon sides facing it
are kept.  Candidate segments are pre-selected per terrain cell (the hull's x
position divided by the terrain step) and padded with a segment that is never hit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from worker.physics.course import SCALE, TERRAIN_STEP, Course

LIDAR_RANGE = 160 / SCALE
LIDAR_RAYS = 10
RAY_ANGLES = np.array([1.5 * i / 10.0 for i in range(LIDAR_RAYS)])
RAY_DX = np.array([math.sin(a) * LIDAR_RANGE for a in RAY_ANGLES])
RAY_DY = np.array([-math.cos(a) * LIDAR_RANGE for a in RAY_ANGLES])
_SLACK = 1e-6
def _segments(course: Course) -> tuple[np.ndarray, np.ndarray]:
    """Every ray-hittable segment as (x1, y1, x2, y2), and each one's outward normal.

    Edges get a zero normal (two-sided).  Polygon sides get their outward normal,
    whatever the winding of the vertices.
    """
    rows, normals = [], []
    for shape in course.shapes:
        vertices = shape.vertices
        if len(vertices) == 2:
            rows.append((*vertices[0], *vertices[1]))
            normals.append((0.0, 0.0))
            continue
        area2 = sum(
            x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(vertices, vertices[1:] + vertices[:1])
        )
        winding = 1.0 if area2 > 0 else -1.0
        for (x0, y0), (x1, y1) in zip(vertices, vertices[1:] + vertices[:1]):
            rows.append((x0, y0, x1, y1))
            normals.append((winding * (y1 - y0), -winding * (x1 - x0)))
    return np.array(rows, dtype=np.float64), np.array(normals, dtype=np.float64)


def _hit_coefficients(segments: np.ndarray, ray: int) -> np.ndarray:
    """Coefficients (6, n) that make ray-segment hits affine in the ray's origin.

    For a ray from p along d_ray and a segment v1 + s * r, the hit parameters are
    t = ((v1 - p) x r) / (d x r) and s = ((v1 - p) x d) / (d x r), both affine in p:
    value - 1/2 = a + b * px + c * py.  A hit is |t - 1/2| <= 1/2 and |s - 1/2| <= 1/2.
    The rows are a, b, c for t, then a, b, c for s.  A segment parallel to the ray gets
    a = NaN: never a hit.
    """
    x1, y1, x2, y2 = segments.T
    rx, ry = x2 - x1, y2 - y1
    dx, dy = RAY_DX[ray], RAY_DY[ray]
    den = dx * ry - dy * rx
    parallel = den == 0.0
    den = np.where(parallel, 1.0, den)
    a_t = (x1 * ry - y1 * rx) / den - 0.5
    a_s = (x1 * dy - y1 * dx) / den - 0.5
    coefficients = np.array([a_t, -ry / den, rx / den, a_s, -dy / den, dx / den])
    coefficients[[0, 3]] = np.where(parallel, np.nan, coefficients[[0, 3]])
    return coefficients


def _candidates(segments: np.ndarray, normals: np.ndarray, cells: int) -> np.ndarray:
    """Which segments each ray can hit from each cell, (cells, 10, n): a superset, never fewer."""
    min_x = np.minimum(segments[:, 0], segments[:, 2])
    max_x = np.maximum(segments[:, 0], segments[:, 2])
    two_sided = ~normals.any(axis=1)
    left = np.arange(cells)[:, None] * TERRAIN_STEP - _SLACK
    reaches_cell = max_x[None, :] >= left
    per_ray = []
    for ray in range(LIDAR_RAYS):
        right = left + TERRAIN_STEP + abs(RAY_DX[ray]) + 2 * _SLACK
        facing = two_sided | (normals[:, 0] * RAY_DX[ray] + normals[:, 1] * RAY_DY[ray] < 0)
        per_ray.append(reaches_cell & (min_x[None, :] <= right) & facing[None, :])
    return np.stack(per_ray, axis=1)


class CourseWindows:
    """For each terrain cell and ray, the hit coefficients of the segments it can hit.

    ``blocks[ray]`` has shape (cells, 6, width of that ray): rows a, b, c for t, then
    a, b, c for s (see ``_hit_coefficients``), each window padded with never-hit
    entries.  Rays that look far ahead see many more segments than the one that looks
    down, so each ray keeps its own width.  Built once per course.
    """

    def __init__(self, course: Course) -> None:
        segments, normals = _segments(course)
        self.cells = int(math.ceil(segments[:, [0, 2]].max() / TERRAIN_STEP)) + 1
        chosen = _candidates(segments, normals, self.cells)
        self.widths = np.maximum(chosen.sum(axis=-1).max(axis=0), 1)
        self.blocks = []
        for ray, width in enumerate(self.widths):
            # Each window's segment indices in increasing order, then the never-hit column n.
            order = np.argsort(~chosen[:, ray], axis=-1, kind="stable")[:, :width]
            picked = np.take_along_axis(chosen[:, ray], order, axis=-1)
            windows = np.where(picked, order, len(segments))
            coefficients = np.zeros((6, len(segments) + 1))
            coefficients[[0, 3], -1] = np.nan
            coefficients[:, :-1] = _hit_coefficients(segments, ray)
            self.blocks.append(np.ascontiguousarray(coefficients[:, windows].transpose(1, 0, 2)))

    def padded(self, cells: int, widths: np.ndarray) -> np.ndarray:
        """All rays' windows side by side, (cells, 6, sum(widths)), never-hit padded."""
        table = np.zeros((cells, 6, int(widths.sum())))
        table[:, [0, 3]] = np.nan
        start = 0
        for block, width in zip(self.blocks, widths):
            table[: self.cells, :, start : start + block.shape[2]] = block
            start += width
        return table


class Lidar:
    """Casts the 10 rays of K walkers at once, each walker on one of the given courses."""

    def __init__(self, windows: Sequence[CourseWindows]) -> None:
        self.cells = max(w.cells for w in windows)
        widths = np.max([w.widths for w in windows], axis=0)
        self.table = np.concatenate([w.padded(self.cells, widths) for w in windows])
        self.ray_starts = np.concatenate(([0], np.cumsum(widths)[:-1]))
        self.last_cell = np.array([w.cells - 1 for w in windows])

    def cast(self, course_index: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fractions (K, 10) for hulls at positions (x, y) on the given courses."""
        cells = np.minimum((np.maximum(x, 0.0) / TERRAIN_STEP).astype(np.int64), self.last_cell[course_index])
        coefficients = self.table[course_index * self.cells + cells].transpose(1, 0, 2)
        return _fractions(coefficients, x[:, None], y[:, None], self.ray_starts)

    def cast_one(self, x: float, y: float) -> np.ndarray:
        """Fractions (10,) for one hull on the first course: no gathering, scalar broadcasts."""
        cell = min(int(max(x, 0.0) / TERRAIN_STEP), int(self.last_cell[0]))
        return _fractions(self.table[cell], x, y, self.ray_starts)


def _fractions(
    coefficients: np.ndarray, x: np.ndarray | float, y: np.ndarray | float, ray_starts: np.ndarray
) -> np.ndarray:
    """The nearest hit along each ray (1.0 for none) from the windows' hit coefficients."""
    at, bt, ct, a_s, bs, cs = coefficients
    t = at + x * bt + y * ct
    s = a_s + x * bs + y * cs
    hit = np.maximum(np.abs(t), np.abs(s)) <= 0.5
    return np.minimum.reduceat(np.where(hit, t, 0.5), ray_starts, axis=-1) + 0.5
