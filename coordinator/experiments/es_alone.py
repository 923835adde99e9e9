"""ES alone (the paper's comparison with ES): randomly initialized agents optimized on the target only.

"For each of the three environments, we ran ES five times with different initialization
and random seeds up to 16,000 ES steps": each run here is one such agent, with POET's ES
settings, on the target environment (its encoding and its course seed) for the whole
budget.  A run records its best and last score on the target; it counts as having
reached the target (closest environment the target, distance 0) once an evaluation
solves it (the paper's 230 and the far end), and goes on to the end of its budget, so
that every run's best and last scores cover the same number of steps.
"""

from __future__ import annotations

from coordinator.algorithm.job_plan import Evaluation
from coordinator.experiments.store import ES_ALONE_KIND, ControlRun, PathEnv
from protocol.messages import EnvSpec
from protocol.stable_random import StableRandom

KIND = ES_ALONE_KIND
DEFAULT_ES_STEPS = 16_000  # the paper's


class EsAlone:
    """The ES-alone rule: always the target, nothing drawn, nothing decided but the outcome."""

    def __init__(self, target: EnvSpec) -> None:
        self.target = target

    def first_env(self, rng: StableRandom) -> PathEnv:
        return PathEnv(self.target.encoding, self.target.seed, 0)

    def start(self, run: ControlRun) -> None:
        """Nothing solved yet: no closest environment (NULL), not reached."""

    def after_step(
        self, run: ControlRun, step: int, evaluation: Evaluation, rng: StableRandom, last: bool = False
    ) -> None:
        run.keep_best(evaluation.reward)
        if evaluation.solved and not run.reached_target:
            run.reached_target = True
            run.closest_encoding, run.closest_distance = self.target.encoding, 0.0
