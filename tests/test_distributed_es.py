"""A small ES run on the real walker through the coordinator and real worker processes.

The outcome must be the same bit for bit with 1 worker, with 2 workers, and with 2
workers one of which is SIGKILLed in the middle and replaced later by a new one.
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

import pytest

from benchmarks.loopback import free_endpoint
from coordinator.es import ESConfig, es_update, fresh_state
from coordinator.job_plan import JobPlan
from coordinator.service import RolloutService
from protocol.controller import initial_parameters
from protocol.credentials import SECRET_ENV_VAR, new_secret
from protocol.encoding import EnvEncoding
from protocol.messages import EnvSpec, params_hash
from protocol.noise_table import NoiseTable, draw_offsets
from protocol.stable_random import StableRandom
from protocol.transport import SessionOptions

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


def _with_workers(cache: Path, count: int, between_steps: Callable[[int, RolloutService, list], None]):
    table = NoiseTable.open(seed=2, size=2**18, cache_dir=cache)
    namespace = f"poet/es-{os.getpid()}-{count}"
    # Half of the jobs checked on the other worker: the checks must run (their parameters kept
    # after the plan that needed them ended) and change nothing.
    options = SessionOptions(SECRET)
    with RolloutService(free_endpoint(), table, options, namespace, verify_fraction=0.5) as service:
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
    killed, step_two_over = threading.Event(), threading.Event()

    def kill_then_replace(step: int, service: RolloutService, workers: list) -> None:
        if step == 1:  # SIGKILL one worker while the next step's jobs are running

            def kill_soon() -> None:
                while service.scheduler.leased == 0 and not step_two_over.is_set():
                    killed.wait(0.01)
                workers[0].kill()
                killed.set()

            threading.Thread(target=kill_soon, daemon=True).start()
        if step == 2:
            step_two_over.set()
        if step == 3:  # the replacement joins before the next step's jobs go out
            _wait_for(killed.is_set, timeout=60)
            workers.append(_worker(service, cache))
            _wait_for(lambda: service.counters["workers_joined"] >= 3, timeout=60)

    hashes, service = _with_workers(cache, 2, kill_then_replace)
    assert killed.is_set()
    assert hashes == one_worker
    assert service.counters["workers_joined"] >= 3
