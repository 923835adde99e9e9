"""Golden values: numbers that define every run, pinned so that no change redefines them unnoticed.

Every host of a run must draw the same courses, initial parameters, noise table and offsets,
and a stored run resumes from its generator's state: these values are part of what a run *is*.
If a test here fails, the change redefines every run (and resuming any stored one).  Such a
change needs a new ``PROTOCOL_VERSION`` (``protocol/messages.py``: workers build courses and
the table, so old and new hosts must refuse each other), a new noise table format version
(``noise_table._FORMAT_VERSION``: cached tables of the old definition must not be reused),
or a new environment version (``poet/ObstacleCourse-v0``) for episodes, as noted at each value,
and a line in README saying that runs made before it cannot be resumed.

Each value was recorded once from the code, and where it can be is cross-checked against an
independent computation from its definition (``math``, ``decimal``, raw PCG64 output).
"""

from __future__ import annotations

import hashlib
import math
from decimal import Decimal, localcontext
from pathlib import Path

import numpy as np
import pytest

from coordinator.algorithm.environments import choose_parents, mutate
from coordinator.algorithm.es import _exact_power
from protocol.controller import initial_parameters
from protocol.encoding import EnvEncoding
from protocol.noise_table import CHUNK, NoiseTable
from protocol.stable_random import StableRandom, exact_log
from worker.physics.course import TERRAIN_HEIGHT, TERRAIN_STARTPAD, TERRAIN_STEP, build_course
from worker.rollouts.rollout import FINGERPRINT_COURSE, rollout

# ------------------------------------------------------------------ the random stream
# A change here redefines every run: new PROTOCOL_VERSION.

# NumPy's PCG64, seeded through its SeedSequence (frozen by NumPy; everything below rests on it).
PCG64_SEED_0_RAW = [11749869230777074271, 4976686463289251617, 755828109848996024]
SEED_0_STATE = {
    "state": 35399562948360463058890781895381311971,
    "inc": 87136372517582989555478159403783844777,
}
SEED_0_RANDOM = ["0x1.461fd79fb3850p-1", "0x1.1442f7e20b674p-2", "0x1.4fa7b529d9bd0p-5"]
SEED_2026_INTEGERS_0_1000 = [178, 639, 467, 370, 354, 790]
SEED_2026_THEN_UNIFORM_MINUS_2_3 = "0x1.434ac425c2d56p+1"
SEED_2026_THEN_UNIFORMS = ["0x1.6b382675c5090p-3", "0x1.4e39cf45b7876p-1", "0x1.317647d864d46p-2"]
SEED_7_NORMALS = [
    "0x1.0710279e7079bp-2",
    "0x1.a1a6741fbefdep-1",
    "0x1.6ae8f2be6dc85p-1",
    "-0x1.69bc0d1dd763bp-1",
    "-0x1.8940873e23cc0p-2",
    "0x1.6f8ea8384c15fp-1",
]
# After standard_normal(6) the stream has moved by its over-draw (64 pairs at least per call),
# which the noise table's chunked build depends on.
SEED_7_RANDOM_AFTER_6_NORMALS = "0x1.6f6c6d68d96f0p-3"


def hexes(values: object) -> list[str]:
    return [float(value).hex() for value in np.asarray(values, dtype=np.float64).reshape(-1)]


def test_the_bit_generator_and_the_stream_of_uniforms() -> None:
    assert [int(word) for word in np.random.PCG64(0).random_raw(3)] == PCG64_SEED_0_RAW
    rng = StableRandom(0)
    assert rng.get_state() == SEED_0_STATE
    assert [rng.random().hex() for _ in range(3)] == SEED_0_RANDOM
    # The definition: the top 53 bits of each raw word, times 2**-53.
    assert [(word >> 11) / 2**53 for word in PCG64_SEED_0_RAW] == [float.fromhex(x) for x in SEED_0_RANDOM]


