"""Course generation: seeds, obstacle presence and sizes (one course is pinned in test_golden.py)."""

from __future__ import annotations

import pytest

from protocol.encoding import EnvEncoding
from worker.physics.course import (
    FINISH_X,
    MIN_STUMP_HEIGHT,
    PIT_DEPTH,
    TERRAIN_HEIGHT,
    TERRAIN_LENGTH,
    TERRAIN_STEP,
    build_course,
)

ALL = EnvEncoding.from_dict(
    {
        "roughness": 1.0,
        "stump_height": [0.5, 1.5],
        "gap_width": [1.0, 3.0],
        "step_height": [0.2, 0.6],
        "step_number": 3,
    }
)


def test_different_seeds_different_courses() -> None:
    courses = {build_course(ALL, seed).shapes for seed in range(5)}
    assert len(courses) == 5
    forces = {build_course(ALL, seed).initial_force for seed in range(5)}
    assert len(forces) == 5 and all(-5.0 <= f <= 5.0 for f in forces)


def test_flat_encoding_is_flat() -> None:
    course = build_course(EnvEncoding(), 3)
    assert len(course.ground) == TERRAIN_LENGTH
    assert all(y == TERRAIN_HEIGHT for _, y in course.ground)
    assert course.obstacles == ()
    assert {shape.kind for shape in course.shapes} == {"ground"}


def test_roughness_alone_makes_hills_and_no_obstacles() -> None:
    course = build_course(EnvEncoding(roughness=1.0), 3)
    heights = [y for _, y in course.ground]
    assert max(heights) - min(heights) > 0.1
    assert {shape.kind for shape in course.shapes} == {"ground"}


@pytest.mark.parametrize(
    ("gene", "kind"), [("stump_height", "stump"), ("gap_width", "gap"), ("step_height", "stair")]
)
def test_each_type_appears_alone_and_within_its_interval(gene: str, kind: str) -> None:
    data = {gene: [0.5, 1.5]}
    if gene == "step_height":
        data["step_number"] = 2
    encoding = EnvEncoding.from_dict(data)
    for seed in range(5):
        course = build_course(encoding, seed)
        assert len(course.obstacles) >= 3
        assert {o.kind for o in course.obstacles} == {gene}
        assert {s.kind for s in course.shapes} == {kind, "ground"}
        assert all(0.5 <= o.size <= 1.5 for o in course.obstacles)
        assert all(o.x < FINISH_X for o in course.obstacles)


def test_all_types_appear_with_sizes_inside_their_intervals() -> None:
    kinds = set()
    for seed in range(5):
        course = build_course(ALL, seed)
        for obstacle in course.obstacles:
            low, high = getattr(ALL, obstacle.kind)
            assert low <= obstacle.size <= high
            kinds.add(obstacle.kind)
    assert kinds == {"stump_height", "gap_width", "step_height"}


def _boxes(course, kind):
    for shape in course.shapes:
        if shape.kind == kind:
            xs = [x for x, _ in shape.vertices]
            ys = [y for _, y in shape.vertices]
            yield min(xs), max(xs), min(ys), max(ys)


def test_geometry_matches_sampled_sizes() -> None:
    stumps = EnvEncoding.from_dict({"stump_height": [1.0, 2.0]})
    course = build_course(stumps, 2)
    heights = sorted((y1 - y0) / TERRAIN_STEP for _, _, y0, y1 in _boxes(course, "stump"))
    assert heights == pytest.approx(sorted(o.size for o in course.obstacles))
    gaps = EnvEncoding.from_dict({"gap_width": [1.0, 3.0]})
    course = build_course(gaps, 2)
    walls = list(_boxes(course, "gap"))
    widths = [(right[0] - left[1]) / TERRAIN_STEP for left, right in zip(walls[0::2], walls[1::2])]
    assert widths == pytest.approx([o.size for o in course.obstacles])
    assert all(y1 - y0 == pytest.approx(PIT_DEPTH * TERRAIN_STEP) for _, _, y0, y1 in walls)


def test_stairs_rise_by_their_step_height() -> None:
    encoding = EnvEncoding.from_dict({"step_height": [0.5, 1.0], "step_number": 3})
    course = build_course(encoding, 4)
    tops = [y1 for _, _, _, y1 in _boxes(course, "stair")]
    assert len(tops) == 3 * len(course.obstacles)
    for i, obstacle in enumerate(course.obstacles):
        rises = [b - a for a, b in zip(tops[3 * i : 3 * i + 3], tops[3 * i + 1 : 3 * i + 3])]
        assert [abs(r) / TERRAIN_STEP for r in rises] == pytest.approx([obstacle.size] * 2)


def test_tiny_stumps_are_not_built() -> None:
    encoding = EnvEncoding.from_dict({"stump_height": [0.0, 0.01]})
    course = build_course(encoding, 0)
    assert course.obstacles
    assert not list(_boxes(course, "stump"))
    assert 0.01 * TERRAIN_STEP < MIN_STUMP_HEIGHT
