"""Named test suites for ``poet eval``: the courses an agent is scored on, beyond its own.

Each test is a family of courses, one per seed: an encoding of this project's
obstacle course (``poet/ObstacleCourse-v0``), or one of gymnasium's own walkers,
run through gymnasium itself.  Sizes are in terrain steps (14/30 m), as in the
encoding.  The groups:

* ``gymnasium``: ``BipedalWalker-v3`` and ``BipedalWalkerHardcore-v3``, with
  gymnasium's own courses, time limits (1600 and 2000 steps) and rewards;
* ``table2``: one course family for each way of meeting Table 2's conditions (top
  of the stump range >= 2.4, top of the gap range >= 6.0, roughness >= 4.5), each
  condition met at its threshold with the range's bottom at half its top:
  challenging (one condition: three tests), very challenging (two: three tests),
  extremely challenging (all three);
* ``single``: one obstacle type at one size (an interval of width 0), several sizes:
  stumps, gaps, and stairs of 3 steps;
* ``extreme``: extremely challenging courses in the manner of the paper's Figure 5
  top rows (high, narrow ranges of stumps and gaps on rough ground) and of its wide
  ranges.

Every suite first scores the agent on its own genes (the test ``own genes``) at the same seeds.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.encoding import EnvEncoding

OWN = "own genes"


@dataclass(frozen=True)
class SuiteTest:
    """One family of courses: ``encoding`` at every seed, or the gymnasium walker ``gym_id``."""

    name: str
    group: str
    encoding: EnvEncoding | None = None
    gym_id: str | None = None


def _poet(name: str, group: str, **genes: object) -> SuiteTest:
    return SuiteTest(name, group, encoding=EnvEncoding.from_dict(genes))


_STUMPS = (1.2, 2.4)  # Table 2's thresholds as tops of ranges, with the bottom at half the top
_GAPS = (3.0, 6.0)
_ROUGH = 4.5

GYMNASIUM = (
    SuiteTest("BipedalWalker-v3", "gymnasium", gym_id="BipedalWalker-v3"),
    SuiteTest("BipedalWalkerHardcore-v3", "gymnasium", gym_id="BipedalWalkerHardcore-v3"),
)
TABLE2 = (
    _poet("challenging: stumps", "table2", stump_height=_STUMPS),
    _poet("challenging: gaps", "table2", gap_width=_GAPS),
    _poet("challenging: roughness", "table2", roughness=_ROUGH),
    _poet("very challenging: stumps, gaps", "table2", stump_height=_STUMPS, gap_width=_GAPS),
    _poet("very challenging: stumps, roughness", "table2", stump_height=_STUMPS, roughness=_ROUGH),
    _poet("very challenging: gaps, roughness", "table2", gap_width=_GAPS, roughness=_ROUGH),
    _poet("extremely challenging", "table2", stump_height=_STUMPS, gap_width=_GAPS, roughness=_ROUGH),
)
SINGLE = (
    *(_poet(f"stumps {h:g}", "single", stump_height=(h, h)) for h in (0.5, 1.0, 2.0, 3.0)),
    *(_poet(f"gaps {w:g}", "single", gap_width=(w, w)) for w in (1.0, 2.0, 4.0, 6.0)),
    *(_poet(f"stairs {h:g} x3", "single", step_height=(h, h), step_number=3) for h in (0.5, 1.0, 2.0)),
)
EXTREME = (
    _poet("extreme: high, narrow", "extreme", roughness=5.0, stump_height=(2.6, 3.0), gap_width=(6.4, 7.2)),
    _poet("extreme: wide ranges", "extreme", roughness=6.0, stump_height=(0.4, 3.4), gap_width=(0.8, 8.0)),
)
SUITES: dict[str, tuple[SuiteTest, ...]] = {
    "full": GYMNASIUM + TABLE2 + SINGLE + EXTREME,
    "gymnasium": GYMNASIUM,
    "table2": TABLE2,
    "single": SINGLE,
    "extreme": EXTREME,
}
DEFAULT_SUITE = "full"


def suite(name: str, own: EnvEncoding) -> tuple[SuiteTest, ...]:
    """The tests of suite ``name``, after the agent's own genes ``own``."""
    return (SuiteTest(OWN, "own", encoding=own), *SUITES[name])
