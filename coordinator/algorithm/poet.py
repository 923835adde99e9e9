"""POET's main loop (the paper's main loop, MUTATE_ENVS and EVALUATE_CANDIDATES) over the service.

Each iteration ``t``:

1. if ``t > 0`` and ``t % mutate_interval == 0``: MUTATE_ENVS: agents
   scoring at least the reproduction threshold on their own environment become
   parents; ``max_children`` children are mutated from uniformly chosen parents, each
   with a new seed; duplicates of any active, archived or earlier child environment
   are dropped; the parent's agent must satisfy the minimal criterion on the child;
   the rest are ranked by novelty; in that order each child gets the transfer test
   (EVALUATE_CANDIDATES over all current agents, its proposals plain gradient steps
   with the child's fresh settings) and must satisfy the MC again; at most
   ``max_admitted`` are admitted; the oldest pairs beyond ``capacity`` are archived;
2. one ES step for every active pair (and, in the same round trip, an evaluation of
   its current agent theta_t: the score recorded for iteration ``t``);
3. if there are several pairs and ``t % transfer_interval == 0``: transfers
   (EVALUATE_CANDIDATES): every other agent is tried on each target directly and as
   a proposal (one Adam step with the target's optimizer state); the best replaces
   the target's agent only if it scores higher, and the target's optimizer is reset.
   With ``transfer`` "off" (the paper's POET without transfer) this phase never runs and
   a child's test in step 1 is its parent's agent alone, the clone it starts with.
   All targets are tried against the same agents (every theta_{t+1} before any
   replacement), so the round runs in parallel; the pseudocode's in-place loop would
   let a later target see an earlier target's newly transferred agent.

Each phase submits all of its rollouts at once, so workers stay busy across pairs.
Every random draw comes from one seeded generator in a fixed order and every rollout
is deterministic, so a run's outcome depends only on its config; the state after each
iteration is committed in one transaction (once verification vouches for its results,
``coordinator.algorithm.commits``), so a killed run resumes exactly, and a run whose lying
worker was caught goes back to before its first result and ends as an honest run would.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from coordinator.algorithm import environments
from coordinator.algorithm.commits import PendingCommits, Store
from coordinator.algorithm.driver import Driver, Stepped
from coordinator.algorithm.es import OptimizerState, Proposer, fresh_state, propose, propose_plain
from coordinator.algorithm.es_step import request_step, step_outcome
from coordinator.algorithm.extensions import FAMILIES, NOVELTY_MEASURES, TRANSFER_RULES
from coordinator.algorithm.job_plan import JobPlan
from coordinator.algorithm.phases import ES_UPDATES, NO_PHASES, NOVELTY, PLANNING, WAITING, Phases, TimedStore
from coordinator.algorithm.state import (
    Candidate,
    CandidateKind,
    ChildOutcome,
    IterationLog,
    IterationRecord,
    Pair,
    RunState,
    Score,
    TransferCandidate,
)
from coordinator.config import PoetConfig
from coordinator.service import Rollouts
from protocol.controller import initial_parameters
from protocol.encoding import EnvEncoding
from protocol.messages import EnvSpec
from protocol.noise_table import NoiseTable, draw_offsets
from protocol.stable_random import StableRandom

log = logging.getLogger("poet.loop")

SEED_RANGE = 2**31


def initial_state(config: PoetConfig) -> RunState:
    """A single environment (the family's first: flat ground) with a randomly initialized agent."""
    rng = StableRandom(config.seed)
    theta = initial_parameters(rng.integers(0, SEED_RANGE))
    first = FAMILIES[config.terrain](config).initial()
    pair = Pair(0, first, rng.integers(0, SEED_RANGE), None, 0, theta, fresh_state(config.es))
    return RunState(0, rng.get_state(), 1, [pair])


@dataclass(frozen=True)
class _Trial:
    """A source's candidates on a target while their rollouts are out: its direct evaluation, and
    the ES rollouts its proposal is made from (each None when the kinds asked for leave it out)."""

    target: int  # index into the targets
    env: EnvSpec
    optimizer: OptimizerState
    source: Pair
    direct: int | None
    offsets: np.ndarray | None
    mirrored: object | None


@dataclass(frozen=True)
class IterationSummary:
    """What the progress display shows after an iteration."""

    iteration: int
    scores: dict[int, tuple[float, bool]]  # env id -> (score, solved)
    archived: int
    seconds: float
    episodes: int
    env_steps: int
    uncommitted: int = 0  # computed iterations waiting for their results to be vouched for

    @classmethod
    def of(cls, record: IterationRecord, state: RunState, uncommitted: int) -> IterationSummary:
        """The summary of a computed iteration (``state``: the run's after it)."""
        scores = {score.env_id: (score.score, score.solved) for score in record.scores}
        archived = sum(1 for pair in state.pairs if pair.archived_iteration is not None)
        log = record.log
        return cls(record.iteration, scores, archived, log.seconds, log.episodes, log.env_steps, uncommitted)


@dataclass
class _Child:
    """A child environment through MUTATE_ENVS: what is known of it so far."""

    parent_id: int
    encoding: EnvEncoding
    seed: int
    optimizer: OptimizerState  # fresh: a new pair's optimizer (and its proposals' settings)
    parent_score: float | None = None
    novelty: float | None = None
    best: Candidate | None = None
    env_id: int | None = None

    @property
    def env(self) -> EnvSpec:
        return EnvSpec(self.encoding, self.seed)


class RunStorage(Store, Protocol):
    """Where a run's state comes from and its iterations go (``coordinator.storage.RunStore``)."""

    def load_state(self) -> RunState | None:
        """The state after the last committed iteration (None before the first)."""


def env_spec(pair: Pair) -> EnvSpec:
    return EnvSpec(pair.encoding, pair.seed)


class Poet:
    """One run: its state, its store and the service that evaluates its rollouts."""

    def __init__(
        self,
        config: PoetConfig,
        store: RunStorage,
        service: Rollouts,
        table: NoiseTable,
        on_iteration: Callable[[IterationSummary], None] | None = None,
        phases: Phases | None = None,
    ) -> None:
        self.config = config
        self.phases = NO_PHASES if phases is None else phases  # timing hooks (coordinator.algorithm.phases)
        self.es = config.es
        self.store = store
        self.service = service
        self.table = table
        self.family = FAMILIES[config.terrain](config)
        self.novelty = NOVELTY_MEASURES[config.novelty](config)
        self.transfer_rule = TRANSFER_RULES[config.transfer_rule](config)
        self.rng = StableRandom(0)
        self.reload()
        timed = store if phases is None else TimedStore(store, phases)
        self.driver = Driver(self, timed, service, self._report)
        self.on_iteration = on_iteration
        self.iterations: int | None = None  # where ``run`` stops (None: never)
        self._episodes = 0
        self._jobs = 0
        self._env_steps = 0

    # ------------------------------------------------------------ main loop

    def reload(self) -> None:
        """The state after the last committed iteration (or the initial state)."""
        self.state = self.store.load_state() or initial_state(self.config)
        self.rng.set_state(self.state.rng_state)

    def run(self, iterations: int | None) -> None:
        """Iterate until ``iterations`` iterations exist in total (forever if None), all committed."""
        self.iterations = iterations
        self.driver.run()

    @property
    def commits(self) -> PendingCommits:
        return self.driver.commits

    @property
    def rewinds(self) -> int:
        """Times a banned worker's results made the loop go back."""
        return self.driver.rewinds

    def finished(self) -> bool:
        return self.iterations is not None and self.state.iteration >= self.iterations

    def step(self) -> Stepped:
        """Compute iteration ``self.state.iteration`` (the driver commits it once vouched for)."""
        t = self.state.iteration
        started = time.monotonic()
        self._episodes = self._env_steps = self._jobs = 0
        record = IterationRecord(t, self.state, changed_pairs=[])
        if t > 0 and t % self.config.mutate_interval == 0:
            self._mutate_envs(t, record)
        active = self.state.active
        self._es_steps(t, active, record)
        if self.config.transfer and len(active) > 1 and t % self.config.transfer_interval == 0:
            self._transfers(t, active, record)
        # Copies: the pairs go on changing while the record waits for its commit.
        changed = self._changed(record.changed_pairs, active)
        record.changed_pairs = [replace(pair, theta=pair.theta.copy()) for pair in changed]
        self.state.iteration = t + 1
        self.state.rng_state = self.rng.get_state()
        record.state = RunState(t + 1, self.state.rng_state, self.state.next_env_id, [])
        seconds = time.monotonic() - started
        record.log = IterationLog(
            time.time(), seconds, self._episodes, self._env_steps, self.service.worker_count
        )
        return Stepped(record, self._jobs)

    def _report(self, record: IterationRecord, uncommitted: int) -> None:
        if self.on_iteration is not None:
            self.on_iteration(IterationSummary.of(record, self.state, uncommitted))

    @staticmethod
    def _changed(extra: list[Pair], active: list[Pair]) -> list[Pair]:
        seen: dict[int, Pair] = {pair.env_id: pair for pair in extra}
        seen.update({pair.env_id: pair for pair in active})
        return list(seen.values())

    def _run(self, plan: JobPlan) -> None:
        with self.phases.phase(WAITING):
            plan.run()
        self._episodes += plan.episodes
        self._jobs += plan.job_count
        self._env_steps += plan.env_steps

    # ------------------------------------------------------------ ES steps

    def _es_steps(self, t: int, active: list[Pair], record: IterationRecord) -> None:
        plan = JobPlan(self.service, self.config.pairs_per_job)
        with self.phases.phase(PLANNING):
            requests = [
                request_step(
                    plan,
                    self.rng,
                    pair.theta,
                    pair.optimizer,
                    env_spec(pair),
                    self.es,
                    self.table.size,
                    self.config.max_steps,
                )
                for pair in active
            ]
        self._run(plan)
        if t % self.config.snapshot_interval == 0:  # the agents whose scores are recorded at t
            record.snapshots = [replace(pair, theta=pair.theta.copy()) for pair in active]
        for pair, request in zip(active, requests):
            with self.phases.phase(ES_UPDATES):
                outcome, (pair.theta, pair.optimizer) = step_outcome(plan, request, self.table, self.es)
            record.scores.append(Score(t, pair.env_id, outcome.reward, outcome.steps, outcome.reached_end))

    # ------------------------------------------------------------ EVALUATE_CANDIDATES

    def _evaluate_candidates(
        self,
        targets: Sequence[tuple[EnvSpec, OptimizerState, int | None]],
        sources: Sequence[Pair],
        proposer: Proposer = propose,
        kinds: Sequence[CandidateKind] = tuple(CandidateKind),
    ) -> list[list[Candidate]]:
        """For each target (env, optimizer, own env id): every other source, as ``kinds`` say
        (direct, proposed, or both).

        Two rounds: direct evaluations and the proposals' ES rollouts together, then
        the proposals' evaluations.  Candidates come in source order, direct first.
        ``proposer`` turns a source's rollouts into its proposal: an Adam step with the
        target's state for main-loop transfers, a plain gradient step for a child's test.
        """
        max_steps = self.config.max_steps
        plan = JobPlan(self.service, self.config.pairs_per_job)
        direct, proposing = CandidateKind.DIRECT in kinds, CandidateKind.PROPOSAL in kinds
        trials = []
        with self.phases.phase(PLANNING):
            for index, (env, optimizer, own_id) in enumerate(targets):
                for source in sources:
                    if source.env_id != own_id:
                        evaluation = plan.evaluate(source.theta, env, max_steps) if direct else None
                        offsets = (
                            draw_offsets(self.rng, self.es.pairs, self.table.size) if proposing else None
                        )
                        mirrored = (
                            plan.mirrored(source.theta, optimizer.sigma, offsets, env, max_steps)
                            if proposing
                            else None
                        )
                        trials.append(_Trial(index, env, optimizer, source, evaluation, offsets, mirrored))
        self._run(plan)
        proposals = JobPlan(self.service, self.config.pairs_per_job)
        proposed = []
        for trial in trials if proposing else ():
            with self.phases.phase(ES_UPDATES):
                returns = plan.returns(trial.mirrored)
                theta = proposer(
                    trial.source.theta, trial.optimizer, trial.offsets, returns, self.table, self.es
                )
            with self.phases.phase(PLANNING):
                proposed.append((theta, proposals.evaluate(theta, trial.env, max_steps)))
        self._run(proposals)
        results: list[list[Candidate]] = [[] for _ in targets]
        for i, trial in enumerate(trials):
            source_id = trial.source.env_id
            if direct:
                score = plan.evaluation(trial.direct).reward
                results[trial.target].append(
                    Candidate(source_id, CandidateKind.DIRECT, trial.source.theta, score)
                )
            if proposing:
                theta, handle = proposed[i]
                score = proposals.evaluation(handle).reward
                results[trial.target].append(Candidate(source_id, CandidateKind.PROPOSAL, theta, score))
        return results

    @staticmethod
    def _best(candidates: Sequence[Candidate]) -> Candidate:
        """The highest score; ties go to the earliest candidate (a fixed order)."""
        return max(candidates, key=lambda c: c.score)

    def _transfers(self, t: int, active: list[Pair], record: IterationRecord) -> None:
        plan = JobPlan(self.service, self.config.pairs_per_job)
        own = {
            pair.env_id: plan.evaluate(pair.theta, env_spec(pair), self.config.max_steps) for pair in active
        }
        self._run(plan)
        own_scores = {env_id: plan.evaluation(handle).reward for env_id, handle in own.items()}
        sources = [replace(pair, theta=pair.theta.copy()) for pair in active]  # every theta_{t+1}
        targets = [(env_spec(pair), pair.optimizer, pair.env_id) for pair in active]
        rule = self.transfer_rule
        for pair, candidates in zip(active, self._evaluate_candidates(targets, sources, kinds=rule.kinds)):
            best = rule.choose(own_scores[pair.env_id], candidates)
            for candidate in candidates:
                self._record_transfer(
                    record, t, candidate, own_scores[pair.env_id], candidate is best, target_id=pair.env_id
                )
            if best is not None:
                pair.theta = best.theta.copy()
                pair.optimizer = fresh_state(self.es)
                log.info(
                    "iteration %d: env %d accepted a %s transfer from env %d (%.1f > %.1f)",
                    t,
                    pair.env_id,
                    best.kind,
                    best.source_id,
                    best.score,
                    own_scores[pair.env_id],
                )

    @staticmethod
    def _record_transfer(
        record: IterationRecord,
        t: int,
        candidate: Candidate,
        target_score: float,
        accepted: bool,
        target_id: int | None = None,
        child: int | None = None,
    ) -> None:
        """One candidate tried: onto an active pair (``target_id``) or a child being tested."""
        record.transfers.append(
            TransferCandidate(
                t,
                len(record.transfers),
                candidate.source_id,
                candidate.kind,
                candidate.score,
                target_score,
                accepted,
                target_id=target_id,
                child=child,
            )
        )

    # ------------------------------------------------------------ MUTATE_ENVS

    def _mutate_envs(self, t: int, record: IterationRecord) -> None:
        """MUTATE_ENVS: screen, rank, test and admit children of the eligible pairs."""
        active = self.state.active
        scores = self._evaluate_own(active)
        parents = environments.eligible_parents(scores, self.config.repro_threshold)
        if not parents:
            log.info(
                "iteration %d: no agent reached the reproduction threshold %.0f",
                t,
                self.config.repro_threshold,
            )
            return
        by_id = {pair.env_id: pair for pair in active}
        children = self._make_children(parents, by_id)
        known = [pair.encoding for pair in self.state.pairs]
        duplicates = self.family.duplicates([c.encoding for c in children], known)
        plan = JobPlan(self.service, self.config.pairs_per_job)
        with self.phases.phase(PLANNING):
            handles = {
                i: plan.evaluate(by_id[child.parent_id].theta, child.env, self.config.max_steps)
                for i, child in enumerate(children)
                if not duplicates[i]
            }
        self._run(plan)
        for i, handle in handles.items():
            children[i].parent_score = plan.evaluation(handle).reward
        lower, upper = self.config.mc_lower, self.config.mc_upper
        screened = environments.screen_children(duplicates, [c.parent_score for c in children], lower, upper)
        survivors = [i for i, fate in enumerate(screened) if fate is None]
        with self.phases.phase(NOVELTY):
            values = self.novelty.novelties([children[i].encoding for i in survivors], known)
        for i, value in zip(survivors, values):
            children[i].novelty = value
        ranked = [survivors[j] for j in sorted(range(len(values)), key=lambda j: -values[j])]
        decided = self._admission_tests(t, record, active, children, ranked)
        fates = environments.combine_fates(screened, decided)
        for i, fate in enumerate(fates):
            if fate == environments.Fate.ADMITTED:
                self._admit(t, record, children[i])
        self._record_children(record, t, children, fates)
        self._archive_oldest(t, record)

    def _evaluate_own(self, active: list[Pair]) -> dict[int, float]:
        """Each active agent's score on its own environment (reproduction eligibility)."""
        plan = JobPlan(self.service, self.config.pairs_per_job)
        handles = {
            pair.env_id: plan.evaluate(pair.theta, env_spec(pair), self.config.max_steps) for pair in active
        }
        self._run(plan)
        return {env_id: plan.evaluation(handle).reward for env_id, handle in handles.items()}

    def _admission_tests(
        self, t: int, record: IterationRecord, active: list[Pair], children: list[_Child], ranked: list[int]
    ) -> list[tuple[int, str]]:
        """In novelty order, the transfer test (EVALUATE_CANDIDATES) until enough are admitted.

        Without ``transfer`` there is no test: a child's score is its parent agent's, which
        the screen found within the MC, so the most novel ``max_admitted`` are admitted."""
        lower, upper = self.config.mc_lower, self.config.mc_upper
        scores: list[float] = []
        while (
            i := environments.next_to_transfer(ranked, scores, self.config.max_admitted, lower, upper)
        ) is not None:
            child = children[i]
            if not self.config.transfer:
                child.best = self._parent_candidate(child, active)
                scores.append(child.best.score)
                continue
            (candidates,) = self._evaluate_candidates(
                [(child.env, child.optimizer, None)], active, propose_plain
            )
            best = self._best(candidates)
            child.best = best
            scores.append(best.score)
            passes = environments.minimal_criterion(best.score, lower, upper)
            for candidate in candidates:
                self._record_transfer(
                    record, t, candidate, child.parent_score, passes and candidate is best, child=i
                )
        return environments.select_admitted(ranked, scores, self.config.max_admitted, lower, upper)

    @staticmethod
    def _parent_candidate(child: _Child, active: list[Pair]) -> Candidate:
        """Without transfer the child keeps its parent's agent (the paper's clone, Algorithm 2) and
        its test is the screen's evaluation of that agent on it: no other agent, no proposal."""
        parent = next(pair for pair in active if pair.env_id == child.parent_id)
        return Candidate(parent.env_id, CandidateKind.DIRECT, parent.theta, child.parent_score)

    def _admit(self, t: int, record: IterationRecord, child: _Child) -> None:
        pair = Pair(
            self.state.next_env_id,
            child.encoding,
            child.seed,
            child.parent_id,
            t,
            child.best.theta.copy(),
            child.optimizer,
            novelty=child.novelty,
        )
        self.state.next_env_id += 1
        self.state.pairs.append(pair)
        record.changed_pairs.append(pair)
        child.env_id = pair.env_id
        log.info(
            "iteration %d: admitted env %d (child of %d, novelty %.2f, score %.1f)",
            t,
            pair.env_id,
            child.parent_id,
            child.novelty,
            child.best.score,
        )

    def _make_children(self, parents: list[int], by_id: dict[int, Pair]) -> list[_Child]:
        """``max_children`` mutants of uniformly chosen parents, each with a new seed."""
        children = []
        for parent in environments.choose_parents(parents, self.config.max_children, self.rng):
            encoding = self.family.mutate(by_id[parent].encoding, self.rng)
            children.append(_Child(parent, encoding, self.rng.integers(0, SEED_RANGE), fresh_state(self.es)))
        return children

    @staticmethod
    def _record_children(
        record: IterationRecord, t: int, children: list[_Child], fates: list[environments.Fate]
    ) -> None:
        for i, (child, fate) in enumerate(zip(children, fates)):
            transfer_score = None if child.best is None else child.best.score
            record.children.append(
                ChildOutcome(
                    t,
                    i,
                    child.parent_id,
                    child.encoding,
                    child.seed,
                    fate,
                    child.parent_score,
                    child.novelty,
                    transfer_score,
                    child.env_id,
                )
            )

    def _archive_oldest(self, t: int, record: IterationRecord) -> None:
        active_ids = [pair.env_id for pair in self.state.active]
        for env_id in environments.oldest_to_archive(active_ids, self.config.capacity):
            pair = next(p for p in self.state.pairs if p.env_id == env_id)
            pair.archived_iteration = t
            record.changed_pairs.append(pair)
            log.info("iteration %d: archived env %d", t, env_id)
