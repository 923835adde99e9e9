"""Whole POET runs through the real service with remote stand-in workers and verification on.

The stand-ins answer instantly with a deterministic function of each job, so POET's
loop, the service, verification and the store run for real in a few seconds.  A
stand-in that adds a tiny bias to every reward must be caught, banned, and undone:
the run's digest must equal the honest run's.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from peers import StandinPool

from coordinator.algorithm.poet import IterationSummary, Poet
from coordinator.config import build_config
from coordinator.service import RolloutService, vouching
from coordinator.storage import RunStore
from poet_zenoh.testing import STANDIN_FINGERPRINT, fake_rewards, free_endpoint
from protocol.credentials import new_secret
from protocol.messages import Job
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions

OPTIONS = SessionOptions(new_secret())
ITERATIONS = 8
SETTINGS = {
    "population": 8,
    "max_steps": 50,
    "capacity": 3,
    "max_children": 6,
    "max_admitted": 2,
    "repro_threshold": -200.0,
    "mc_lower": 60.0,
    "mc_upper": 110.0,
    "mutate_interval": 2,
    "transfer_interval": 2,
    "noise_size": 2**18,
    "seed": 5,
    "snapshot_interval": 3,
}
CONFIG = build_config("default", {}, SETTINGS)


def biased(job: Job) -> np.ndarray:
    """Rewards a hair off the honest ones: invisible in the run's scores, caught bit for bit."""
    return fake_rewards(job) + 1e-9


def sometimes_biased(job: Job) -> np.ndarray:
    """Biased on a tenth of its jobs (by their content, so the same job always alike)."""
    return biased(job) if zlib.crc32(repr(job.fields()).encode()) % 10 == 0 else fake_rewards(job)


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(CONFIG.noise_seed, CONFIG.noise_size, tmp_path_factory.mktemp("noise"))


@contextmanager
def _run(
    tmp_path: Path,
    table: NoiseTable,
    name: str,
    verify: float,
    workers: dict[str, Callable],
    later: dict[str, Callable] | None = None,
) -> Iterator[tuple[str, RolloutService, Poet]]:
    """A run of ``workers`` from its first job, and ``later`` ones from once it committed one."""
    store = RunStore.create(tmp_path / f"{name}.sqlite", CONFIG)
    with RolloutService(
        free_endpoint(),
        table,
        OPTIONS,
        f"poet/verified-{name}",
        verify_fraction=verify,
        fingerprint=STANDIN_FINGERPRINT,
    ) as service:
        fleet = StandinPool(service.listen, service.namespace, OPTIONS)
        try:
            for worker_id, rewards in workers.items():
                fleet.add(rewards=rewards, worker_id=worker_id)
            # Every worker in from the first job: a late one (a loaded machine) might get none.
            assert service.wait_for_workers(len(workers), timeout=60)

            def join_later(summary: IterationSummary) -> None:
                if later and store.last_iteration() is not None and not fleet.joined(later):
                    for worker_id, rewards in later.items():
                        fleet.add(rewards=rewards, worker_id=worker_id)
                    assert service.wait_for_workers(len(workers) + len(later), timeout=60)

            poet = Poet(CONFIG, store, service, table, join_later)
            poet.run(ITERATIONS)
            yield store.state_digest(), service, poet
        finally:
            fleet.close()
            store.close()


@pytest.fixture(scope="module")
def honest_digest(tmp_path_factory: pytest.TempPathFactory, table: NoiseTable) -> str:
    """Two honest remote workers, verification off."""
    directory = tmp_path_factory.mktemp("honest")
    with _run(directory, table, "honest", 0.0, {"h1": fake_rewards, "h2": fake_rewards}) as (digest, _, _):
        return digest


def test_verification_of_honest_workers_changes_nothing(
    tmp_path: Path, table: NoiseTable, honest_digest: str
) -> None:
    with _run(tmp_path, table, "checked", 0.5, {"h1": fake_rewards, "h2": fake_rewards}) as (
        digest,
        service,
        _,
    ):
        assert digest == honest_digest
        assert service.scheduler.counters["checks_submitted"] > 0
        assert not service.registry.banned


def test_a_biased_worker_is_caught_banned_and_its_results_undone(
    tmp_path: Path, table: NoiseTable, honest_digest: str
) -> None:
    workers = {"liar": biased, "h1": fake_rewards, "h2": fake_rewards}
    with _run(tmp_path, table, "biased", 0.5, workers) as (digest, service, poet):
        assert list(service.registry.banned) == ["liar"]
        assert "differs from" in service.registry.banned["liar"].reason
        # Its results void the uncommitted past only if the loop had used them before it was caught
        # (timing decides); each such voiding made the loop go back exactly once.
        assert poet.rewinds == service.revocations
        assert digest == honest_digest


def test_lies_committed_while_the_liar_was_alone_are_undone_once_it_is_caught(
    tmp_path: Path, table: NoiseTable, honest_digest: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Alone, its results cannot be compared and are committed as unverifiable; once honest workers
    join, it is caught, and the run goes back to before its first result (issue 26): not one of
    its results stays, and the run ends as the honest run."""
    monkeypatch.setattr(vouching, "LONE_GRACE_S", 0.2)
    honest = {"h1": fake_rewards, "h2": fake_rewards}
    with _run(tmp_path, table, "lone", 0.5, {"liar": biased}, later=honest) as (digest, service, poet):
        assert list(service.registry.banned) == ["liar"] and poet.rewinds >= 1
        assert service.counters["results_unverifiable"] > 0  # its lies were committed
        assert digest == honest_digest


def test_a_worker_lying_on_a_tenth_of_its_jobs_leaves_no_lie_in_the_run(
    tmp_path: Path, table: NoiseTable, honest_digest: str
) -> None:
    """A lie of it may be vouched for by a later, honest-looking check and committed before another
    lie is caught: once it is banned, every commit from its first result on is recomputed."""
    workers = {"liar": sometimes_biased, "h1": fake_rewards, "h2": fake_rewards}
    with _run(tmp_path, table, "tenth", 0.5, workers) as (digest, service, poet):
        assert list(service.registry.banned) == ["liar"]
        assert digest == honest_digest
