"""The control experiments' rules on hand-worked cases: the direct path, its decisions, its budget.

Each expected value is worked out in the comments from the rules in README's "The paper's
experiments" (and the module docstrings of ``coordinator.experiments``), not by running the code.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import shutil
import sqlite3
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from instant_service import CaughtLateService, InstantService, RevokingOnceService
from poet_command import poet

from analysis.paper.experiment_db import read_experiment
from analysis.paper.report import page
from coordinator.algorithm.environments import normalized_distance
from coordinator.algorithm.es import ESConfig, OptimizerState
from coordinator.algorithm.job_plan import Evaluation
from coordinator.cli import parser
from coordinator.config import PoetConfig
from coordinator.experiments.cli import ExperimentLaunch, rule_for
from coordinator.experiments.direct_path import DirectPath, next_path_env, raisable
from coordinator.experiments.es_alone import EsAlone
from coordinator.experiments.lineage import lineage_budget
from coordinator.experiments.runner import ControlExperiment, new_runs
from coordinator.experiments.status import outcome
from coordinator.experiments.store import (
    ControlRun,
    Definition,
    ExperimentStore,
    PathEnv,
    is_experiment_database,
)
from coordinator.experiments.target import read_run_target
from coordinator.service import Ban
from coordinator.storage import DamagedDatabase, RunStore, WriterLock, encoding_json
from coordinator.storage.reader import RunReader
from protocol.controller import PARAMETER_COUNT
from protocol.encoding import FLAT, EnvEncoding
from protocol.messages import EnvSpec, Job, JobResult
from protocol.noise_table import NoiseTable
from protocol.stable_random import StableRandom

# ------------------------------------------------------------------ the direct path's environments


def test_the_path_to_a_hand_made_target_from_flat_ground() -> None:
    """Target: roughness 0.5, stumps (0.4, 0.6).  StableRandom(7)'s first draws (checked below):
    0.6251 0.8972 0.7757 0.2252 0.3002 0.8736 0.0053 0.8212 0.7971 0.4679 0.3030 0.2784 0.2549.

    1. From flat: coins for roughness and for stumps appearing: 0.6251, 0.8972, both >= 1/2
       (stay): drawn again: 0.7757 stays, 0.2252 < 1/2 raises the stumps: they appear at
       Table 1's (0, 0.4), within the target's (0.4, 0.6) hi.  No roughness step is drawn.
    2. Roughness, stump lo (0 < min(0.4, its hi 0.4)) and hi (0.4 < 0.6) draw: 0.3002 raises
       roughness, 0.8736 keeps lo, 0.0053 raises hi to 0.6; roughness's step is 0.6 x 0.8212.
    3. Roughness (still below 0.5) and lo draw (hi is at the target): 0.7971 keeps roughness,
       0.4679 raises lo by 0.2 to 0.2.
    4. 0.3030 raises roughness by 0.6 x 0.2549 = 0.153, past 0.5: it stops at 0.5; 0.2784
       raises lo to 0.4.  That is the target.
    """
    draws = StableRandom(7)
    premises = [0.6251, 0.8972, 0.7757, 0.2252, 0.3002, 0.8736, 0.0053, 0.8212, 0.7971, 0.4679, 0.3030]
    values = [draws.random() for _ in range(13)]
    assert [round(v, 4) for v in values[:11]] == premises and round(values[12], 4) == 0.2549

    target = EnvEncoding(roughness=0.5, stump_height=(0.4, 0.6))
    rng = StableRandom(7)
    path = [FLAT]
    while path[-1] != target:
        path.append(next_path_env(path[-1], target, rng))
    assert path[1:] == [
        EnvEncoding(stump_height=(0.0, 0.4)),
        EnvEncoding(roughness=0.6 * values[7], stump_height=(0.0, 0.6)),
        EnvEncoding(roughness=0.6 * values[7], stump_height=(0.2, 0.6)),
        target,
    ]
    assert rng.get_state() == draws.get_state()  # exactly those 13 draws


def test_which_parameters_may_rise() -> None:
    stairs = EnvEncoding(step_height=(0.0, 0.4), step_number=1)
    # Only the target's types; a missing type is one parameter (it appears), its ends then rise.
    assert raisable(FLAT, EnvEncoding(gap_width=(0.0, 0.8))) == [("gap_width", "appear")]
    # A lo end at its hi waits for the hi, whatever the target's lo.
    assert raisable(EnvEncoding(stump_height=(0.4, 0.4)), EnvEncoding(stump_height=(0.8, 1.0))) == [
        ("stump_height", "hi")
    ]
    assert raisable(stairs, EnvEncoding(step_height=(0.0, 0.4), step_number=3)) == [("step_number", "value")]
    assert raisable(stairs, stairs) == []
    with pytest.raises(ValueError, match="no parameter"):
        next_path_env(stairs, stairs, StableRandom(0))


def test_an_obstacle_appears_capped_at_the_targets_interval() -> None:
    # Table 1's gap (0, 0.8) is wider than the target's (0, 0.4): it appears at the target's.
    target = EnvEncoding(gap_width=(0.0, 0.4))
    assert next_path_env(FLAT, target, StableRandom(3)) == target


@pytest.mark.parametrize("seed", range(10))
def test_every_path_rises_one_step_at_a_time_to_the_target(seed: int) -> None:
    target = EnvEncoding(roughness=2.3, stump_height=(1.0, 1.6), gap_width=(0.4, 2.0))
    rng, current, steps = StableRandom(seed), FLAT, 0
    while current != target:
        following = next_path_env(current, target, rng)
        before, after, goal = (e.gene_vector() for e in (current, following, target))
        assert (after >= before).all() and (after <= goal).all() and (after != before).any()
        # At most one step each (Table 1: roughness 0.6, stump 0.2, gap 0.4 an end); a type that
        # appears comes at its initial interval (stumps (0, 0.4), gaps (0, 0.8)).
        limits = np.array([0.6, 0.2, 0.2, 0.4, 0.4, 0.2, 0.2, 1.0])
        if current.stump_height is None and following.stump_height is not None:
            limits[1:3] = (0.0, 0.4)
        if current.gap_width is None and following.gap_width is not None:
            limits[3:5] = (0.0, 0.8)
        assert (after - before <= limits + 1e-12).all()
        current, steps = following, steps + 1
    assert steps < 40


# ------------------------------------------------------------------ the rules' decisions

ES = ESConfig(population=8)
TARGET = EnvSpec(EnvEncoding(stump_height=(0.0, 0.4)), 99)


def control_run(path: list[PathEnv]) -> ControlRun:
    worn = OptimizerState(np.ones(PARAMETER_COUNT), np.ones(PARAMETER_COUNT), 7, 0.005, 0.05)
    return ControlRun(
        index=0,
        seed=1,
        path=path,
        theta=np.zeros(PARAMETER_COUNT),
        optimizer=worn,
        rng_state=StableRandom(5).get_state(),
    )


def test_direct_path_moves_on_at_the_threshold_and_counts_only_solved_environments() -> None:
    rule = DirectPath(TARGET, 200.0, ES)
    run = control_run([PathEnv(FLAT, 5, 0)])
    rule.start(run)
    assert (run.closest_encoding, run.closest_distance) == (FLAT, normalized_distance(FLAT, TARGET.encoding))
    rule.after_step(run, 0, Evaluation(199.9, 10, True), StableRandom(1))  # below the threshold: stays
    assert len(run.path) == 1 and run.best_score == 199.9
    # 210 without reaching the end: moves on (the threshold), flat not solved.  The target is one
    # parameter away (stumps appear), so the next env is the target with its own seed 99.
    rule.after_step(run, 1, Evaluation(210.0, 10, False), StableRandom(1))
    assert [(e.encoding, e.seed, e.started_es_step, e.solved_es_step) for e in run.path] == [
        (FLAT, 5, 0, None),
        (TARGET.encoding, 99, 2, None),
    ]
    assert run.optimizer.step == 0 and run.optimizer.learning_rate == ES.learning_rate  # fresh
    assert run.best_score is None and not run.finished
    # On the target 260 without the far end: not solved, and no moving past the target.
    rule.after_step(run, 2, Evaluation(260.0, 10, False), StableRandom(1))
    assert len(run.path) == 2 and not run.finished and run.closest_encoding == FLAT
    rule.after_step(run, 3, Evaluation(230.0, 10, True), StableRandom(1))  # 230 and the end: solved
    assert run.reached_target and run.finished and run.path[1].solved_es_step == 3
    assert (run.closest_encoding, run.closest_distance) == (TARGET.encoding, 0.0)


def test_after_the_budgets_last_step_a_direct_path_run_does_not_move_on() -> None:
    """The agent after the last step is scored (and may count as solved) but starts no new env."""
    rule = DirectPath(TARGET, 200.0, ES)
    run = control_run([PathEnv(FLAT, 5, 0)])
    rule.start(run)
    rule.after_step(run, 7, Evaluation(240.0, 10, True), StableRandom(1), last=True)
    assert len(run.path) == 1 and run.path[0].solved_es_step == 7 and run.closest_encoding == FLAT


def test_a_solved_environment_on_the_way_is_the_closest_one() -> None:
    rule = DirectPath(EnvSpec(EnvEncoding(roughness=1.0), 4), 200.0, ES)
    run = control_run([PathEnv(FLAT, 5, 0)])
    rule.start(run)
    rule.after_step(run, 0, Evaluation(240.0, 10, True), StableRandom(2))  # flat solved, moves on
    middle = run.path[1].encoding
    assert 0.0 < middle.roughness < 1.0
    rule.after_step(run, 1, Evaluation(250.0, 10, True), StableRandom(2))
    assert run.path[1].solved_es_step == 1 and run.closest_encoding == middle
    assert run.closest_distance == pytest.approx((1.0 - middle.roughness) / 8 / 5**0.5)


def test_a_runs_status_line_names_its_closest_environment_by_its_obstacles() -> None:
    run = control_run([PathEnv(FLAT, 5, 0)])
    DirectPath(EnvSpec(EnvEncoding(roughness=1.0), 4), 200.0, ES).start(run)
    assert outcome(run).endswith(
        "target not solved, closest reached flat (distance 0.056), closest solved flat (distance 0.056)"
    )
    run.closest_encoding = EnvEncoding(roughness=0.5, gap_width=(0.4, 0.8))
    assert "closest solved roughness=0.5, gap_width=[0.4, 0.8] (" in outcome(run)
    run.closest_reached_encoding = None  # ES alone has no closest reached: the line leaves it out
    assert "reached" not in outcome(run)


# Flat ground, then stumps appear at Table 1's (0, 0.4), then the only parameter left, the hi end,
# rises 0.2 to the target's 0.6: a path with no choice in it.  Distances to the target (stumps
# over E_Max's 3, over sqrt 5): flat 0.6 / 3 / sqrt 5 = 0.08944, the middle 0.2 / 3 / sqrt 5 = 0.02981.
STUMPS = EnvSpec(EnvEncoding(stump_height=(0.0, 0.6)), 99)
MIDDLE = EnvEncoding(stump_height=(0.0, 0.4))
FLAT_TO_STUMPS, MIDDLE_TO_STUMPS = 0.6 / 3 / 5**0.5, 0.2 / 3 / 5**0.5


def test_a_run_that_reaches_but_does_not_solve_the_next_to_last_environment_reports_it_reached() -> None:
    """Reached (200, the move-on rule) and solved (230 and the far end) are kept apart: the run
    solves flat ground, reaches the middle without solving it, then never reaches the target."""
    rule = DirectPath(STUMPS, 200.0, ES)
    run = control_run([PathEnv(FLAT, 5, 0)])
    rule.start(run)
    assert run.closest_reached_encoding == FLAT
    assert run.closest_reached_distance == pytest.approx(FLAT_TO_STUMPS)
    rule.after_step(run, 0, Evaluation(240.0, 10, True), StableRandom(1))  # flat: solved, reached
    assert run.path[1].encoding == MIDDLE
    rule.after_step(run, 1, Evaluation(210.0, 10, False), StableRandom(1))  # the middle: reached only
    assert run.path[2].env == STUMPS and run.path[1].solved_es_step is None
    rule.after_step(run, 2, Evaluation(150.0, 10, False), StableRandom(1))  # the target: neither
    rule.after_step(run, 3, Evaluation(199.9, 10, True), StableRandom(1), last=True)  # below 200
    assert run.closest_reached_encoding == MIDDLE
    assert run.closest_reached_distance == pytest.approx(MIDDLE_TO_STUMPS)
    assert (run.closest_encoding, run.closest_distance) == (FLAT, pytest.approx(FLAT_TO_STUMPS))
    assert not run.reached_target


def test_a_run_that_scores_200_on_the_target_reached_it_without_solving_it() -> None:
    """The target reached (200) is distance 0 reached, while the run goes on: only solving it ends it."""
    rule = DirectPath(STUMPS, 200.0, ES)
    run = control_run([PathEnv(MIDDLE, 5, 0), PathEnv(STUMPS.encoding, 99, 3)])
    rule.start(run)
    rule.after_step(run, 4, Evaluation(205.0, 10, False), StableRandom(1))
    assert (run.closest_reached_encoding, run.closest_reached_distance) == (STUMPS.encoding, 0.0)
    assert run.closest_encoding == FLAT and not run.reached_target and not run.finished


def test_es_alone_records_the_best_and_whether_the_target_was_solved() -> None:
    rule = EsAlone(TARGET)
    run = control_run([rule.first_env(StableRandom(0))])
    rule.start(run)
    assert run.current.env == TARGET and run.closest_encoding is None
    for step, evaluation in enumerate([Evaluation(-5.0, 3, False), Evaluation(231.0, 9, True)]):
        rule.after_step(run, step, evaluation, StableRandom(0))
    assert run.best_score == 231.0 and run.reached_target and not run.finished  # goes on to its budget
    assert (run.closest_encoding, run.closest_distance) == (TARGET.encoding, 0.0)
    rule.after_step(run, 2, Evaluation(100.0, 9, False), StableRandom(0))
    assert run.best_score == 231.0 and run.reached_target  # solved once stays solved


# ------------------------------------------------------------------ the lineage budget


def _staged_run(path: Path) -> Path:
    """A hand-built run (no rollout behind it), iterations 0-7.

    env 0 flat from 0; env 1 admitted at 2 (child 0: its test's accepted candidate is env 0's
    proposal); env 2 admitted at 4 (child 1: env 0's agent, direct); env 3 admitted at 6 with no
    test recorded (as with --transfer off: its parent 2's agent).  Accepted transfers: onto env 0
    at 3 from env 1; onto env 2 at 5 from env 1's proposal; onto env 1 at 5 from env 0 (the same
    round: env 2 got env 1's agent from before it).  Rejected attempts are decoys.  Env 2 is
    solved at 6 and 7 (240 and 250, with the end), scores 229 at 5 with the end (not solved).
    """
    store = RunStore.create(path, PoetConfig.of(population=8))
    envs = [(0, None, 0), (1, 0, 2), (2, 1, 4), (3, 2, 6)]
    store.db["environments"].insert_all(
        {
            "env_id": env_id,
            "encoding": encoding_json(FLAT),
            "seed": env_id,
            "parent_id": parent,
            "created_iteration": created,
            "archived_iteration": None,
            "novelty": None,
        }
        for env_id, parent, created in envs
    )
    scores = []
    for env_id, _, created in envs:
        for t in range(created, 8):
            solved = env_id == 2 and t >= 6
            score = 240.0 + 10 * (t - 6) if solved else 229.0 if (env_id, t) == (2, 5) else 10.0
            scores.append(
                {
                    "iteration": t,
                    "env_id": env_id,
                    "score": score,
                    "steps": 5,
                    "reached_end": int(solved or score == 229.0),
                }
            )
    store.db["scores"].insert_all(scores)
    children = [(2, 0, 1), (4, 1, 2), (6, 0, 3)]
    store.db["children"].insert_all(
        {
            "iteration": t,
            "child": child,
            "parent_id": envs[env_id][1],
            "encoding": encoding_json(FLAT),
            "seed": env_id,
            "fate": "admitted",
            "env_id": env_id,
        }
        for t, child, env_id in children
    )
    transfers = [
        # (iteration, source, target, child, kind, accepted)
        (2, 0, None, 0, "direct", 0),
        (2, 0, None, 0, "proposal", 1),
        (3, 1, 0, None, "direct", 1),
        (4, 0, None, 1, "direct", 1),
        (4, 0, None, 1, "proposal", 0),
        (5, 0, 2, None, "direct", 0),
        (5, 1, 2, None, "proposal", 1),
        (5, 0, 1, None, "direct", 1),
        (6, 2, 1, None, "direct", 1),  # after env 2's solving agent of iteration 6: not in its line
    ]
    store.db["transfers"].insert_all(
        {
            "iteration": t,
            "attempt": attempt,
            "source_id": source,
            "target_id": target,
            "child": child,
            "kind": kind,
            "score": 0.0,
            "target_score": 0.0,
            "accepted": accepted,
        }
        for attempt, (t, source, target, child, kind, accepted) in enumerate(transfers)
    )
    store.close()
    return path


def test_the_lineage_budget_of_a_staged_run(tmp_path: Path) -> None:
    """Env 2 first solved at 6: its agent came by env 1's proposal at 5 (env 2's own steps
    6..5: none; the proposal: 1).  Env 1's agent before that round's transfers came with its
    admission at 2 (own steps at 2, 3, 4, 5: 4) as env 0's proposal (1).  Env 0's agent at 2:
    no transfer before 2 (the one at 3 is later), random at 0 (steps at 0, 1: 2).  8 in all.

    Env 3, never solved, counts to its latest iteration 7: its own step at 6 (1), then its
    parent 2's agent at 6: 0 + 1 + 4 + 1 + 2 as above.  9 in all.
    """
    with RunReader.open(_staged_run(tmp_path / "run.sqlite")) as run:
        budget = lineage_budget(run, 2)
        assert (budget.es_steps, budget.iteration, budget.solved) == (8, 6, True)
        assert [(link.env_id, link.how, link.own_steps, link.proposal) for link in budget.links] == [
            (2, "transfer", 0, True),
            (1, "admission", 4, True),
            (0, "initial", 2, False),
        ]
        unsolved = lineage_budget(run, 3)
        assert (unsolved.es_steps, unsolved.iteration, unsolved.solved) == (9, 7, False)
        assert [link.source_id for link in unsolved.links] == [2, 1, 0, None]


def test_the_poet_score_a_control_faces_is_that_of_the_agent_that_first_solved_the_target(
    tmp_path: Path,
) -> None:
    """Env 2: first solved at 6 with 240 (250 later); env 3, never solved: its latest, 10."""
    db = tmp_path / "run.sqlite"
    _staged_run(db)
    solved, unsolved = read_run_target(db, 2, with_budget=True), read_run_target(db, 3, with_budget=False)
    assert (solved.poet_score, solved.budget.iteration) == (240.0, 6)
    assert (unsolved.poet_score, unsolved.budget) == (10.0, None)


def test_a_transfer_source_counts_as_it_was_before_its_own_rounds_transfers(tmp_path: Path) -> None:
    """Env 1, never solved, at its latest iteration 7: its agent came from env 2 at 6 (own steps
    7..6: none, direct).  Env 2's agent after its step of 6 (1), which came by env 1's proposal
    at 5 (1): env 1's agent of that round, before the transfer onto env 1 at 5 from env 0 replaced
    it, so from env 1's admission (4, proposal 1) and env 0 (2).  9 in all; env 0's direct
    transfer onto env 1 at 5 is not in the line."""
    with RunReader.open(_staged_run(tmp_path / "run.sqlite")) as run:
        budget = lineage_budget(run, 1)
        assert (budget.es_steps, budget.iteration, budget.solved) == (9, 7, False)
        assert [(link.env_id, link.how, link.own_steps, link.proposal) for link in budget.links] == [
            (1, "transfer", 0, False),
            (2, "transfer", 1, True),
            (1, "admission", 4, True),
            (0, "initial", 2, False),
        ]


# ------------------------------------------------------------------ the rounds, in process


def agent_rewards(job: Job, theta: np.ndarray) -> np.ndarray:
    """Rewards that depend on the agent and the job: a step moves the next evaluation."""
    if job.kind == "eval":
        return np.array([float(theta[:3].sum()) * 10.0])
    plus = np.sin(job.offsets.astype(np.float64) + theta[0]) * 50.0
    return np.stack([plus, -plus], axis=1).reshape(-1)


class SolvingService(InstantService):
    """Every evaluation scores 250 and reaches the far end: every environment is solved at once."""

    def run(self, jobs: Sequence[Job]) -> list[JobResult]:
        results = super().run(jobs)
        for job, result in zip(jobs, results):
            if job.kind == "eval":
                result.rewards[:] = 250.0
                result.reached_end[:] = True
        return results


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(0, 2**18, tmp_path_factory.mktemp("noise"))


ROUGH_GAPS = EnvSpec(EnvEncoding(roughness=0.9, gap_width=(0.0, 0.8)), 3)


def run_experiment(
    path: Path,
    table: NoiseTable,
    service: InstantService,
    kind: str = "es-alone",
    runs: int = 2,
    target: EnvSpec = ROUGH_GAPS,
) -> tuple[ControlExperiment, dict[str, list[tuple]]]:
    config = PoetConfig.of(population=8, max_steps=50, noise_size=2**18)
    definition = Definition(kind, target, None, None, None, 4 if kind == "es-alone" else 50, runs, config)
    rule = rule_for(definition)
    store = ExperimentStore.create(path, definition, new_runs(definition, rule), WriterLock.acquire(path))
    try:
        experiment = ControlExperiment(definition, rule, store, service, table)  # type: ignore[arg-type]
        experiment.run()
        tables = {name: list(store.db.execute(f"SELECT * FROM {name} ORDER BY 1, 2")) for name in TABLES}
    finally:
        store.close()
    return experiment, tables


TABLES = ("control_runs", "control_scores", "path_envs", "run_state")


def test_a_run_does_not_depend_on_the_runs_it_shares_its_rounds_with(
    tmp_path: Path, table: NoiseTable
) -> None:
    _, alone = run_experiment(tmp_path / "one.sqlite", table, InstantService(agent_rewards), runs=1)
    _, shared = run_experiment(tmp_path / "two.sqlite", table, InstantService(agent_rewards), runs=2)
    for name in ("control_runs", "control_scores", "run_state"):
        assert alone[name] == [row for row in shared[name] if row[0] == 0], name
    scores = shared["control_scores"]
    assert [row[3] for row in scores if row[0] == 0] != [row[3] for row in scores if row[0] == 1]
    # budget 4: the agents before each of the 4 steps and the one after the last, each moved
    assert [row[1] for row in scores if row[0] == 0] == [0, 1, 2, 3, 4]
    assert len({row[3] for row in scores if row[0] == 0}) == 5


def test_revoked_results_send_the_rounds_back_and_end_as_an_honest_experiment(
    tmp_path: Path, table: NoiseTable
) -> None:
    _, honest = run_experiment(tmp_path / "honest.sqlite", table, InstantService(agent_rewards))
    revoking = RevokingOnceService(agent_rewards)
    experiment, revoked = run_experiment(tmp_path / "revoked.sqlite", table, revoking)
    assert experiment.rewinds == 1 and revoked == honest


def test_a_liar_caught_after_its_rounds_were_committed_is_undone_in_both_kinds(
    tmp_path: Path, table: NoiseTable
) -> None:
    """Its results from the 2nd round on were committed; banned at the 4th, the rounds from its first
    one on are undone (the start's checkpoint kept), and the experiment ends as the honest one."""
    for kind in ("es-alone", "direct-path"):
        _, honest = run_experiment(
            tmp_path / f"honest-{kind}.sqlite", table, InstantService(agent_rewards), kind
        )
        caught = CaughtLateService(agent_rewards, 2, 4)
        experiment, undone = run_experiment(tmp_path / f"caught-{kind}.sqlite", table, caught, kind)
        assert caught.lied_in == {2, 3} and experiment.rewinds == 1
        assert undone == honest, kind


def test_a_direct_path_run_that_solves_everything_walks_straight_to_the_target(
    tmp_path: Path, table: NoiseTable
) -> None:
    """Each step solves its environment (250, the far end), so every step moves on, and the step
    on the target ends the run: as many ES steps as environments on the path, each solved the
    step it started, the target's own seed at the end, distance 0."""
    _, tables = run_experiment(tmp_path / "dp.sqlite", table, SolvingService(agent_rewards), "direct-path", 1)
    paths = tables["path_envs"]
    ((_, _, es_steps, finished, best, final, closest, distance, _, reached_distance, reached),) = tables[
        "control_runs"
    ]
    assert (es_steps, finished, reached, distance, reached_distance) == (len(paths), 1, 1, 0.0, 0.0)
    assert (best, final) == (250.0, 250.0) and EnvEncoding.from_dict(json.loads(closest)).gap_width == (
        0.0,
        0.8,
    )
    assert [(row[1], row[4], row[5]) for row in paths] == [(i, i, i) for i in range(len(paths))]
    assert json.loads(paths[0][2])["roughness"] == 0.0 and paths[-1][3] == 3
    assert [row[2] for row in tables["control_scores"]] == list(range(len(paths)))


def reaching_rewards(job: Job, theta: np.ndarray) -> np.ndarray:
    """Evaluations score 210 (never the far end) everywhere but on ``STUMPS``, where they score 150:
    every environment before the target is reached at once and none is solved."""
    if job.kind == "eval":
        return np.array([150.0 if job.env == STUMPS else 210.0])
    return agent_rewards(job, theta)


@pytest.fixture(scope="module")
def reaching(tmp_path_factory: pytest.TempPathFactory, table: NoiseTable) -> Path:
    """One direct-path run towards ``STUMPS`` that reaches flat ground and the middle, solving nothing,
    and spends its budget (50) on the target (each test works on a copy)."""
    db = tmp_path_factory.mktemp("reaching") / "dp.sqlite"
    run_experiment(db, table, InstantService(reaching_rewards), "direct-path", 1, STUMPS)
    return db


def reaching_experiment(reaching: Path, folder: Path) -> Path:
    return Path(shutil.copy(reaching, folder / "dp.sqlite"))


def as_version_1(path: Path) -> Path:
    """``path`` as the first release wrote it: no reached columns, schema version 1."""
    with contextlib.closing(sqlite3.connect(path)) as conn:
        conn.execute("ALTER TABLE control_runs DROP COLUMN closest_reached_encoding")
        conn.execute("ALTER TABLE control_runs DROP COLUMN closest_reached_distance")
        conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
        conn.commit()
    return path


def _reached(path: Path) -> list[tuple]:
    with contextlib.closing(sqlite3.connect(path)) as conn:
        return list(
            conn.execute(
                "SELECT closest_reached_encoding, closest_reached_distance, closest_encoding, "
                "closest_distance, reached_target, es_steps FROM control_runs"
            )
        )


# What the reaching run records: the middle reached (0.02981), flat ground its closest solved (0.08944).
REACHING = (encoding_json(MIDDLE), MIDDLE_TO_STUMPS, encoding_json(FLAT), FLAT_TO_STUMPS, 0, 50)


def test_a_direct_path_experiment_records_the_closest_reached_and_the_closest_solved(reaching: Path) -> None:
    assert _reached(reaching) == [pytest.approx(REACHING)]


def test_the_report_measures_from_the_closest_environment_reached_and_shows_the_closest_solved(
    tmp_path: Path, reaching: Path
) -> None:
    """The paper's Figures 6 and 7: a run that reached the environment before the target (0.030
    from it) is 0.030 away, not flat ground's 0.089, which is its closest solved."""
    text = page([], [read_experiment(reaching)], tmp_path)
    (row,) = re.findall(r"<tr><td>dp.sqlite</td>(.*?)</tr>", text)
    cells = re.findall(r"<td[^>]*>(.*?)</td>", row)
    assert cells[-2:] == ["0.030 (sd -, 0.030-0.030, n = 1)", "0.089 (sd -, 0.089-0.089, n = 1)"]


def test_a_version_1_experiment_reads_with_its_reached_environment_worked_out_from_its_scores(
    tmp_path: Path, reaching: Path
) -> None:
    """Read-only (``poet status``, the report) a version 1 file is read as it is, not changed."""
    db = as_version_1(reaching_experiment(reaching, tmp_path))
    store = ExperimentStore.open(db, readonly=True)
    try:
        (run,) = store.read()[1]
    finally:
        store.close()
    assert (run.closest_reached_encoding, run.closest_reached_distance) == (
        MIDDLE,
        pytest.approx(MIDDLE_TO_STUMPS),
    )
    assert (run.closest_encoding, run.closest_distance) == (FLAT, pytest.approx(FLAT_TO_STUMPS))
    with contextlib.closing(sqlite3.connect(db)) as conn:
        assert conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("1",)
    assert not list(tmp_path.glob("*.backup"))


def test_a_version_1_experiment_is_upgraded_when_the_command_goes_on_with_it(
    tmp_path: Path, reaching: Path
) -> None:
    """A backup copy of the old file first, then the columns, filled as the run would have filled them."""
    db = as_version_1(reaching_experiment(reaching, tmp_path))
    store = ExperimentStore.open(db, lock=WriterLock.acquire(db))
    try:
        (run,) = store.load_runs(store.definition())
    finally:
        store.close()
    assert run.closest_reached_encoding == MIDDLE
    assert _reached(db) == [pytest.approx(REACHING)]
    (backup,) = tmp_path.glob("*.backup")
    assert backup.name == "dp.sqlite.schema-1.backup"
    with contextlib.closing(sqlite3.connect(db)) as conn, contextlib.closing(sqlite3.connect(backup)) as old:
        assert conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("2",)
        assert old.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("1",)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (
            "UPDATE control_scores SET env_index = 7 WHERE es_step = 1",
            "control_scores row (0, 1) is on env_index 7, which run 0 has no row of in path_envs",
        ),
        (
            "UPDATE meta SET value = '3' WHERE key = 'schema_version'",
            "schema version 3 was written by a newer release",
        ),
    ],
    ids=["a score on no environment", "a newer release's file"],
)
def test_an_experiment_that_cannot_be_read_is_refused_in_one_line(
    tmp_path: Path, reaching: Path, damage: str, message: str
) -> None:
    db = reaching_experiment(reaching, tmp_path)
    with contextlib.closing(sqlite3.connect(as_version_1(db))) as conn:
        conn.execute(damage)
        conn.commit()
    code, out, err = poet("status", "--db", db)
    assert code == 2 and out == "" and err.count("\n") == 1 and message in err, err


