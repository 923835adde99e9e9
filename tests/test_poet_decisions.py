"""POET's decisions on small staged situations, against outcomes worked out by hand.

The end-to-end tests compare a run with itself (resumed against uninterrupted, honest against
verified), so a wrong rule about what replaces what passes them.  Here the real loop
(``Poet.iterate``) runs one iteration on a staged state, with a stand-in service whose
rewards are a table: each agent is a constant parameter vector (10.0 for agent "a", 20.0 for
"b", ...), and an evaluation scores what the table says for (agent, environment, whether the
parameters are the agent's own or were moved by an ES step or a proposal).  Mirrored rollouts
return all zeros, so an ES step or a proposal from zero Adam moments moves nothing (L2 decay is
off), except where the stage gives them a slope: there a proposal differs from its agent.  An
evaluation the table does not list fails the test, so each test also pins which agents the
loop tried where.

Each expected value below follows from the rules in README's "The algorithm" (the paper's
Algorithms 1-4 with the differences listed there), not from running the code.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import pytest
from instant_service import InstantService, RevokingOnceService

from coordinator.algorithm import environments
from coordinator.algorithm.es import OptimizerState
from coordinator.algorithm.poet import IterationSummary, Poet, initial_state
from coordinator.algorithm.state import IterationRecord, Pair, RunState
from coordinator.config import PoetConfig
from protocol.controller import PARAMETER_COUNT, initial_parameters
from protocol.encoding import FLAT, SOLVED_SCORE, EnvEncoding
from protocol.messages import Job, JobResult
from protocol.noise_table import NoiseTable
from protocol.stable_random import StableRandom

AGENT_VALUES = {"a": 10.0, "b": 20.0, "c": 30.0, "d": 40.0}
OWN = "own"  # an agent's own parameters, exactly
MOVED = "moved"  # parameters an ES step or a proposal moved away from an agent's

# Every setting a test does not stage keeps its phase out of the way.
BASE_SETTINGS = {
    "population": 8,
    "max_steps": 50,
    "noise_size": 2**18,
    "l2_coeff": 0.0,  # so that flat returns and zero Adam moments leave parameters exactly as they are
    "mutate_interval": 1000,
    "transfer_interval": 1000,
    "snapshot_interval": 1000,
    "seed": 4,
}
FRESH = (0, 0.01, 0.1)  # step, learning rate, sigma of a new optimizer (the paper's §4.1)

STUMP = EnvEncoding(stump_height=(0.0, 0.4))
GAP = EnvEncoding(gap_width=(0.0, 0.8))
ROUGH = EnvEncoding(roughness=0.6)


def agent(name: str) -> np.ndarray:
    return np.full(PARAMETER_COUNT, AGENT_VALUES[name])


def identify(theta: np.ndarray) -> tuple[str, str]:
    """Which agent a parameter vector comes from, and whether it is that agent's own."""
    name = min(AGENT_VALUES, key=lambda n: abs(theta[0] - AGENT_VALUES[n]))
    assert abs(theta[0] - AGENT_VALUES[name]) < 1.0, "moved by more than 1: cannot tell agents apart"
    return name, OWN if np.array_equal(theta, agent(name)) else MOVED


Key = tuple[str, str, str]  # (agent, environment name, OWN or MOVED)


@dataclass
class Stage:
    """The staged world: names of the environments, what each evaluation scores, which rollouts slope."""

    envs: dict[EnvEncoding, str]
    scores: dict[Key, float]
    sloped: frozenset[tuple[str, str]] = frozenset()  # (agent, env): an agent's own rollouts there vary
    thetas: dict[Key, list[np.ndarray]] = field(default_factory=dict)  # every vector evaluated, by key

    def key(self, job: Job, theta: np.ndarray) -> Key:
        name, kind = identify(theta)
        return name, self.envs[job.env.encoding], kind

    def rewards(self, job: Job, theta: np.ndarray) -> np.ndarray:
        name, env, kind = key = self.key(job, theta)
        if job.kind == "eval":
            if key not in self.scores:
                raise AssertionError(f"the loop evaluated {kind} parameters of {name} on {env}: not staged")
            self.thetas.setdefault(key, []).append(theta.copy())
            return np.array([self.scores[key]])
        slope = kind == OWN and (name, env) in self.sloped
        plus = np.sin(job.offsets.astype(np.float64)) * 100.0 if slope else np.zeros(len(job.offsets))
        return np.stack([plus, -plus], axis=1).reshape(-1)

    def evaluated(self, key: Key) -> np.ndarray:
        """The one parameter vector evaluated under ``key`` (several distinct ones fail the test)."""
        distinct = {vector.tobytes(): vector for vector in self.thetas[key]}
        assert len(distinct) == 1, f"{len(distinct)} different vectors evaluated as {key}"
        return next(iter(distinct.values()))


