"""dcd's zero-shot BipedalWalker levels, in dcd's own parameters, and the Table 1 genes they become.

facebookresearch/dcd (the code of PAIRED, Robust PLR and ACCEL) scores walkers on fixed
levels of its ``BipedalWalkerCustom`` (``envs/bipedalwalker/walker_test_envs.py`` at
72991be).  They are written here as dcd writes them, so the numbers can be checked
against its source; ``course_genes`` turns each into the encoding of our course that
builds the nearest course, and refuses a parameter our course cannot build.  What the
mapping loses is in README's table of deviations.

dcd's semantics (``walker_env.py``): heights and pit gaps are ``uniform(*pair)`` in
terrain steps, a pit's walls ``1 + uniform(*pit_gap)`` steps apart; stump width, stump
float and stair width are numpy's ``randint(*pair)``, which excludes the top, so
``(1, 2)`` is always 1; a staircase has ``randint(stair_steps)`` steps, 0 to
``stair_steps - 1``, drawn for each one.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.encoding import EnvEncoding, Interval
from worker.physics.course import STAIR_DEPTH

IntRange = tuple[int, int]


@dataclass(frozen=True)
class DcdLevel:
    """One dcd level as its ``EnvConfig``, named by its registered gym id."""

    name: str
    ground_roughness: float = 0.0
    pit_gap: Interval | None = None
    stump_height: Interval | None = None
    stump_width: IntRange | None = None
    stump_float: IntRange | None = None
    stair_height: Interval | None = None
    stair_width: IntRange | None = None
    stair_steps: int | None = None


def _only_value(level: DcdLevel, field: str, ours: int) -> None:
    """Refuse a ``randint`` range that can draw anything but ``ours``, the one value our course builds."""
    low, high = getattr(level, field)
    if (low, high) != (ours, ours + 1):
        raise ValueError(f"{level.name}: {field} randint({low}, {high}); our course builds only {ours}")


def course_genes(level: DcdLevel) -> EnvEncoding:
    """The Table 1 genes of the course nearest to ``level``.

    Roughness and pit gaps have the same meaning in both (the same grass formula; walls
    ``1 + U(gap)`` steps apart), so they carry over; a reversed pit interval is the same
    uniform draw, so it is sorted.  Stumps one step wide on the ground and stairs 4 steps
    deep are the only ones we build.  dcd's staircase of m steps rises m - 1 times (its first
    step is flush with the ground) and descends m times, so its highest climb, at
    m = ``stair_steps`` - 1, is ``stair_steps`` - 2 steps: ours climb and descend ``step_number``.
    """
    genes: dict[str, object] = {"roughness": level.ground_roughness}
    if level.pit_gap is not None:
        genes["gap_width"] = sorted(level.pit_gap)
    if level.stump_height is not None:
        _only_value(level, "stump_width", 1)
        _only_value(level, "stump_float", 0)
        genes["stump_height"] = level.stump_height
    if level.stair_height is not None:
        _only_value(level, "stair_width", STAIR_DEPTH)
        genes["step_height"] = level.stair_height
        genes["step_number"] = level.stair_steps - 2
    return EnvEncoding.from_dict(genes)


_STUMP_SHAPE = {"stump_width": (1, 2), "stump_float": (0, 1)}  # every dcd stump level's

MED_STAIRS = DcdLevel("BipedalWalker-Med-Stairs-v0", stair_height=(2, 2), stair_steps=5, stair_width=(4, 5))
MED_PIT_GAP = DcdLevel("BipedalWalker-Med-PitGap-v0", pit_gap=(5, 5))
MED_STUMP_HEIGHT = DcdLevel("BipedalWalker-Med-StumpHeight-v0", stump_height=(2, 2), **_STUMP_SHAPE)
MED_ROUGHNESS = DcdLevel("BipedalWalker-Med-Roughness-v0", ground_roughness=5)
# --benchmark bipedal after gymnasium's two walkers, in eval.py's order
BIPEDAL_MED = (MED_STAIRS, MED_PIT_GAP, MED_STUMP_HEIGHT, MED_ROUGHNESS)

# The six POET-rose levels: roughness, stump height, pit gap, as dcd passes them (3b's pit reversed).
ROSES: dict[str, tuple[float, Interval, Interval]] = {
    "1a": (5.6, (2.4, 2.82), (4.48, 6.4)),
    "1b": (5.44, (1.8, 2.82), (4.48, 6.72)),
    "2a": (7.2, (1.98, 2.82), (5.6, 7.2)),
    "2b": (5.76, (2.16, 2.76), (1.6, 7.2)),
    "3a": (5.28, (1.98, 2.76), (4.8, 7.2)),
    "3b": (4.8, (2.4, 2.76), (4.8, 4.48)),
}
POET_ROSES = tuple(
    DcdLevel(
        f"BipedalWalker-POET-Rose-{rose}-v0",
        ground_roughness=roughness,
        stump_height=stumps,
        pit_gap=pits,
        **_STUMP_SHAPE,
    )
    for rose, (roughness, stumps, pits) in ROSES.items()
)
