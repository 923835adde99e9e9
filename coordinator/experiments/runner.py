"""The rounds of a control experiment: every unfinished run takes one ES step, all in one round trip.

Each run is a randomly initialized agent optimized by ES (``coordinator.algorithm.es_step``, as a
POET pair is) on the environment its rule says, with its own random stream: its
initial parameters, its offsets and anything its rule draws come from that stream
alone, so a run's outcome does not depend on how many runs share the round trips, on
the workers, or on where the experiment was interrupted.  After the round each run's
rule (``es_alone``, ``direct_path``) looks at the score and decides what follows; the
round is then committed as one transaction once its results are vouched for
(``coordinator.algorithm.commits``), and a caught liar's results send the rounds back to
before its first result, as in POET's loop.

The score recorded at ES step ``s`` of a run is that of the agent the step starts from
(theta_s), evaluated in the step's own round trip: as POET records iteration t.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from coordinator.algorithm.driver import Driver, Stepped
from coordinator.algorithm.es import fresh_state
from coordinator.algorithm.es_step import StepRequest, request_step, step_outcome
from coordinator.algorithm.job_plan import Evaluation, JobPlan
from coordinator.algorithm.poet import SEED_RANGE
from coordinator.experiments.store import ControlRun, Definition, ExperimentStore, PathEnv, RoundRecord
from coordinator.service import Rollouts
from protocol.controller import initial_parameters
from protocol.noise_table import NoiseTable
from protocol.stable_random import StableRandom

log = logging.getLogger("poet.experiment")


class Rule(Protocol):
    """What one kind of experiment decides for its runs."""

    def first_env(self, rng: StableRandom) -> PathEnv:
        """The environment a new run starts on (drawn after its initial parameters)."""

    def start(self, run: ControlRun) -> None:
        """Set a new run's outcome columns to what they are before any step."""

    def after_step(
        self, run: ControlRun, step: int, evaluation: Evaluation, rng: StableRandom, last: bool = False
    ) -> None:
        """Decide once the agent before ES step ``step`` is scored (``evaluation``): solved, moved
        on, finished.  ``last``: the agent after the budget's last step, nothing follows it."""


def new_runs(definition: Definition, rule: Rule) -> list[ControlRun]:
    """The runs of a new experiment: seeds from the config's seed, then each run from its own seed."""
    seeds = StableRandom(definition.config.seed)
    runs = []
    for index in range(definition.runs):
        seed = seeds.integers(0, SEED_RANGE)
        rng = StableRandom(seed)
        theta = initial_parameters(rng.integers(0, SEED_RANGE))
        first = rule.first_env(rng)
        es = definition.config.es
        run = ControlRun(
            index=index,
            seed=seed,
            path=[first],
            theta=theta,
            optimizer=fresh_state(es),
            rng_state=rng.get_state(),
        )
        rule.start(run)
        runs.append(run)
    return runs


@dataclass(frozen=True)
class RoundSummary:
    """What the progress display shows after a round."""

    step: int
    runs: list[ControlRun]  # every run, finished or not
    seconds: float
    episodes: int
    uncommitted: int


class ControlExperiment:
    """One experiment's runs, their store, and the service that evaluates their rollouts."""

    def __init__(
        self,
        definition: Definition,
        rule: Rule,
        store: ExperimentStore,
        service: Rollouts,
        table: NoiseTable,
        on_round: Callable[[RoundSummary], None] | None = None,
    ) -> None:
        self.definition = definition
        self.config = definition.config
        self.es = self.config.es
        self.rule = rule
        self.store = store
        self.service = service
        self.table = table
        self.on_round = on_round
        self.driver = Driver(self, store, service, self._report)
        self._took = (0.0, 0)  # the last round's seconds and episodes, for its summary
        self.reload()

    def reload(self) -> None:
        self.runs = self.store.load_runs(self.definition)

    @property
    def rewinds(self) -> int:
        return self.driver.rewinds

    def _request(self, plan: JobPlan, rng: StableRandom, run: ControlRun, last: bool) -> StepRequest | int:
        """A run's ES step on ``plan``, or in the last round its agent's evaluation alone."""
        if last:
            return plan.evaluate(run.theta, run.current.env, self.config.max_steps)
        return request_step(
            plan,
            rng,
            run.theta,
            run.optimizer,
            run.current.env,
            self.es,
            self.table.size,
            self.config.max_steps,
        )

    @property
    def unfinished(self) -> list[ControlRun]:
        return [run for run in self.runs if not run.finished]

    def run(self) -> None:
        """Rounds until every run is finished, all committed."""
        self.driver.run()

    def finished(self) -> bool:
        return not self.unfinished

    def step(self) -> Stepped:
        """One ES step of every unfinished run (they have all taken the same number), each scoring
        the agent it starts from; once the budget's steps are all taken, one last round scores
        the agent they made.  So a run of budget B scores B + 1 agents, the last after B steps,
        as POET's agent whose lineage counts B steps was scored after them."""
        started = time.monotonic()
        runs = self.unfinished
        step = runs[0].es_steps
        last = step == self.definition.budget_es_steps
        plan = JobPlan(self.service, self.config.pairs_per_job)
        rngs = [StableRandom(0) for _ in runs]
        requests = []
        for run, rng in zip(runs, rngs):
            rng.set_state(run.rng_state)
            requests.append(self._request(plan, rng, run, last))
        plan.run()
        record = RoundRecord(step)
        for run, rng, request in zip(runs, rngs, requests):
            if last:
                evaluation = plan.evaluation(request)
            else:
                evaluation, (run.theta, run.optimizer) = step_outcome(plan, request, self.table, self.es)
            score = {"run_index": run.index, "es_step": step, "env_index": len(run.path) - 1}
            score["score"] = run.final_score = evaluation.reward
            self.rule.after_step(run, step, evaluation, rng, last)
            run.es_steps += 0 if last else 1
            run.finished = run.finished or last
            run.rng_state = rng.get_state()
            record.add(run, score, self.definition.kind)
        self._took = (time.monotonic() - started, plan.episodes)
        return Stepped(record, plan.job_count)

    def _report(self, record: RoundRecord, uncommitted: int) -> None:
        if self.on_round is not None:
            seconds, episodes = self._took
            self.on_round(RoundSummary(record.step, self.runs, seconds, episodes, uncommitted))