def test_integers_and_uniforms() -> None:
    rng = StableRandom(2026)
    assert [rng.integers(0, 1000) for _ in range(6)] == SEED_2026_INTEGERS_0_1000
    assert rng.uniform(-2.0, 3.0).hex() == SEED_2026_THEN_UNIFORM_MINUS_2_3
    assert hexes(rng.uniforms(3)) == SEED_2026_THEN_UNIFORMS
    # integers(0, n) is floor(n * random()); uniform(a, b) is a + (b - a) * random().
    again = StableRandom(2026)
    assert [math.floor(1000 * again.random()) for _ in range(6)] == SEED_2026_INTEGERS_0_1000
    assert (-2.0 + 5.0 * again.random()).hex() == SEED_2026_THEN_UNIFORM_MINUS_2_3


def polar_normals(rng: StableRandom, count: int) -> list[float]:
    """Marsaglia's polar method written out with ``math.log``, one pair of uniforms at a time."""
    values: list[float] = []
    while len(values) < count:
        a, b = 2.0 * rng.random() - 1.0, 2.0 * rng.random() - 1.0
        s = a * a + b * b
        if 0.0 < s < 1.0:
            scale = math.sqrt(-2.0 * math.log(s) / s)
            values += [a * scale, b * scale]
    return values[:count]


def test_standard_normals() -> None:
    rng = StableRandom(7)
    normals = rng.standard_normal(6)
    assert hexes(normals) == SEED_7_NORMALS
    assert rng.random().hex() == SEED_7_RANDOM_AFTER_6_NORMALS
    # The same method with libm's log: equal to a few ulp (exact_log is not libm's log).
    np.testing.assert_allclose(normals, polar_normals(StableRandom(7), 6), rtol=4 * 2**-52, atol=0)


# ------------------------------------------------------------------ its math functions
# A change here redefines every run: new PROTOCOL_VERSION.

LOG_POINTS = np.concatenate(
    [
        np.geomspace(1e-300, 1e300, 40001),
        np.linspace(0.5, 2.0, 40001),  # around 1, where log is small and relative error shows
        [5e-324, 2.2250738585072014e-308, 1.7976931348623157e308],  # subnormal, tiniest normal, largest
        [math.sqrt(0.5), np.nextafter(math.sqrt(0.5), 0), np.nextafter(1.0, 2), np.nextafter(1.0, 0)],
    ]
)
# exact_log's own bits at a few points (the last bit is where it may differ from libm).
EXACT_LOG_BITS = {
    0.1: "-0x1.26bb1bbb55515p+1",
    0.5: "-0x1.62e42fefa39efp-1",
    2.0: "0x1.62e42fefa39efp-1",
    10.0: "0x1.26bb1bbb55515p+1",  # libm: ...516p+1
    1e-300: "-0x1.5963447f87fb5p+9",
    12345.678: "0x1.2d79559791e31p+3",
}


def ulps(values: np.ndarray, reference: np.ndarray) -> np.ndarray:
    return np.abs(values - reference) / np.spacing(np.abs(reference))


def test_exact_log_is_within_4_ulp_of_math_log_everywhere() -> None:
    reference = np.array([math.log(x) for x in LOG_POINTS])
    assert exact_log(np.array([1.0]))[0] == 0.0
    nonzero = reference != 0.0
    assert ulps(exact_log(LOG_POINTS)[nonzero], reference[nonzero]).max() <= 4.0  # measured: 3
    assert {x: float(exact_log(np.array([x]))[0]).hex() for x in EXACT_LOG_BITS} == EXACT_LOG_BITS


