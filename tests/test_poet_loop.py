"""POET's loop in process on an instant stand-in service: which proposal each transfer test makes.

A child's transfer test (EVALUATE_CANDIDATES inside MUTATE_ENVS) proposes a plain gradient
step, ``theta + lr * (gradient - l2 * theta)`` with the child's fresh settings; a main-loop
transfer proposes an Adam step with the target's own optimizer state.  The stand-in service
keeps every job and the parameters it names, so the test can recompute each proposal from
the rollouts the loop asked for and find it among the evaluations the loop submitted.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence

import numpy as np
import pytest
from instant_service import CaughtLateService, InstantService, job_rewards

from coordinator.algorithm.es import es_gradient, propose
from coordinator.algorithm.poet import Poet
from coordinator.config import build_config
from coordinator.storage import RunStore
from poet_zenoh.testing import fake_rewards
from protocol.encoding import EnvEncoding
from protocol.messages import EnvSpec, Job, params_hash
from protocol.noise_table import NoiseTable

# Every child passes the MC (stand-in scores are 32-128) and every agent may reproduce; a
# reproduction at every iteration, transfers at even ones.
CONFIG = build_config(
    "default",
    {},
    {
        "population": 8,
        "max_steps": 50,
        "capacity": 3,
        "max_children": 4,
        "repro_threshold": 0.0,
        "mc_lower": 0.0,
        "mc_upper": 200.0,
        "mutate_interval": 1,
        "transfer_interval": 2,
        "noise_size": 2**18,
        "seed": 1,
    },
)
ITERATIONS = 3


def mirrored_requests(jobs: Sequence[Job]) -> Iterator[tuple[EnvSpec, str, float, np.ndarray, np.ndarray]]:
    """(env, params, sigma, offsets, returns) of each mirrored request: its consecutive jobs."""
    group: list[Job] = []
    for job in [*jobs, None]:
        if group and (
            job is None or (job.kind, job.env, job.params) != ("mirrored", group[0].env, group[0].params)
        ):
            offsets = np.concatenate([j.offsets for j in group])
            returns = np.concatenate([fake_rewards(j) for j in group]).reshape(-1, 2)
            yield group[0].env, group[0].params, group[0].sigma, offsets, returns
            group = []
        if job is not None and job.kind == "mirrored":
            group.append(job)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Poet, InstantService, RunStore]]:
    root = tmp_path_factory.mktemp("loop")
    table = NoiseTable.open(CONFIG.noise_seed, CONFIG.noise_size, root / "noise")
    store = RunStore.create(root / "run.sqlite", CONFIG)
    service = InstantService()
    poet = Poet(CONFIG, store, service, table)  # type: ignore[arg-type]
    poet.run(ITERATIONS)
    yield poet, service, store
    store.close()


def evaluated(service: InstantService, env: EnvSpec) -> set[str]:
    return {job.params for job in service.jobs if job.kind == "eval" and job.env == env}


def test_a_childs_transfer_test_proposes_a_plain_gradient_step(run) -> None:
    poet, service, store = run
    tested = {
        EnvSpec(EnvEncoding.from_dict(json.loads(row["encoding"])), row["seed"])
        for row in store.db.query("SELECT encoding, seed FROM children WHERE transfer_score IS NOT NULL")
    }
    assert len(tested) >= 2, "the run must test children at two reproductions"
    # A test's first round trip: every source on the child, direct and mirrored (an admitted
    # child's own ES steps later run on the same env, in rounds with the other pairs' jobs).
    tests = [batch for batch in service.batches if {job.env for job in batch} <= tested]
    es, checked = poet.es, 0
    for env, name, sigma, offsets, returns in mirrored_requests([job for batch in tests for job in batch]):
        theta = service.params[name]
        assert sigma == es.sigma  # the child's fresh settings
        gradient = es_gradient(offsets, returns, sigma, poet.table)
        expected = theta + es.learning_rate * (gradient - es.l2_coeff * theta)
        assert params_hash(expected) in evaluated(service, env)
        checked += 1
    assert checked >= 3  # one source at the first reproduction, two at the second


def test_a_main_loop_transfer_proposes_an_adam_step_with_the_targets_state(run) -> None:
    poet, service, _ = run
    # No transfer was accepted (stand-in scores do not depend on the agent), so each pair's
    # final state is the one its last transfer round (iteration 2, after its ES step) used.
    active = {EnvSpec(pair.encoding, pair.seed): pair for pair in poet.state.active}
    assert len(active) >= 2
    adam_found = 0
    for env, name, _, offsets, returns in mirrored_requests(service.jobs):
        if env not in active:
            continue
        theta, state = service.params[name], active[env].optimizer
        plain = theta + state.learning_rate * (
            es_gradient(offsets, returns, state.sigma, poet.table) - poet.es.l2_coeff * theta
        )
        assert params_hash(plain) not in evaluated(service, env)
        adam = propose(theta, state, offsets, returns, poet.table, poet.es)
        adam_found += params_hash(adam) in evaluated(service, env)
    assert adam_found == len(active) * (len(active) - 1)


def test_a_liar_caught_after_its_lies_were_committed_is_undone_to_before_its_first_result(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """Its results of iteration 1 on were vouched for and committed; banned in iteration 3, all of
    them go (the commits from its first one on), and the run ends as the honest run."""
    root = tmp_path_factory.mktemp("caught")
    table = NoiseTable.open(CONFIG.noise_seed, CONFIG.noise_size, root / "noise")
    digests = {}
    for name, service in (("honest", InstantService()), ("caught", CaughtLateService(job_rewards, 4, 12))):
        store = RunStore.create(root / f"{name}.sqlite", CONFIG)
        poet = Poet(CONFIG, store, service, table)  # type: ignore[arg-type]
        poet.run(5)
        digests[name] = store.state_digest()
        if name == "caught":
            assert service.lied_in and poet.rewinds == 1
            assert store.db.execute("SELECT COUNT(*) FROM contributors").fetchone()[0] == 0  # none left
        store.close()
    assert digests["caught"] == digests["honest"]
