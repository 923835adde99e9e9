"""A small ES run on the real walker through the coordinator and real worker processes.

The outcome must be the same bit for bit with 1 worker, with 2 workers, and with 2
workers one of which is SIGKILLed in the middle, while it holds jobs, and replaced later by
a new one; the jobs it held must have been re-queued when it went, not after their leases.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest
import zenoh

from coordinator.algorithm.es import ESConfig, es_update, fresh_state
from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import RolloutService
from poet_zenoh.testing import free_endpoint
from protocol.controller import initial_parameters
from protocol.credentials import SECRET_ENV_VAR, new_secret
from protocol.encoding import EnvEncoding
from protocol.messages import EnvSpec, ParamsRequest, decode, params_hash
from protocol.noise_table import NoiseTable, draw_offsets
from protocol.stable_random import StableRandom
from protocol.transport import SessionOptions
from worker.rollouts.rollout import rollout_fingerprint

ENV = EnvSpec(EnvEncoding.from_dict({"stump_height": [0.2, 0.5], "roughness": 0.5}), 5)
ES = ESConfig(population=16)
STEPS = 6
MAX_STEPS = 80
SECRET = new_secret()


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


def _worker(service: RolloutService, cache: Path) -> subprocess.Popen:
    command = [
        sys.executable,
        "-m",
        "worker",
        "--connect",
        service.listen,
        "--processes",
        "1",
        "--namespace",
        service.namespace,
        "--cache-dir",
        str(cache),
    ]
    env = {**os.environ, SECRET_ENV_VAR: SECRET}  # remote workers: verification checks their results
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)


def _wait_for(condition: Callable[[], bool], timeout: float) -> None:
    """Poll a condition until it holds (fails the test after ``timeout`` seconds)."""
    deadline = time.monotonic() + timeout
    pause = threading.Event()
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        pause.wait(0.02)


def _es_run(service: RolloutService, table: NoiseTable, between_steps: Callable[[int], None]) -> list[str]:
    """ES steps on one environment; the hash of theta after every step."""
    rng = StableRandom(21)
    theta, state = initial_parameters(8), fresh_state(ES)
    hashes = []
    for step in range(STEPS):
        plan = JobPlan(service, pairs_per_job=2)
        offsets = draw_offsets(rng, ES.pairs, table.size)
        handle = plan.mirrored(theta, state.sigma, offsets, ENV, MAX_STEPS)
        plan.run()
        theta, state = es_update(theta, state, offsets, plan.returns(handle), table, ES)
        hashes.append(params_hash(theta))
        between_steps(step)
    return hashes


class CatchesAWorker(RolloutService):
    """The service, except that once ``armed`` it leaves the next params request unanswered.

    The worker that sent it is then known to hold a leased job (it wants that job's parameters)
    and to have nothing in flight (it waits for the reply): killed now, it surely takes jobs
    with it, which the service must re-queue as soon as its liveliness token goes.
    """

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.armed, self.caught = threading.Event(), threading.Event()
        self.victim = ""
        self._unanswered: zenoh.Query | None = None

    def _serve_params(self, query: zenoh.Query) -> None:
        if self.armed.is_set() and not self.caught.is_set():
            self.victim = decode(query.payload.to_bytes(), ParamsRequest).worker_id
            self._unanswered = query
            self.caught.set()
            return
        super()._serve_params(query)

    def let_go(self) -> None:
        """Drop the unanswered query (its sender is dead by then)."""
        if self._unanswered is not None:
            self._unanswered.drop()
            self._unanswered = None

    def close(self) -> None:
        self.let_go()
        super().close()


def _worker_process(worker_id: str, programs: list[subprocess.Popen]) -> psutil.Process:
    """The worker process behind an id (``host-pid-random``, worker.client.new_worker_id), which
    must be the child of one of the worker programs this test started."""
    process = psutil.Process(int(worker_id.rsplit("-", 2)[1]))
    assert process.ppid() in {program.pid for program in programs}, (worker_id, process)
    return process


def _with_workers(
    cache: Path,
    count: int,
    between_steps: Callable[[int, RolloutService, list], None],
    service_class: type[RolloutService] = RolloutService,
):
    table = NoiseTable.open(seed=2, size=2**18, cache_dir=cache)
    namespace = f"poet/es-{os.getpid()}-{count}"
    # Half of the jobs checked on the other worker: the checks must run (their parameters kept
    # after the plan that needed them ended) and change nothing.
    options = SessionOptions(SECRET)
    reference = rollout_fingerprint()  # the workers run on this machine, as remote ones
    with service_class(
        free_endpoint(), table, options, namespace, verify_fraction=0.5, fingerprint=reference
    ) as service:
        workers = [_worker(service, cache) for _ in range(count)]
        try:
            return _es_run(service, table, lambda step: between_steps(step, service, workers)), service
        finally:
            for proc in workers:
                proc.send_signal(signal.SIGTERM)
            for proc in workers:
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


@pytest.fixture(scope="module")
def one_worker(cache: Path) -> list[str]:
    hashes, _ = _with_workers(cache, 1, lambda *_: None)
    return hashes


def test_two_workers_give_the_same_run(one_worker: list[str], cache: Path) -> None:
    hashes, service = _with_workers(cache, 2, lambda *_: None)
    assert hashes == one_worker
    counters = service.counters
    assert counters["results_check"] > 0 and counters["jobs_failed"] == 0 and not service.registry.banned
    assert len(set(one_worker)) == STEPS  # theta moved at every step


def test_a_killed_and_replaced_worker_changes_nothing(one_worker: list[str], cache: Path) -> None:
    killed = threading.Event()
    seen: dict[str, object] = {}

    def kill_then_replace(step: int, service: CatchesAWorker, workers: list) -> None:
        if step == 1:  # the next step's first params request: its sender is SIGKILLed, holding jobs

            def kill_when_caught() -> None:
                if not service.caught.wait(timeout=60):
                    return
                process = _worker_process(service.victim, workers)
                seen["held"] = service.scheduler.held_by(service.victim)
                process.kill()
                process.wait(timeout=10)
                service.let_go()
                killed.set()

            service.armed.set()
            threading.Thread(target=kill_when_caught, daemon=True).start()
        if step == 3:  # the replacement joins before the next step's jobs go out
            _wait_for(killed.is_set, timeout=60)
            seen["counters"] = service.counters  # before anyone else leaves
            workers.append(_worker(service, cache))
            _wait_for(lambda: service.counters["workers_joined"] >= 3, timeout=60)

    hashes, service = _with_workers(cache, 2, kill_then_replace, CatchesAWorker)
    assert killed.is_set()
    assert hashes == one_worker
    held_jobs, _ = seen["held"]
    counters = seen["counters"]
    assert held_jobs >= 1  # the job whose parameters it asked for, at least
    assert counters["jobs_requeued_worker_lost"] == held_jobs and counters["workers_left"] == 1
    assert counters["leases_expired"] == 0  # re-queued when it went, not when its leases ran out
    assert service.counters["workers_joined"] >= 3