def test_a_direct_path_run_without_its_environments_is_damaged(tmp_path: Path, table: NoiseTable) -> None:
    """Not a run to go on from the target: a direct-path run's path is part of its state."""
    db = tmp_path / "dp.sqlite"
    run_experiment(db, table, SolvingService(agent_rewards), "direct-path", 1)
    with sqlite3.connect(db) as conn:
        conn.execute("DELETE FROM path_envs")
    conn.close()
    store = ExperimentStore.open(db, readonly=True)
    try:
        with pytest.raises(DamagedDatabase, match="direct-path run 0 has no row in path_envs"):
            store.load_runs(store.definition())
    finally:
        store.close()


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (
            "UPDATE run_state SET theta = x'00' WHERE run_index = 1",
            "run_state.theta of the row with run_index 1 fails its checksum",
        ),
        ("DELETE FROM run_state WHERE run_index = 1", "run 1 has no row in run_state"),
    ],
)
def test_an_experiment_does_not_go_on_from_a_damaged_agent(
    tmp_path: Path, table: NoiseTable, damage: str, message: str
) -> None:
    db = tmp_path / "es.sqlite"
    run_experiment(db, table, InstantService(agent_rewards))
    with sqlite3.connect(db) as conn:
        conn.execute(damage)
    conn.close()
    store = ExperimentStore.open(db, readonly=True)
    try:
        with pytest.raises(DamagedDatabase, match=re.escape(message)):
            store.load_runs(store.definition())
    finally:
        store.close()