def test_the_polar_method_rejects_points_at_the_centre_and_on_the_circle() -> None:
    rng = StableRandom(0)

    def scripted(count: int) -> np.ndarray:
        # Pairs of uniforms u -> 2u - 1: (0, 0) the centre, (-1, 0) on the circle, then (0.5, 0).
        return np.array([0.5, 0.5, 0.0, 0.5] + [0.75, 0.5] * (count // 2 - 2))

    rng.uniforms = scripted  # type: ignore[method-assign]
    scale = math.sqrt(-2.0 * float(exact_log(np.array([0.25]))[0]) / 0.25)
    assert rng.standard_normal(2).tolist() == [0.5 * scale, 0.0]

    rounds = iter([[0.75, 0.5], [0.5, 0.5], [0.75, 0.5]])  # one point kept a round: two rounds for 3

    def sparse(count: int) -> np.ndarray:
        return np.array(next(rounds) + [0.5, 0.5] * (count // 2 - 1))

    rng.uniforms = sparse  # type: ignore[method-assign]
    assert rng.standard_normal(3).tolist() == [0.5 * scale, 0.0, 0.5 * scale]


def test_each_round_of_the_polar_method_draws_for_what_is_left() -> None:
    # Rounds draw pairs for the values still missing, with a 2% margin plus 16 (64 at least);
    # the count drawn decides where the stream stands after, so it is part of every run.
    rng, asked = StableRandom(0), []

    def one_then_all(count: int) -> np.ndarray:
        asked.append(count)
        first = [0.75, 0.5] + [0.5, 0.5] * (count // 2 - 1)  # one point kept
        return np.array(first if len(asked) == 1 else [0.75, 0.5] * (count // 2))

    rng.uniforms = one_then_all  # type: ignore[method-assign]
    rng.standard_normal(200)
    assert asked == [290, 288]  # 2 * (145, 144): 200 values, then the 198 left


def test_exact_log_at_the_mantissas_normalization_point() -> None:
    # frexp's mantissa exactly sqrt(1/2) is not doubled; doubling it gives other bits.
    points = np.array([0.7071067811865476, 8 * 0.7071067811865476, 0.7071067811865476 / 4])
    bits = [13823286971540847086, 4610482962632853610, 13833854999487629418]
    assert exact_log(points).view(np.uint64).tolist() == bits


def test_seeds_are_non_negative_integers() -> None:
    for seed in (-1, True, 1.0, "3"):
        with pytest.raises(ValueError, match="seed must be a non-negative integer"):
            StableRandom(seed)  # type: ignore[arg-type]
    assert StableRandom(0).get_state() == SEED_0_STATE


def test_an_empty_integer_range_is_refused() -> None:
    rng = StableRandom(0)
    for low, high in ((3, 3), (3, 2)):
        with pytest.raises(ValueError, match=rf"empty integer range \[{low}, {high}\)"):
            rng.integers(low, high)
    assert rng.get_state() == SEED_0_STATE  # nothing drawn
    assert rng.integers(3, 4) == 3


def test_exact_log_is_within_2_5_ulp_of_the_true_log() -> None:
    """Against 50-digit ``decimal`` logs, independent of any libm (measured: 2.09 ulp)."""
    points = LOG_POINTS[::20]
    with localcontext() as context:
        context.prec = 50
        truth = [Decimal(float(x)).ln() for x in points]
    worst = max(
        abs(Decimal(float(value)) - exact) / Decimal(math.ulp(float(exact)))
        for value, exact in zip(exact_log(points), truth)
        if exact != 0
    )
    assert worst <= Decimal("2.5")


@pytest.mark.parametrize("base", [0.9, 0.999, 0.9999, 0.5])
def test_exact_power_agrees_with_math_pow(base: float) -> None:
    """Adam's bias corrections: square-and-multiply doubles the relative error at each squaring,
    so after n it is at most about n ulp (measured: n / 4)."""
    for exponent in [*range(0, 64), *range(64, 100_001, 997)]:
        expected = math.pow(base, exponent)
        if expected:
            assert abs(_exact_power(base, exponent) - expected) <= max(1, exponent) * math.ulp(expected)


EXACT_POWER_BITS = {
    (0.9, 7): "0x1.e9c6a99d1cdc0p-2",  # math.pow: ...cdbfp-2
    (0.999, 7): "0x1.fc6d3e72229bcp-1",
    (0.999, 1000): "0x1.788526411edacp-2",
    (0.999, 100_000): "0x1.940747bb86c55p-145",
}


def test_exact_power_bits() -> None:
    assert {key: _exact_power(*key).hex() for key in EXACT_POWER_BITS} == EXACT_POWER_BITS


# ------------------------------------------------------------------ the noise table
# A change here redefines every run: new PROTOCOL_VERSION and noise_table._FORMAT_VERSION.

SEED_0_SMALL_CHECKSUM = "1bdf62ec7fdd9c8f5095f9e9a6adca595e07aae673513d480273379d41f63e63"
SEED_0_SMALL_VALUES = {
    0: "0x1.9d9c4c0000000p-1",
    1: "-0x1.5b9c4a0000000p+0",
    2: "0x1.6413c00000000p-1",
    3: "0x1.7f2a960000000p+0",
    12345: "0x1.5f5c0e0000000p-2",
    2**18 - 1: "-0x1.5d6b460000000p-4",
}
# Two chunks: the second starts where the first call's over-draw left the stream.
SEED_5_TWO_CHUNK_SIZE = CHUNK + 4096
SEED_5_TWO_CHUNK_CHECKSUM = "7d6d603c6d61c70cda4f76d7378c8cc739ef906830505fe9f10f0679018f83db"
SEED_5_TWO_CHUNK_VALUES = {
    CHUNK - 1: "0x1.6c10760000000p-2",
    CHUNK: "-0x1.650a9c0000000p-2",
    CHUNK + 1: "-0x1.544f840000000p-3",
    CHUNK + 4095: "-0x1.9601960000000p-2",
}


def table_values(table: NoiseTable, indices: object) -> dict[int, str]:
    return {index: float(table.values[index]).hex() for index in indices}


def test_the_noise_tables_checksums_and_values(tmp_path: Path) -> None:
    small = NoiseTable.open(0, 2**18, tmp_path)
    assert small.checksum == SEED_0_SMALL_CHECKSUM
    assert table_values(small, SEED_0_SMALL_VALUES) == SEED_0_SMALL_VALUES
    two_chunks = NoiseTable.open(5, SEED_5_TWO_CHUNK_SIZE, tmp_path)
    assert two_chunks.checksum == SEED_5_TWO_CHUNK_CHECKSUM
    assert table_values(two_chunks, SEED_5_TWO_CHUNK_VALUES) == SEED_5_TWO_CHUNK_VALUES
    # The checksum is the sha256 of the little-endian float32 values.
    assert hashlib.sha256(two_chunks.values.astype("<f4").tobytes()).hexdigest() == SEED_5_TWO_CHUNK_CHECKSUM


def test_the_tables_first_values_follow_from_the_polar_method(tmp_path: Path) -> None:
    """Recomputed from the definition (normals of the seed's stream rounded to float32) with
    libm's log: the float32 rounding hides the few float64 ulp between the two logs."""
    table = NoiseTable.open(0, 2**18, tmp_path)
    expected = np.array(polar_normals(StableRandom(0), 200), dtype=np.float32)
    np.testing.assert_array_equal(table.values[:200], expected)
    assert hexes(expected[:4]) == [SEED_0_SMALL_VALUES[i] for i in range(4)]


# ------------------------------------------------------------------ initial parameters
# A change here redefines every run: new PROTOCOL_VERSION.


def test_initial_parameters_are_the_streams_normals_times_0_1() -> None:
    params = initial_parameters(7)
    np.testing.assert_array_equal(params[:6], [float.fromhex(x) * 0.1 for x in SEED_7_NORMALS])


# ------------------------------------------------------------------ mutation and parent draws
# A change here redefines every run from its first reproduction on.  Only the coordinator draws
# these, so PROTOCOL_VERSION may stay, but a stored run would resume under other rules: flag it
# as coordinator/config.py's ADDED_SETTINGS does for a changed rule, and say so in README.

MIDDLE = EnvEncoding(
    roughness=2.0, stump_height=(1.0, 2.0), gap_width=(2.0, 4.0), step_height=(1.0, 2.0), step_number=5
)
SEED_42_CHILDREN_OF_MIDDLE = [
    {"stump_height": [0.8, 2.0]},
    {"step_height": [1.0, 1.8]},
    {"roughness": 2.266048519296399},
    {"stump_height": [1.0, 2.2]},
]
SEED_42_PARENTS_OF_3_5_8 = [8, 5, 8, 8, 3, 8]


def test_mutation_and_parent_draws() -> None:
    rng = StableRandom(42)
    children = [mutate(MIDDLE, rng).to_dict() for _ in range(4)]
    assert children == [{**MIDDLE.to_dict(), **change} for change in SEED_42_CHILDREN_OF_MIDDLE]
    assert choose_parents([8, 3, 5], 6, StableRandom(42)) == SEED_42_PARENTS_OF_3_5_8
    # Both from the documented draw order.  A child: one pick draw per type (roughness, stump,
    # gap, stairs; below 1/2 picks), then one choice among the picked stump's four valid moves
    # (lo - step, lo + step, hi - step, hi + step): the first, stump (0.8, 2.0).  Parents:
    # one uniform choice each from the sorted ids.
    draws = StableRandom(42)
    assert [draws.random() < 0.5 for _ in range(4)] == [False, True, False, False]
    assert math.floor(4 * draws.random()) == 0
    stream = StableRandom(42)
    assert [[3, 5, 8][math.floor(3 * stream.random())] for _ in range(6)] == SEED_42_PARENTS_OF_3_5_8


# ------------------------------------------------------------------ a course
# A change here redefines every run's environments: new PROTOCOL_VERSION and a new version of
# poet/ObstacleCourse (worker/environment/env.py).

COURSE = EnvEncoding.from_dict(
    {
        "roughness": 1.0,
        "stump_height": [0.5, 1.5],
        "gap_width": [1.0, 3.0],
        "step_height": [0.2, 0.6],
        "step_number": 3,
    }
)
COURSE_SEED = 11
COURSE_SHAPE_COUNTS = {"ground": 199, "stair": 15, "gap": 6, "stump": 3}
COURSE_OBSTACLES = 11
COURSE_INITIAL_FORCE = "0x1.04a4ae0d00d12p+2"
COURSE_FIRST_OBSTACLES = [
    ("stump_height", 0.999277862440115, 9.333333333333334),
    ("gap_width", 2.3256859050335983, 14.0),
    ("step_height", 0.28180378453201793, 19.6),
]
COURSE_SHAPES_SHA256 = "428564d84c648cd522653ed68d427213b50c6e85cd35fafdd5936ab25178d26e"
COURSE_GROUND_SHA256 = "084f35292f59c9b8fd9f36b2bfe7c6341ee1c6828a92d57efb7836ea4022e170"


def shapes_digest(shapes: object) -> str:
    digest = hashlib.sha256()
    for shape in shapes:
        digest.update(shape.kind.encode())
        digest.update(np.array(shape.vertices, dtype="<f8").tobytes())
    return digest.hexdigest()


def test_a_courses_shapes() -> None:
    course = build_course(COURSE, COURSE_SEED)
    counts: dict[str, int] = {}
    for shape in course.shapes:
        counts[shape.kind] = counts.get(shape.kind, 0) + 1
    assert counts == COURSE_SHAPE_COUNTS and len(course.obstacles) == COURSE_OBSTACLES
    assert course.initial_force.hex() == COURSE_INITIAL_FORCE
    first = [(o.kind, o.size, o.x) for o in course.obstacles[:3]]
    assert first == COURSE_FIRST_OBSTACLES
    assert shapes_digest(course.shapes) == COURSE_SHAPES_SHA256
    assert hashlib.sha256(np.array(course.ground, dtype="<f8").tobytes()).hexdigest() == COURSE_GROUND_SHA256
    # From the definition: ground points one terrain step apart, a flat start pad, sizes drawn
    # from each gene's interval (in terrain steps).
    assert [x for x, _ in course.ground] == [i * TERRAIN_STEP for i in range(len(course.ground))]
    assert all(y == TERRAIN_HEIGHT for _, y in course.ground[:TERRAIN_STARTPAD])
    intervals = {"stump_height": (0.5, 1.5), "gap_width": (1.0, 3.0), "step_height": (0.2, 0.6)}
    assert all(intervals[o.kind][0] <= o.size <= intervals[o.kind][1] for o in course.obstacles)


# ------------------------------------------------------------------ a rollout
# A change here redefines every episode: a new version of poet/ObstacleCourse and
# PROTOCOL_VERSION.  (A host whose CPU or Box2D build computes episodes differently fails
# this too; its rollout fingerprint differs, and the coordinator refuses to mix it with others.)

ROLLOUT_REWARD = "-0x1.38aa722d980d0p+3"  # -9.770806397486382
ROLLOUT_STEPS = 300


def test_a_rollouts_reward() -> None:
    result = rollout(initial_parameters(0), FINGERPRINT_COURSE, 2, max_steps=ROLLOUT_STEPS)
    assert (result.reward.hex(), result.steps, result.reached_end) == (ROLLOUT_REWARD, ROLLOUT_STEPS, False)
