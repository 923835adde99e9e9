"""The NumPy lidar against Box2D's own ray casts, from many points over every obstacle."""

from __future__ import annotations

import numpy as np
import pytest
from Box2D.b2 import rayCastCallback

from protocol.encoding import EnvEncoding
from worker.environment.env import course_and_windows
from worker.physics.lidar import LIDAR_RAYS, RAY_DX, RAY_DY, Lidar
from worker.physics.walker_world import TERRAIN_CATEGORY, WalkerWorld

COURSE = EnvEncoding.from_dict(
    {
        "roughness": 2.0,
        "stump_height": [0.5, 2.0],
        "gap_width": [1.0, 4.0],
        "step_height": [0.5, 1.5],
        "step_number": 3,
    }
)


class _Nearest(rayCastCallback):
    """Gymnasium's lidar callback: the nearest terrain fixture along the ray."""

    def __init__(self) -> None:
        rayCastCallback.__init__(self)
        self.fraction = 1.0

    def ReportFixture(self, fixture, point, normal, fraction):  # noqa: N802 (Box2D's name)
        if (fixture.filterData.categoryBits & TERRAIN_CATEGORY) == 0:
            return -1
        self.fraction = fraction
        return fraction


def _box2d_fractions(world: WalkerWorld, x: float, y: float) -> list[float]:
    fractions = []
    for ray in range(LIDAR_RAYS):
        callback = _Nearest()
        world.world.RayCast(callback, (x, y), (x + RAY_DX[ray], y + RAY_DY[ray]))
        fractions.append(callback.fraction)
    return fractions


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numpy_lidar_matches_box2d_ray_casts(seed: int) -> None:
    course, windows = course_and_windows(COURSE, seed)
    world = WalkerWorld(course)
    lidar = Lidar([windows])
    rng = np.random.default_rng(seed)
    ground = np.array(course.ground)
    xs = rng.uniform(0.0, ground[-1, 0] + 2.0, size=300).astype(np.float32).astype(np.float64)
    heights = np.interp(xs, ground[:, 0], ground[:, 1])
    ys = (heights + rng.uniform(0.3, 4.0, size=300)).astype(np.float32).astype(np.float64)
    hits = 0
    for x, y in zip(xs, ys):
        expected = _box2d_fractions(world, x, y)
        np.testing.assert_allclose(lidar.cast_one(x, y), expected, atol=1e-5, err_msg=f"at ({x}, {y})")
        hits += sum(f < 1.0 for f in expected)
    batch = lidar.cast(np.zeros(len(xs), dtype=np.int64), xs, ys)
    np.testing.assert_array_equal(batch, np.stack([lidar.cast_one(x, y) for x, y in zip(xs, ys)]))
    assert hits > 1000  # the points see terrain, not only sky