def test_a_new_database_whose_first_write_fails_is_not_left_behind(tmp_path: Path) -> None:
    """Whatever fails the first transaction (here a value SQLite's integers cannot hold), the
    half-made file is removed: it would block the next start as "not an experiment database"."""
    db = tmp_path / "es.sqlite"
    definition = Definition("es-alone", TARGET, None, None, None, 2**70, 1, PoetConfig())
    with pytest.raises(OverflowError):
        ExperimentStore.create(db, definition, [], WriterLock.acquire(db))
    assert sorted(path.name for path in tmp_path.iterdir() if path.name.startswith("es.sqlite")) in (
        [],
        ["es.sqlite.lock"],
    )
    definition = dataclasses.replace(definition, budget_es_steps=4)
    ExperimentStore.create(db, definition, [], WriterLock.acquire(db)).close()
    assert is_experiment_database(db)


def test_an_experiment_keeps_its_banned_workers_for_a_restart(tmp_path: Path, table: NoiseTable) -> None:
    """Bans are written to the experiment's database and read back by the next command, which
    hands them to its service (as a POET run's are)."""
    db = tmp_path / "es.sqlite"
    run_experiment(db, table, InstantService(agent_rewards))
    ban = {"worker_id": "liar-1", "host": "h", "reason": "a checked result differed", "at": 1.0}
    store = ExperimentStore.open(db, lock=WriterLock.acquire(db))
    try:
        store.record_bans([ban])
    finally:
        store.close()
    launch = ExperimentLaunch()
    launch.read(parser().parse_args(["--db", str(db), "--experiment", "es-alone"]))
    assert launch.bans == (Ban(**ban),)