class StagedStore:
    """The store's two calls the loop makes: the staged state to start from, and the commits."""

    def __init__(self, state: RunState) -> None:
        self.state = state
        self.records: list[IterationRecord] = []

    def load_state(self) -> RunState:
        return self.state

    def commit_iteration(self, record: IterationRecord, contributors: frozenset[str] = frozenset()) -> None:
        self.records.append(record)

    def rewind_before(self, workers: frozenset[str]) -> int | None:
        return None  # the stand-in service's results come from no remote worker

    def bans(self) -> list[dict]:
        return []


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(0, BASE_SETTINGS["noise_size"], tmp_path_factory.mktemp("noise"))


def optimizer(step: int, learning_rate: float, sigma: float) -> OptimizerState:
    zeros = np.zeros(PARAMETER_COUNT)
    return OptimizerState(zeros, zeros, step, learning_rate, sigma)


def pair(
    env_id: int,
    encoding: EnvEncoding,
    name: str,
    state: OptimizerState | None = None,
    archived: int | None = None,
) -> Pair:
    """A staged pair; its seed is 100 + env id and it was created at iteration ``env_id``."""
    return Pair(
        env_id,
        encoding,
        100 + env_id,
        None if env_id == 0 else 0,
        env_id,
        agent(name),
        state or optimizer(*FRESH),
        archived_iteration=archived,
    )


@dataclass
class Outcome:
    """One staged iteration: the loop after it, what it committed, what it asked the service."""

    poet: Poet
    record: IterationRecord
    service: InstantService
    stage: Stage

    @property
    def pairs(self) -> dict[int, Pair]:
        return {p.env_id: p for p in self.poet.state.pairs}

    def evaluations(self, batch: int) -> list[Key]:
        """The evaluations of one round trip, in submission order."""
        jobs = self.service.batches[batch]
        return [self.stage.key(j, self.service.params[j.params]) for j in jobs if j.kind == "eval"]

    def mirrored_sigmas(self) -> dict[tuple[str, str], float]:
        """The sigma of every mirrored rollout request, by (agent, environment)."""
        sigmas: dict[tuple[str, str], set[float]] = {}
        for job in self.service.jobs:
            if job.kind == "mirrored":
                name, env, _ = self.stage.key(job, self.service.params[job.params])
                sigmas.setdefault((name, env), set()).add(job.sigma)
        assert all(len(values) == 1 for values in sigmas.values()), sigmas
        return {key: values.pop() for key, values in sigmas.items()}

    def transfers(self) -> list[tuple]:
        """(source, target, child, kind, score, target score, accepted) of each attempt, in order."""
        rows = self.record.transfers
        assert [row.attempt for row in rows] == list(range(len(rows)))
        assert {row.iteration for row in rows} <= {self.record.iteration}
        fields = ("source_id", "target_id", "child", "kind", "score", "target_score", "accepted")
        return [tuple(getattr(row, name) for name in fields) for row in rows]

    def scores(self) -> dict[int, float]:
        assert {row.iteration for row in self.record.scores} <= {self.record.iteration}
        return {row.env_id: row.score for row in self.record.scores}


def iterate(
    table: NoiseTable, stage: Stage, pairs: list[Pair], iteration: int, **settings: object
) -> Outcome:
    """Run iteration ``iteration`` of the real loop on the staged pairs."""
    config = PoetConfig.of(**{**BASE_SETTINGS, **settings})
    next_env_id = max(p.env_id for p in pairs) + 1
    state = RunState(iteration, StableRandom(config.seed).get_state(), next_env_id, pairs)
    store = StagedStore(state)
    service = InstantService(stage.rewards)
    poet = Poet(config, store, service, table)  # type: ignore[arg-type]
    poet.driver.step()
    (record,) = store.records
    assert record.iteration == iteration and poet.state.iteration == iteration + 1
    return Outcome(poet, record, service, stage)


def assert_optimizer(state: OptimizerState, step: int, learning_rate: float, sigma: float) -> None:
    """The step count, learning rate and sigma, exactly; zero Adam moments (no gradient was ever seen)."""
    assert (state.step, state.learning_rate, state.sigma) == (step, learning_rate, sigma)
    assert not state.m.any() and not state.v.any()


def adam_move(learning_rate: float, step: int) -> float:
    """How far an Adam step from zero moments moves every weight: a sign step of this size.

    With m = (1 - b1) d and v = (1 - b2) d^2, m / sqrt(v) = (1 - b1) / sqrt(1 - b2) sign(d),
    times the bias-corrected rate lr sqrt(1 - b2^t) / (1 - b1^t) (b1 0.9, b2 0.999).
    """
    return learning_rate * math.sqrt(1 - 0.999**step) / (1 - 0.9**step) * 0.1 / math.sqrt(0.001)


# ------------------------------------------------------------------ the transfer round


