"""A run under a flood of queries from a peer holding the run's secret (issue 26's second attack).

Stand-in workers in other processes take 2 ms a rollout; a flooder process sends hellos
of made-up workers as fast as it can, and a genuine worker says hello meanwhile.  Before
the intake's bounded inboxes, such a flood queued every hello on the dispatcher: the run
crawled (a fifth of its rate, and less) and a new worker waited seconds.  The rate is
asserted as a ratio against the quiet run of the same test, well below what
``python -m benchmarks.flood`` measures, so that a loaded machine cannot fail it.
"""

from __future__ import annotations

import functools
import multiprocessing
import time
from collections.abc import Iterator

import numpy as np
import pytest

from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import RolloutService
from poet_zenoh.testing import (
    STANDIN_FINGERPRINT,
    flood,
    free_endpoint,
    run_sessions,
    slow_rewards,
    time_to_admission,
)
from protocol.credentials import new_secret
from protocol.encoding import FLAT
from protocol.messages import EnvSpec
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions

OPTIONS = SessionOptions(new_secret())
PLANS = 12
MIN_RATIO = 0.5  # the benchmark's goal is 0.9: this only catches a run that crawls
ADMISSION_S = 5.0


@pytest.fixture
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RolloutService]:
    table = NoiseTable.open(seed=0, size=2**16, cache_dir=tmp_path_factory.mktemp("noise"))
    context = multiprocessing.get_context("spawn")
    stop = context.Event()
    with RolloutService(
        free_endpoint(),
        table,
        OPTIONS,
        "poet/test-flood",
        verify_fraction=0.0,
        fingerprint=STANDIN_FINGERPRINT,
    ) as svc:
        rewards = functools.partial(slow_rewards, 0.002)
        standins = context.Process(
            target=run_sessions, args=(svc.listen, svc.namespace, OPTIONS, 2, 8, stop, rewards)
        )
        standins.start()
        try:
            assert svc.wait_for_workers(2, timeout=60)
            yield svc
        finally:
            stop.set()
            svc.close()  # their held polls end at once: they see the stop
            standins.join(timeout=15)
            if standins.is_alive():
                standins.kill()


def seconds_for_plans(service: RolloutService, count: int) -> float:
    theta, start = np.zeros(2804), time.perf_counter()
    for _ in range(count):
        plan = JobPlan(service)
        for i in range(64):
            plan.evaluate(theta, EnvSpec(FLAT, i), 10)
        plan.run()
    return time.perf_counter() - start


def test_a_flood_neither_stalls_the_run_nor_keeps_a_new_worker_out(service: RolloutService) -> None:
    seconds_for_plans(service, 2)  # warm-up
    quiet = seconds_for_plans(service, PLANS)
    context = multiprocessing.get_context("spawn")
    stop, sent, admitted = context.Event(), context.Queue(), context.Queue()
    target = (service.listen, service.namespace, OPTIONS)
    # Hellos alone, and at full priority: the hardest flood for the dispatcher, and for the cores.
    flooder = context.Process(target=flood, args=(*target, 1e6, ("hello",), stop, sent, 0))
    genuine = context.Process(target=time_to_admission, args=(*target, admitted))
    flooder.start()
    try:
        deadline = time.monotonic() + 30
        while service.counters["hello_refused_no_token"] < 100 and time.monotonic() < deadline:
            time.sleep(0.05)  # polling a condition: the flood is under way
        genuine.start()
        flooded = seconds_for_plans(service, PLANS)
        admission = admitted.get(timeout=30)
    finally:
        stop.set()
        for proc in (flooder, genuine):
            proc.join(timeout=15)
            if proc.is_alive():
                proc.kill()
    assert sent.get(timeout=5) > 100
    assert quiet / flooded >= MIN_RATIO, f"quiet {quiet:.2f} s, flooded {flooded:.2f} s for {PLANS} plans"
    assert admission < ADMISSION_S
