"""The direct-path curriculum-building control (the paper's section of that name).

"The sequence of environments start with an environment of only flat ground ... each
obstacle parameter of the current environment has an equal chance of staying the same
value or increasing by the corresponding mutation step value in Table 1 until that
obstacle parameter reaches that of the target environment."  The agent (randomly
initialized, optimized by ES as in POET) "moves from its current environment to the next
one when the agent's score in the current environment reaches the reproduction
eligibility threshold", and a run "stops when the target environment is reached and
solved, or when a computational budget is exhausted" (``lineage``: the ES steps POET
spent on the target's line of ancestors).

``next_path_env`` makes the next environment; its reading of the sentence, each choice
where the paper leaves one:

- the parameters are roughness, each interval's lo and hi end, and the step number; an
  obstacle type the target has and the current environment lacks is one parameter,
  which "increasing" makes appear at Table 1's initial interval (stumps (0, 0.4), gaps
  (0, 0.8), stairs (0, 0.4) and one step), each end capped at the target's;
- each parameter still below the target's value draws a coin, 1/2 to increase; when no
  coin says increase, the coins are drawn again (an unchanged environment would be the
  same course again);
- an increase is Table 1's step (0.2 for stump and step heights, 0.4 for gap widths, 1 for
  the step number, uniform(0, 0.6) for roughness, drawn after the coins), never past the
  target's value: it stops at it.  A lo end never passes the hi end it had: it only draws
  a coin while below both its target and that hi;
- random draws, in order: the coins, in the order roughness, stump (lo, hi), gap (lo, hi),
  stairs (lo, hi), step number; then roughness's step if its coin said increase; then the
  new environment's course seed, except for the target itself, which keeps its own.

What a run reports is the environment closest to the target by the paper's normalized
distance among those it *reached* (``closest_reached_encoding``: scored at least the
reproduction threshold, 200 by default, on it: the rule by which it moves on), and among
those it *solved* (``closest_encoding``: 230 and the far end, POET's "solved"), each flat
ground if none (the rule's one home: ``coordinator.experiments.closest``).  A run moves
on at 200, so it may leave an environment it did not solve.  On each new environment the
agent keeps its parameters and starts a fresh optimizer (initial learning rate and sigma),
as a child admitted in POET does.
"""

from __future__ import annotations

from coordinator.algorithm.environments import GeneValue, normalized_distance, on_grid
from coordinator.algorithm.es import ESConfig, fresh_state
from coordinator.algorithm.job_plan import Evaluation
from coordinator.algorithm.poet import SEED_RANGE
from coordinator.experiments.closest import closer, flat_start, reaches
from coordinator.experiments.store import PATH_KIND, ControlRun, PathEnv
from protocol.encoding import FLAT, GENE_KEYS, INITIAL_VALUES, MUTATION_STEPS, ROUGHNESS_STEP_MAX, EnvEncoding
from protocol.messages import EnvSpec
from protocol.stable_random import StableRandom

KIND = PATH_KIND
RAISE_PROBABILITY = 0.5
INTERVALS = ("stump_height", "gap_width", "step_height")

Parameter = tuple[str, str]  # (gene, "value" | "appear" | "lo" | "hi")


def raisable(current: EnvEncoding, target: EnvEncoding) -> list[Parameter]:
    """The parameters of ``current`` still below ``target``'s values, in the order coins are drawn."""
    found: list[Parameter] = []
    if current.roughness < target.roughness:
        found.append(("roughness", "value"))
    for gene in INTERVALS:
        mine, goal = getattr(current, gene), getattr(target, gene)
        if goal is None:
            continue
        if mine is None:
            found.append((gene, "appear"))
            continue
        if mine[0] < min(goal[0], mine[1]):
            found.append((gene, "lo"))
        if mine[1] < goal[1]:
            found.append((gene, "hi"))
    if current.step_height is not None and current.step_number < target.step_number:
        found.append(("step_number", "value"))
    return found


def next_path_env(current: EnvEncoding, target: EnvEncoding, rng: StableRandom) -> EnvEncoding:
    """The next environment of the curriculum from ``current`` towards ``target`` (module docstring)."""
    parameters = raisable(current, target)
    if not parameters:
        raise ValueError(f"no parameter of {current} can rise towards {target}")
    while not (raised := [p for p in parameters if rng.random() < RAISE_PROBABILITY]):
        pass
    values = {gene: getattr(current, gene) for gene in GENE_KEYS}
    for gene, part in raised:
        values[gene] = _raised(gene, part, getattr(current, gene), getattr(target, gene), rng)
    return EnvEncoding(**values)


def _raised(gene: str, part: str, value: GeneValue, goal: GeneValue, rng: StableRandom) -> GeneValue:
    """``gene``'s new value once ``part`` of it rose by one step, never past ``goal``."""
    if gene == "roughness":
        return min(value + rng.uniform(0.0, ROUGHNESS_STEP_MAX), goal)
    if gene == "step_number":
        return min(value + 1, goal)
    if part == "appear":
        lo, hi = INITIAL_VALUES[gene]
        return (min(lo, goal[0]), min(hi, goal[1]))
    step, (lo, hi) = MUTATION_STEPS[gene], value
    if part == "lo":
        return (min(on_grid(lo + step), goal[0], hi), hi)
    return (lo, min(on_grid(hi + step), goal[1]))


class DirectPath:
    """The direct-path rule: move on at the reproduction threshold, stop once the target is solved."""

    def __init__(self, target: EnvSpec, repro_threshold: float, es: ESConfig) -> None:
        self.target = target
        self.threshold = repro_threshold
        self.es = es

    def _seed(self, encoding: EnvEncoding, rng: StableRandom) -> int:
        return self.target.seed if encoding == self.target.encoding else rng.integers(0, SEED_RANGE)

    def first_env(self, rng: StableRandom) -> PathEnv:
        return PathEnv(FLAT, self._seed(FLAT, rng), 0)

    def start(self, run: ControlRun) -> None:
        """Before anything is reached or solved the closest environment reported is flat ground."""
        run.closest_encoding, run.closest_distance = flat_start(self.target.encoding)
        run.closest_reached_encoding, run.closest_reached_distance = flat_start(self.target.encoding)

    def after_step(
        self, run: ControlRun, step: int, evaluation: Evaluation, rng: StableRandom, last: bool = False
    ) -> None:
        env = run.current
        run.keep_best(evaluation.reward)
        distance = normalized_distance(env.encoding, self.target.encoding)
        reached = reaches(evaluation.reward, self.threshold)
        if reached and closer(distance, run.closest_reached_distance):
            run.closest_reached_encoding, run.closest_reached_distance = env.encoding, distance
        if evaluation.solved and env.solved_es_step is None:
            env.solved_es_step = step
            if closer(distance, run.closest_distance):
                run.closest_encoding, run.closest_distance = env.encoding, distance
        if env.encoding == self.target.encoding:
            if evaluation.solved:
                run.reached_target = run.finished = True
            return
        if reached and not last:  # after the last step nothing follows
            encoding = next_path_env(env.encoding, self.target.encoding, rng)
            run.path.append(PathEnv(encoding, self._seed(encoding, rng), step + 1))
            run.optimizer = fresh_state(self.es)
            run.best_score = None  # best_score is the best on the environment the run is on