def test_a_transfer_replaces_only_a_strictly_worse_agent_and_resets_its_optimizer(table: NoiseTable) -> None:
    """Three pairs, each agent tried on the two other environments directly and as a proposal.

    On A the best candidate (b direct) only ties A's own score: kept.  On B three candidates
    tie at 60: the earliest (a direct) wins.  On C b's proposal is best: C gets the proposal,
    made from b's parameters before B took a's, with C's own optimizer state.
    """
    stage = Stage(
        {FLAT: "A", STUMP: "B", GAP: "C"},
        {
            ("a", "A", OWN): 50.0,
            ("b", "B", OWN): 10.0,
            ("c", "C", OWN): 70.0,
            ("b", "A", OWN): 50.0,
            ("b", "A", MOVED): 40.0,
            ("c", "A", OWN): 30.0,
            ("c", "A", MOVED): 45.0,
            ("a", "B", OWN): 60.0,
            ("a", "B", MOVED): 60.0,
            ("c", "B", OWN): 20.0,
            ("c", "B", MOVED): 60.0,
            ("a", "C", OWN): 10.0,
            ("a", "C", MOVED): 20.0,
            ("b", "C", OWN): 30.0,
            ("b", "C", MOVED): 90.0,
        },
        sloped=frozenset({("b", "A"), ("c", "A"), ("a", "B"), ("c", "B"), ("a", "C"), ("b", "C")}),
    )
    pairs = [
        pair(0, FLAT, "a", optimizer(7, 0.005, 0.05)),
        pair(1, STUMP, "b", optimizer(3, 0.004, 0.02)),
        pair(2, GAP, "c", optimizer(5, 0.002, 0.03)),
    ]
    outcome = iterate(table, stage, pairs, 4, transfer_interval=2)

    assert outcome.scores() == {0: 50.0, 1: 10.0, 2: 70.0}
    assert outcome.transfers() == [
        (1, 0, None, "direct", 50.0, 50.0, 0),
        (1, 0, None, "proposal", 40.0, 50.0, 0),
        (2, 0, None, "direct", 30.0, 50.0, 0),
        (2, 0, None, "proposal", 45.0, 50.0, 0),
        (0, 1, None, "direct", 60.0, 10.0, 1),
        (0, 1, None, "proposal", 60.0, 10.0, 0),
        (2, 1, None, "direct", 20.0, 10.0, 0),
        (2, 1, None, "proposal", 60.0, 10.0, 0),
        (0, 2, None, "direct", 10.0, 70.0, 0),
        (0, 2, None, "proposal", 20.0, 70.0, 0),
        (1, 2, None, "direct", 30.0, 70.0, 0),
        (1, 2, None, "proposal", 90.0, 70.0, 1),
    ]
    kept, took_direct, took_proposal = (outcome.pairs[i] for i in range(3))
    np.testing.assert_array_equal(kept.theta, agent("a"))
    assert_optimizer(kept.optimizer, 8, 0.005 * 0.9999, 0.05 * 0.999)  # its ES step's state, kept
    np.testing.assert_array_equal(took_direct.theta, agent("a"))
    assert_optimizer(took_direct.optimizer, *FRESH)
    proposal = stage.evaluated(("b", "C", MOVED))
    np.testing.assert_array_equal(took_proposal.theta, proposal)
    assert_optimizer(took_proposal.optimizer, *FRESH)
    # The proposal is an Adam step with C's state after its ES step (step 6, so bias correction
    # 7, and lr 0.002 * 0.9999) from zero moments: every weight moved by the same amount.
    moves = np.abs(proposal - agent("b"))
    assert np.median(moves) == pytest.approx(adam_move(0.002 * 0.9999, 7), rel=1e-6)
    # ES steps use a pair's sigma before its step; a target's proposals, its sigma after it.
    assert outcome.mirrored_sigmas() == {
        ("a", "A"): 0.05,
        ("b", "B"): 0.02,
        ("c", "C"): 0.03,
        ("b", "A"): 0.05 * 0.999,
        ("c", "A"): 0.05 * 0.999,
        ("a", "B"): 0.02 * 0.999,
        ("c", "B"): 0.02 * 0.999,
        ("a", "C"): 0.03 * 0.999,
        ("b", "C"): 0.03 * 0.999,
    }


