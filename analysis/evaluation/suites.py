"""Named test suites for ``poet eval``: the courses an agent is scored on, beyond its own.

Each test is a family of courses, one per seed: an encoding of this project's
obstacle course (``poet/ObstacleCourse-v0``), or one of gymnasium's own walkers,
run through gymnasium itself.  Sizes are in terrain steps (14/30 m), as in the
encoding.  The suites:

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
  ranges;
* ``full``: the four above;
* ``dcd-bipedal`` and ``dcd-poet-rose``: the zero-shot levels that dcd (PAIRED, Robust
  PLR, ACCEL) reports, its ``--benchmark bipedal`` (gymnasium's two walkers and four
  Med levels) and ``--benchmark poetrose`` (six levels POET solved), their obstacle
  courses mapped onto Table 1 genes (``analysis.evaluation.dcd``).  They count an
  episode solved by dcd's rule, a return above 230, and default to dcd's 100 episodes.

Every suite first scores the agent on its own genes (the test ``own genes``) at the same
seeds, by the suite's rule.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from analysis.evaluation import dcd
from protocol.encoding import SOLVED_SCORE, EnvEncoding, is_solved

OWN = "own genes"
DEFAULT_SEEDS = 5  # episodes per test, unless the suite has its own
DCD_EPISODES = 100  # dcd's eval.py --num_episodes


@dataclass(frozen=True)
class SolvedRule:
    """When a suite counts an episode solved, so its numbers read as its source reports them."""

    text: str  # the rule in words, for tables
    passes: Callable[[float, bool], bool]


def _return_above(score: float, reached_end: bool) -> bool:
    # dcd (eval.py) counts the return alone, strictly above its threshold, the paper's 230.
    return bool(score > SOLVED_SCORE)


PAPER_RULE = SolvedRule(f"reached the end with at least {SOLVED_SCORE:g}", is_solved)
DCD_RULE = SolvedRule(f"a return above {SOLVED_SCORE:g}, dcd's rule", _return_above)


@dataclass(frozen=True)
class SuiteTest:
    """One family of courses: ``encoding`` at every seed, or the gymnasium walker ``gym_id``."""

    name: str
    group: str
    encoding: EnvEncoding | None = None
    gym_id: str | None = None
    rule: SolvedRule = PAPER_RULE


def _poet(name: str, group: str, **genes: object) -> SuiteTest:
    return SuiteTest(name, group, encoding=EnvEncoding.from_dict(genes))


def _dcd(level: dcd.DcdLevel, group: str) -> SuiteTest:
    return SuiteTest(level.name, group, encoding=dcd.course_genes(level), rule=DCD_RULE)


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
DCD_BIPEDAL = (
    *(SuiteTest(test.name, "dcd-bipedal", gym_id=test.gym_id, rule=DCD_RULE) for test in GYMNASIUM),
    *(_dcd(level, "dcd-bipedal") for level in dcd.BIPEDAL_MED),
)
DCD_POET_ROSE = tuple(_dcd(level, "dcd-poet-rose") for level in dcd.POET_ROSES)
SUITES: dict[str, tuple[SuiteTest, ...]] = {
    "full": GYMNASIUM + TABLE2 + SINGLE + EXTREME,
    "gymnasium": GYMNASIUM,
    "table2": TABLE2,
    "single": SINGLE,
    "extreme": EXTREME,
    "dcd-bipedal": DCD_BIPEDAL,
    "dcd-poet-rose": DCD_POET_ROSE,
}
SUITE_SEEDS = {"dcd-bipedal": DCD_EPISODES, "dcd-poet-rose": DCD_EPISODES}
DEFAULT_SUITE = "full"


def default_seeds(name: str) -> int:
    """How many seeds suite ``name`` runs unless told: dcd's 100 for its suites, else ``DEFAULT_SEEDS``."""
    return SUITE_SEEDS.get(name, DEFAULT_SEEDS)


def rule(name: str) -> SolvedRule:
    """The one rule by which every test of suite ``name`` counts an episode solved."""
    (only,) = {test.rule for test in SUITES[name]}
    return only


def suite(name: str, own: EnvEncoding) -> tuple[SuiteTest, ...]:
    """The tests of suite ``name``, after the agent's own genes ``own`` (scored by the suite's rule)."""
    return (SuiteTest(OWN, "own", encoding=own, rule=rule(name)), *SUITES[name])