def test_a_transfer_competes_with_the_targets_agent_after_its_es_step(table: NoiseTable) -> None:
    """A's ES step (its rollouts slope) moves a, which then scores 40 on A, not the 100 recorded
    for a at t (and snapshotted): b's 70 beats it.  B's candidates are a's moved parameters, not
    b's that A now holds."""
    stage = Stage(
        {FLAT: "A", STUMP: "B"},
        {
            ("a", "A", OWN): 100.0,
            ("a", "A", MOVED): 40.0,
            ("b", "B", OWN): 80.0,
            ("b", "A", OWN): 70.0,
            ("b", "A", MOVED): 60.0,
            ("a", "B", MOVED): 10.0,
        },
        sloped=frozenset({("a", "A")}),
    )
    pairs = [pair(0, FLAT, "a"), pair(1, STUMP, "b")]
    outcome = iterate(table, stage, pairs, 2, transfer_interval=2, snapshot_interval=2)

    assert outcome.scores() == {0: 100.0, 1: 80.0}
    # The snapshot of t is the agent whose score is recorded at t: a before its ES step.
    assert [(p.env_id, identify(p.theta)) for p in outcome.record.snapshots] == [
        (0, ("a", OWN)),
        (1, ("b", OWN)),
    ]
    assert outcome.transfers() == [
        (1, 0, None, "direct", 70.0, 40.0, 1),
        (1, 0, None, "proposal", 60.0, 40.0, 0),  # flat returns, but A's Adam state has momentum
        (0, 1, None, "direct", 10.0, 80.0, 0),
        (0, 1, None, "proposal", 10.0, 80.0, 0),
    ]
    np.testing.assert_array_equal(outcome.pairs[0].theta, agent("b"))
    assert_optimizer(outcome.pairs[0].optimizer, *FRESH)
    np.testing.assert_array_equal(outcome.pairs[1].theta, agent("b"))
    assert_optimizer(outcome.pairs[1].optimizer, 1, 0.01 * 0.9999, 0.1 * 0.999)


# ------------------------------------------------------------------ when each phase runs

# Flat ground (a, eligible) and a stump (b, not eligible); with stumps the only obstacle, every
# child of flat ground is that stump: a duplicate, recorded without any rollout.
PHASE_STAGE_SCORES = {
    ("a", "flat", OWN): 250.0,
    ("b", "stump", OWN): 100.0,
    ("a", "stump", OWN): 0.0,
    ("b", "flat", OWN): 0.0,
}


@pytest.mark.parametrize(
    ("iteration", "mutate_interval", "transfer_interval", "pair_count", "mutates", "transfers"),
    [
        pytest.param(0, 1, 1, 2, False, True, id="t0-never-mutates"),
        pytest.param(3, 3, 2, 2, True, False, id="t3-mutates-only"),
        pytest.param(4, 3, 2, 2, False, True, id="t4-transfers-only"),
        pytest.param(6, 3, 2, 2, True, True, id="t6-both"),
        pytest.param(5, 3, 2, 2, False, False, id="t5-neither"),
        pytest.param(4, 1000, 2, 1, False, False, id="one-pair-no-transfers"),
    ],
)
def test_each_phase_runs_at_its_interval(
    table: NoiseTable,
    iteration: int,
    mutate_interval: int,
    transfer_interval: int,
    pair_count: int,
    mutates: bool,
    transfers: bool,
) -> None:
    stage = Stage({FLAT: "flat", STUMP: "stump"}, PHASE_STAGE_SCORES)
    pairs = [pair(0, FLAT, "a"), pair(1, STUMP, "b")][:pair_count]
    outcome = iterate(
        table,
        stage,
        pairs,
        iteration,
        mutate_interval=mutate_interval,
        transfer_interval=transfer_interval,
        obstacles="stump",
        max_children=2,
    )
    assert [row.fate for row in outcome.record.children] == (["duplicate"] * 2 if mutates else [])
    targets = {row.target_id for row in outcome.record.transfers}
    assert targets == ({0, 1} if transfers else set())
    assert outcome.scores() == dict(list({0: 250.0, 1: 100.0}.items())[:pair_count])  # ES steps: always


# ------------------------------------------------------------------ MUTATE_ENVS


def stand_in_reproduction(
    monkeypatch: pytest.MonkeyPatch, parents: list[int], children: Iterable[EnvEncoding]
) -> dict[str, list]:
    """Replace the random parent draw and mutation with a script; returns what they were called with."""
    calls: dict[str, list] = {"choose_parents": [], "mutate": []}
    script = iter(children)

    def choose_parents(eligible: Iterable[int], count: int, rng: StableRandom) -> list[int]:
        calls["choose_parents"].append((list(eligible), count))
        return list(parents)

    def mutate(parent: EnvEncoding, rng: StableRandom, allowed: object, mutated_types: str) -> EnvEncoding:
        calls["mutate"].append(parent)
        return next(script)

    monkeypatch.setattr(environments, "choose_parents", choose_parents)
    monkeypatch.setattr(environments, "mutate", mutate)
    return calls


def test_mutate_envs_screens_ranks_tests_and_admits_children(
    table: NoiseTable, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Nine children of every fate, two admitted, the two oldest active pairs archived.

    Active: 0 flat (a, scores 250: eligible), 2 stump 0-0.4 (c, exactly 200: eligible), 3 gap
    0-0.8 (d, 199.5: not eligible); 1 (roughness 0.6, agent b) is archived.  Novelty, k = 2,
    in mutation steps against all four environments (archived included):

    ====  ==================  ======  =======================================  =========
    child encoding            parent  parent's score / nearest two distances   novelty
    ====  ==================  ======  =======================================  =========
    c0    stump 0-0.4         0       duplicate of active env 2
    c1    roughness 0.6       0       duplicate of archived env 1
    c2    stump 0-0.8         2       300 (MC upper, inclusive) / 2, 4         3
    c3    roughness 0.3       0       49.99 fails the MC
    c4    stump 0-0.8         2       duplicate of the earlier child c2
    c5    stump 0.2-0.4       2       120 / 1, sqrt 5                          (1 + sqrt 5) / 2
    c6    stump 0-0.4 + gap   0       50 (MC lower, inclusive) / 2, 2          2
    c7    stump 0-0.2         2       300.01 fails the MC
    c8    gap 0.4-0.8         0       200 / 1, sqrt 5                          (1 + sqrt 5) / 2
    ====  ==================  ======  =======================================  =========

    Transfer tests in novelty order, all three active agents as candidates: c2's best (a, 310)
    is too easy although c's proposal (100) would pass; c6's four candidates at 50 tie and a's
    own parameters, the earliest, win; c5's best is a's proposal (130).  With max_admitted 2, c8
    (tied with c5, created later) is not tested.  Admitted in creation order: c5 becomes env 4,
    c6 env 5; capacity 3 archives the oldest active pairs 0 and 2 before the ES steps.
    """
    c2, c5 = EnvEncoding(stump_height=(0.0, 0.8)), EnvEncoding(stump_height=(0.2, 0.4))
    c6 = EnvEncoding(stump_height=(0.0, 0.4), gap_width=(0.0, 0.8))
    stage = Stage(
        {
            FLAT: "flat",
            ROUGH: "rough0.6",
            STUMP: "stump0.4",
            GAP: "gap0.8",
            c2: "c2",
            EnvEncoding(roughness=0.3): "c3",
            c5: "c5",
            c6: "c6",
            EnvEncoding(stump_height=(0.0, 0.2)): "c7",
            EnvEncoding(gap_width=(0.4, 0.8)): "c8",
        },
        {
            ("a", "flat", OWN): 250.0,
            ("c", "stump0.4", OWN): 200.0,
            ("d", "gap0.8", OWN): 199.5,
            # the parents' agents on their non-duplicate children
            ("c", "c2", OWN): 300.0,
            ("a", "c3", OWN): 49.99,
            ("c", "c5", OWN): 120.0,
            ("a", "c6", OWN): 50.0,
            ("c", "c7", OWN): 300.01,
            ("a", "c8", OWN): 200.0,
            # the other candidates of the transfer tests
            ("a", "c2", OWN): 310.0,
            ("a", "c2", MOVED): 20.0,
            ("c", "c2", MOVED): 100.0,
            ("d", "c2", OWN): 0.0,
            ("d", "c2", MOVED): 5.0,
            ("c", "c6", OWN): 45.0,
            ("d", "c6", OWN): 50.0,
            ("a", "c5", OWN): 30.0,
            ("a", "c5", MOVED): 130.0,
            ("d", "c5", OWN): 0.0,
        },
        sloped=frozenset({("a", "c2"), ("c", "c2"), ("d", "c2"), ("a", "c5")}),
    )
    children = [STUMP, ROUGH, c2, EnvEncoding(roughness=0.3), c2, c5, c6]
    children += [EnvEncoding(stump_height=(0.0, 0.2)), EnvEncoding(gap_width=(0.4, 0.8))]
    parents = [0, 0, 2, 0, 2, 2, 0, 2, 0]
    calls = stand_in_reproduction(monkeypatch, parents, children)
    old = optimizer(6, 0.005, 0.05)
    pairs = [
        pair(0, FLAT, "a", old),
        pair(1, ROUGH, "b", old, archived=1),
        pair(2, STUMP, "c", old),
        pair(3, GAP, "d", old),
    ]
    outcome = iterate(
        table,
        stage,
        pairs,
        6,
        mutate_interval=3,
        max_children=9,
        max_admitted=2,
        capacity=3,
        novelty_k=2,
        repro_threshold=200.0,
        mc_lower=50.0,
        mc_upper=300.0,
    )

    assert calls["choose_parents"] == [([0, 2], 9)]  # the threshold is inclusive; 199.5 is not enough
    assert calls["mutate"] == [FLAT if p == 0 else STUMP for p in parents]
    assert outcome.evaluations(0) == [("a", "flat", OWN), ("c", "stump0.4", OWN), ("d", "gap0.8", OWN)]
    screened = ["c2", "c3", "c5", "c6", "c7", "c8"]  # each by its parent's agent; no duplicate
    assert outcome.evaluations(1) == [(agent_name, env, OWN) for agent_name, env in zip("cacaca", screened)]
    tested = [{stage.envs[job.env.encoding] for job in batch} for batch in outcome.service.batches[2:8]]
    assert tested == [{"c2"}, {"c2"}, {"c6"}, {"c6"}, {"c5"}, {"c5"}]
    sigmas = outcome.mirrored_sigmas()
    assert {sigmas[(name, env)] for name in "acd" for env in ("c2", "c6", "c5")} == {0.1}  # fresh

    golden_ratio = (1 + math.sqrt(5)) / 2
    rows = outcome.record.children
    fields = ("child", "parent_id", "fate", "parent_score", "novelty", "transfer_score", "env_id")
    assert [tuple(getattr(row, name) for name in fields) for row in rows] == [
        (0, 0, "duplicate", None, None, None, None),
        (1, 0, "duplicate", None, None, None, None),
        (2, 2, "failed_mc_after_transfer", 300.0, 3.0, 310.0, None),
        (3, 0, "failed_mc", 49.99, None, None, None),
        (4, 2, "duplicate", None, None, None, None),
        (5, 2, "admitted", 120.0, golden_ratio, 130.0, 4),
        (6, 0, "admitted", 50.0, 2.0, 50.0, 5),
        (7, 2, "failed_mc", 300.01, None, None, None),
        (8, 0, "over_cap", 200.0, golden_ratio, None, None),
    ]
    assert [row.encoding for row in rows] == children
    # A new seed for every child: the stream's next draws in [0, 2**31) (the scripted parent
    # draw and mutation take none), so most of them differ from draws over [1, 2**31).
    stream = StableRandom(BASE_SETTINGS["seed"])
    assert [row.seed for row in rows] == [stream.integers(0, 2**31) for _ in range(9)]

    candidates = [(source, kind) for source in (0, 2, 3) for kind in ("direct", "proposal")]
    expected = [
        (2, 300.0, [310.0, 20.0, 300.0, 100.0, 0.0, 5.0], None),
        (6, 50.0, [50.0, 50.0, 45.0, 45.0, 50.0, 50.0], 0),
        (5, 120.0, [30.0, 130.0, 120.0, 120.0, 0.0, 0.0], 1),
    ]
    assert outcome.transfers() == [
        (source, None, child, kind, score, parent_score, int(i == accepted))
        for child, parent_score, scores, accepted in expected
        for i, ((source, kind), score) in enumerate(zip(candidates, scores))
    ]

    pairs_after = outcome.pairs
    assert [p.env_id for p in outcome.poet.state.active] == [3, 4, 5]
    archived = {i: pairs_after[i].archived_iteration for i in range(6)}
    assert archived == {0: 6, 1: 1, 2: 6, 3: None, 4: None, 5: None}
    for env_id in (0, 2):  # archived before the ES steps: no step taken
        assert_optimizer(pairs_after[env_id].optimizer, 6, 0.005, 0.05)
    assert_optimizer(pairs_after[3].optimizer, 7, 0.005 * 0.9999, 0.05 * 0.999)
    first, second = pairs_after[4], pairs_after[5]
    assert (first.encoding, first.parent_id, first.created_iteration) == (c5, 2, 6)
    assert (second.encoding, second.parent_id, second.created_iteration) == (c6, 0, 6)
    assert (first.novelty, second.novelty) == (golden_ratio, 2.0)
    assert (first.seed, second.seed) == (rows[5].seed, rows[6].seed)
    np.testing.assert_array_equal(first.theta, stage.evaluated(("a", "c5", MOVED)))  # not its parent's agent
    np.testing.assert_array_equal(second.theta, agent("a"))
    for child in (first, second):  # a fresh optimizer, then this iteration's ES step
        assert_optimizer(child.optimizer, 1, 0.01 * 0.9999, 0.1 * 0.999)
    assert outcome.poet.state.next_env_id == 6
    assert outcome.scores() == {3: 199.5, 4: 130.0, 5: 50.0}
    assert {p.env_id for p in outcome.record.changed_pairs} == {0, 2, 3, 4, 5}


def test_without_transfer_a_child_keeps_its_parents_agent_and_no_round_runs(
    table: NoiseTable, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``transfer off`` at an iteration that both mutates and transfers (t 4, both intervals 2).

    Active: 0 flat (a, 250) and 1 stump 0-0.4 (b, 210), both eligible.  Children: c0 gap 0-0.8
    of 0 (a scores 120 on it), c1 stump 0.2-0.4 of 1 (b: 60), c2 stump 0-0.8 of 1 (b: 40, fails
    the MC).  Novelty (k 5, mutation steps, against flat and stump 0-0.4): c0 2 and sqrt 8,
    mean (2 + 2 sqrt 2) / 2 = 2.41; c1 sqrt 5 and 1, mean 1.62: c0 ranks first.  With
    max_admitted 2 both are admitted with their parents' own agents and scores: nobody else's
    agent is tried on a child (the stage lists no such evaluation, so one would fail), no
    proposal is made, and no transfer round runs between 0 and 1.
    """
    c0, c1, c2 = GAP, EnvEncoding(stump_height=(0.2, 0.4)), EnvEncoding(stump_height=(0.0, 0.8))
    stage = Stage(
        {FLAT: "flat", STUMP: "stump", c0: "c0", c1: "c1", c2: "c2"},
        {
            ("a", "flat", OWN): 250.0,
            ("b", "stump", OWN): 210.0,
            ("a", "c0", OWN): 120.0,
            ("b", "c1", OWN): 60.0,
            ("b", "c2", OWN): 40.0,
        },
    )
    stand_in_reproduction(monkeypatch, [0, 1, 1], [c0, c1, c2])
    pairs = [pair(0, FLAT, "a"), pair(1, STUMP, "b")]
    settings = {"mutate_interval": 2, "transfer_interval": 2, "max_children": 3, "max_admitted": 2}
    outcome = iterate(table, stage, pairs, 4, transfer="off", **settings)

    rows = outcome.record.children
    fields = ("child", "parent_id", "fate", "parent_score", "transfer_score", "env_id")
    assert [tuple(getattr(row, name) for name in fields) for row in rows] == [
        (0, 0, "admitted", 120.0, 120.0, 2),
        (1, 1, "admitted", 60.0, 60.0, 3),
        (2, 1, "failed_mc", 40.0, None, None),
    ]
    assert rows[0].novelty == pytest.approx(1 + math.sqrt(2))
    assert rows[1].novelty == pytest.approx((1 + math.sqrt(5)) / 2)
    assert outcome.record.transfers == []
    np.testing.assert_array_equal(outcome.pairs[2].theta, agent("a"))
    np.testing.assert_array_equal(outcome.pairs[3].theta, agent("b"))
    # Round trips: eligibility, the screen, the ES steps; nothing after (no transfer round).
    assert outcome.evaluations(1) == [("a", "c0", OWN), ("b", "c1", OWN), ("b", "c2", OWN)]
    assert len(outcome.service.batches) == 3
    assert outcome.scores() == {0: 250.0, 1: 210.0, 2: 120.0, 3: 60.0}


def test_without_an_eligible_parent_no_child_is_made(table: NoiseTable) -> None:
    stage = Stage({FLAT: "flat", STUMP: "stump"}, {("a", "flat", OWN): 199.99, ("b", "stump", OWN): 0.0})
    outcome = iterate(table, stage, [pair(0, FLAT, "a"), pair(1, STUMP, "b")], 3, mutate_interval=3)
    assert outcome.record.children == [] and outcome.poet.state.next_env_id == 2
    assert outcome.evaluations(0) == [("a", "flat", OWN), ("b", "stump", OWN)]  # eligibility only
    assert len(outcome.service.batches) == 2  # then the ES steps


def test_children_of_flat_ground_with_stumps_only(table: NoiseTable) -> None:
    """The real parent draw and mutation: flat ground has one stump child, so the second and
    third are duplicates of the first; it is admitted and capacity 1 archives its parent."""
    stage = Stage(
        {FLAT: "flat", STUMP: "stump"},
        {("a", "flat", OWN): 200.0, ("a", "stump", OWN): 150.0},
    )
    settings = {"mutate_interval": 5, "obstacles": "stump", "max_children": 3, "capacity": 1}
    outcome = iterate(table, stage, [pair(0, FLAT, "a")], 5, **settings)
    rows = outcome.record.children
    assert [(row.fate, row.novelty, row.env_id) for row in rows] == [
        ("admitted", 2.0, 1),  # two stump steps from flat ground: 2 units
        ("duplicate", None, None),
        ("duplicate", None, None),
    ]
    assert {i: p.archived_iteration for i, p in outcome.pairs.items()} == {0: 5, 1: None}
    child = outcome.pairs[1]
    assert (child.encoding, child.seed, child.parent_id) == (STUMP, rows[0].seed, 0)
    np.testing.assert_array_equal(child.theta, agent("a"))
    assert outcome.scores() == {1: 150.0}


def test_staged_rewards_tell_agents_apart() -> None:
    """The stage's own bookkeeping: an agent, its moved parameters, and another agent."""
    moved = agent("b") + 0.3
    assert identify(agent("b")) == ("b", OWN) and identify(moved) == ("b", MOVED)
    with pytest.raises(AssertionError, match="cannot tell agents apart"):
        identify(agent("b") + 4.0)


# ------------------------------------------------------------------ the start and what an iteration reports


def test_the_initial_state_is_one_flat_pair_drawn_from_the_seed() -> None:
    # Seed 2: both draws differ from draws over [1, 2**31), so the range's low end is checked too.
    config = PoetConfig.of(**{**BASE_SETTINGS, "seed": 2})
    state = initial_state(config)
    rng = StableRandom(config.seed)
    theta_seed, env_seed = rng.integers(0, 2**31), rng.integers(0, 2**31)
    assert (state.iteration, state.next_env_id, state.rng_state) == (0, 1, rng.get_state())
    (first,) = state.pairs
    assert (first.env_id, first.encoding, first.seed, first.parent_id, first.created_iteration) == (
        0,
        FLAT,
        env_seed,
        None,
        0,
    )
    assert first.archived_iteration is None
    np.testing.assert_array_equal(first.theta, initial_parameters(theta_seed))


class ReachingService(InstantService):
    """Evaluations of the agents in ``reaching`` reach the course's end; every other rollout does not."""

    def __init__(self, stage: Stage, reaching: set[str]) -> None:
        super().__init__(stage.rewards)
        self.stage, self.reaching = stage, reaching

    def run(self, jobs: Iterable[Job]) -> list[JobResult]:
        results = super().run(list(jobs))
        for job, result in zip(self.batches[-1], results):
            if job.kind == "eval" and self.stage.key(job, self.params[job.params])[0] in self.reaching:
                result.reached_end[:] = True
        return results


def test_an_iteration_reports_its_scores_solved_flags_counts_and_next_state(table: NoiseTable) -> None:
    # a scores SOLVED_SCORE exactly and reaches the end: solved. b scores more without reaching it: not.
    # c is archived: counted, never evaluated.
    stage = Stage(
        {FLAT: "flat", STUMP: "stump", GAP: "gap"},
        {("a", "flat", OWN): SOLVED_SCORE, ("b", "stump", OWN): SOLVED_SCORE + 50.0},
    )
    pairs = [pair(0, FLAT, "a"), pair(1, STUMP, "b"), pair(2, GAP, "c", archived=1)]
    config = PoetConfig.of(**BASE_SETTINGS)
    store = StagedStore(RunState(3, StableRandom(config.seed).get_state(), 3, pairs))
    service = ReachingService(stage, reaching={"a"})
    summaries: list[IterationSummary] = []
    poet = Poet(config, store, service, table, on_iteration=summaries.append)  # type: ignore[arg-type]
    queued_jobs: list[int] = []  # what the commit queue is told (it sizes the verification lag)
    queue = poet.commits.add
    poet.commits.add = lambda record, mark, jobs: (queued_jobs.append(jobs), queue(record, mark, jobs))[1]
    before = time.monotonic()
    poet.driver.step()
    after = time.monotonic()
    (record,) = store.records
    (summary,) = summaries
    assert summary.iteration == 3 and summary.archived == 1 and summary.uncommitted == 0
    assert summary.scores == {0: (SOLVED_SCORE, True), 1: (SOLVED_SCORE + 50.0, False)}
    # Every rollout of the stand-in takes one step: episodes and steps are the rollouts asked for.
    episodes = sum(2 * len(job.offsets) if job.kind == "mirrored" else 1 for job in service.jobs)
    assert episodes == 2 * (BASE_SETTINGS["population"] + 1)
    assert (summary.episodes, summary.env_steps) == (episodes, episodes)
    assert (record.log.episodes, record.log.env_steps) == (episodes, episodes)
    assert queued_jobs == [len(service.jobs)]  # the iteration's jobs, counted from zero
    assert 0.0 <= summary.seconds == record.log.seconds <= after - before
    assert (record.state.iteration, record.state.next_env_id) == (4, 3)
    assert record.state.rng_state == poet.state.rng_state == poet.rng.get_state()
    assert poet.rewinds == 0


class CopyingStore(StagedStore):
    """Hands out a copy of the staged state, as a database would: a rewind finds it unchanged."""

    def load_state(self) -> RunState:
        return copy.deepcopy(self.state)


def test_revoked_results_rewind_to_the_last_commit_and_are_recomputed(table: NoiseTable) -> None:
    stage = Stage({FLAT: "flat"}, {("a", "flat", OWN): 100.0})
    config = PoetConfig.of(**BASE_SETTINGS)
    store = CopyingStore(RunState(3, StableRandom(config.seed).get_state(), 1, [pair(0, FLAT, "a")]))
    service = RevokingOnceService(stage.rewards)
    poet = Poet(config, store, service, table)  # type: ignore[arg-type]
    poet.run(4)
    assert poet.rewinds == 1
    assert [record.iteration for record in store.records] == [3]  # committed once, when recomputed
    # Iteration 3's one round trip ran twice, with the same draws: from the last commit's random state.
    first, again = ([job.offsets.tolist() for job in batch] for batch in service.batches)
    assert first == again and len(first[0]) == BASE_SETTINGS["population"] // 2
