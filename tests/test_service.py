"""The rollout service over Zenoh on loopback, with stand-in workers."""

from __future__ import annotations

import _thread
import logging
import random
import threading
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh

from benchmarks.loopback import free_endpoint
from benchmarks.standin_worker import fake_rewards, run_standin
from coordinator.job_plan import JobPlan
from coordinator.service import RolloutService, ServiceError
from protocol import keys
from protocol.encoding import EnvEncoding
from protocol.messages import (
    Hello,
    HelloReply,
    JobBatch,
    JobResult,
    ParamsReply,
    ParamsRequest,
    RunInfo,
    WorkRequest,
    decode,
    encode,
)
from protocol.noise_table import NoiseTable
from protocol.transport import client_config

NS = "poet/test-service"
ENV = EnvEncoding.from_dict({"stump_height": [0.2, 0.4]})


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(seed=1, size=2**18, cache_dir=tmp_path_factory.mktemp("noise"))


@pytest.fixture
def service(table: NoiseTable) -> Iterator[RolloutService]:
    with RolloutService(free_endpoint(), table, namespace=NS, lease_s=30) as svc:
        yield svc


class Standins:
    """Stand-in worker threads, stopped and joined at the end of the test."""

    def __init__(self, service: RolloutService) -> None:
        self.service = service
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []

    def add(self, count: int = 1, want: int = 4) -> None:
        for _ in range(count):
            thread = threading.Thread(target=run_standin, args=(self.service.listen, NS, self.stop, want))
            thread.start()
            self.threads.append(thread)

    def close(self) -> None:
        self.stop.set()
        self.service.close()  # answers the stand-ins' held polls at once
        for thread in self.threads:
            thread.join(timeout=15)


@pytest.fixture
def standins(service: RolloutService) -> Iterator[Standins]:
    pool = Standins(service)
    yield pool
    pool.close()


def _plan(service: RolloutService) -> tuple[JobPlan, int, int]:
    from protocol.messages import EnvSpec

    plan = JobPlan(service, pairs_per_job=3)
    mirrored = plan.mirrored(np.zeros(2804), 0.1, np.arange(50, dtype=np.int64) * 7, EnvSpec(ENV, 3), 100)
    evaluation = plan.evaluate(np.ones(2804), EnvSpec(ENV, 11), 100)
    return plan, mirrored, evaluation


def _expected_returns() -> np.ndarray:
    plus = np.sin(np.arange(50) * 7.0) * 100.0
    return np.stack([plus, -plus], axis=1)


def test_jobs_run_and_come_back_in_order(service: RolloutService, standins: Standins) -> None:
    standins.add(3)
    plan, mirrored, evaluation = _plan(service)
    plan.run()
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())
    assert plan.evaluation(evaluation).reward == 11 % 97 + 32
    assert service.scheduler.counters["results_accepted"] == 18


def _client(service: RolloutService) -> zenoh.Session:
    return zenoh.open(client_config(service.listen))


def _ask(session: zenoh.Session, key: str, payload: bytes | None, timeout: float = 5.0):
    replies = list(session.get(key, payload=payload, timeout=timeout))
    return replies[0] if replies else None


def _hello(session: zenoh.Session, service: RolloutService, worker_id: str, **changes) -> HelloReply:
    info = decode(_ask(session, keys.info_key(NS), None).ok.payload.to_bytes(), RunInfo)
    fields = {"package": service.package, "noise_checksum": info.noise_checksum, "processes": 1, **changes}
    reply = _ask(session, keys.hello_key(NS), encode(Hello(worker_id, **fields)))
    return decode(reply.ok.payload.to_bytes(), HelloReply)


def test_hello_refused_when_checksum_or_version_differs(service: RolloutService) -> None:
    with _client(service) as session:
        refused = _hello(session, service, "w-bad-table", noise_checksum="0" * 64)
        assert not refused.accepted and "noise table checksum" in refused.reason
        refused = _hello(session, service, "w-old", protocol=99)
        assert not refused.accepted and "protocol version: worker 99" in refused.reason
        refused = _hello(session, service, "w-other", package="0.0.1")
        assert not refused.accepted and "package version: worker 0.0.1" in refused.reason
        assert _hello(session, service, "w-good").accepted
    assert service.counters["hellos_refused"] == 3


def test_lost_worker_jobs_are_rerun_elsewhere_with_the_same_outcome(
    service: RolloutService, standins: Standins
) -> None:
    plan, mirrored, _ = _plan(service)
    runner = threading.Thread(target=plan.run)
    runner.start()
    with _client(service) as session:  # a worker that takes jobs and dies without answering
        epoch = _hello(session, service, "w-doomed").epoch
        token = session.liveliness().declare_token(keys.worker_token_key(NS, "w-doomed"))
        reply = _ask(session, keys.work_key(NS), encode(WorkRequest("w-doomed", epoch, 10)))
        taken = decode(reply.ok.payload.to_bytes(), JobBatch).jobs
        assert len(taken) == 10
        del token
    standins.add(2)
    runner.join(timeout=30)
    assert not runner.is_alive()
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())
    assert service.scheduler.counters["jobs_requeued_worker_lost"] == 10


def test_waiting_workers_get_equally_wide_shares(service: RolloutService, standins: Standins) -> None:
    plan, mirrored, _ = _plan(service)  # 18 jobs, 101 rollouts: 16 jobs of 6, one of 4, one of 1
    runner = threading.Thread(target=plan.run)
    with _client(service) as session:
        tokens, taken = [], []
        for name in ("w-a", "w-b"):
            epoch = _hello(session, service, name).epoch
            tokens.append(session.liveliness().declare_token(keys.worker_token_key(NS, name)))
        runner.start()
        for name in ("w-a", "w-b"):  # both want everything; the first one's poll waits for the jobs
            reply = _ask(session, keys.work_key(NS), encode(WorkRequest(name, epoch, 64)))
            taken.append(sum(job.rollouts for job in decode(reply.ok.payload.to_bytes(), JobBatch).jobs))
        # At most half of the 101 each: the second worker's batch is as wide as the first's.
        assert taken == [48, 48]
        for token in tokens:
            token.undeclare()
    standins.add(2)
    runner.join(timeout=30)
    assert not runner.is_alive()
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())


def test_stale_and_unknown_results_are_ignored_and_counted(service: RolloutService) -> None:
    result = JobResult(12345, np.zeros(2), np.zeros(2, np.int32), np.zeros(2, bool), 0.0)
    with _client(service) as session:
        stale = decode(
            _ask(
                session, keys.work_key(NS), encode(WorkRequest("w", "old-epoch", 0, (result,)))
            ).ok.payload.to_bytes()
        )
        assert "stale epoch" in stale.refused
        epoch = _hello(session, service, "w-known").epoch
        _ask(session, keys.work_key(NS), encode(WorkRequest("w-known", epoch, 0, (result,))))
    assert service.counters["results_stale_epoch"] == 1
    assert service.scheduler.counters["results_unknown"] == 1


def test_params_are_served_by_hash(service: RolloutService) -> None:
    params = np.random.default_rng(0).normal(size=2804)
    name = service.add_params(params)
    with _client(service) as session:
        reply = decode(_ask(session, keys.params_key(NS), encode(ParamsRequest(name))).ok.payload.to_bytes())
        np.testing.assert_array_equal(reply.values, params)
        service.release_params(name)
        reply = decode(_ask(session, keys.params_key(NS), encode(ParamsRequest(name))).ok.payload.to_bytes())
        assert isinstance(reply, ParamsReply) and reply.values is None and "unknown" in reply.reason


def _mutations(valid: bytes, rng: random.Random) -> Iterator[bytes]:
    yield b""
    yield b"\xc1"
    yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
    for _ in range(20 if valid else 0):
        data = bytearray(valid)
        for _ in range(rng.randrange(1, 6)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        yield bytes(data)
    yield valid[: len(valid) // 2]
    yield msgpack.packb(
        {"v": 1, "type": "work", "worker_id": "x", "epoch": "e", "want": 10**9, "results": []}
    )
    yield msgpack.packb([1, 2, 3])
    yield msgpack.packb({"v": 1, "type": "work", "worker_id": 5, "epoch": None, "want": -1, "results": "no"})


def test_fuzzed_messages_leave_the_service_running_and_results_unchanged(
    service: RolloutService, standins: Standins, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.CRITICAL, logger="poet.service")
    rng = random.Random(1234)
    result = JobResult(0, np.zeros(2), np.zeros(2, np.int32), np.zeros(2, bool), 0.0)
    valid = {
        keys.info_key(NS): b"",
        keys.hello_key(NS): encode(Hello("fuzz", service.package, service.table.checksum, 1)),
        keys.work_key(NS): encode(WorkRequest("fuzz", service.epoch, 2, (result,))),
        keys.params_key(NS): encode(ParamsRequest("ab" * 16)),
    }
    nan_result = msgpack.packb(
        {
            "v": 1,
            "type": "work",
            "worker_id": "fuzz",
            "epoch": service.epoch,
            "want": 0,
            "results": [
                {
                    "id": 0,
                    "rewards": np.array([np.nan, 1.0]).tobytes(),
                    "steps": b"\x01\0\0\0\x01\0\0\0",
                    "reached_end": b"\0\0",
                    "elapsed": 0.0,
                }
            ],
        }
    )
    with _client(service) as session:
        _ask(session, keys.work_key(NS), nan_result, timeout=2)
        for key, message in valid.items():
            for payload in _mutations(message, rng):
                _ask(session, key, payload, timeout=2)
    assert service._thread.is_alive()
    assert service.counters["rejected_work"] > 10 and service.counters["dispatcher_errors"] == 0
    standins.add(2)
    plan, mirrored, evaluation = _plan(service)
    plan.run()
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())


def test_no_workers_means_waiting_and_saying_so(
    service: RolloutService, standins: Standins, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="poet.service")
    plan, mirrored, _ = _plan(service)
    runner = threading.Thread(target=plan.run)
    runner.start()
    deadline = time.monotonic() + 10
    while "waiting for workers: 0 connected" not in caplog.text and time.monotonic() < deadline:
        runner.join(timeout=0.05)
    assert "waiting for workers: 0 connected" in caplog.text and service.listen in caplog.text
    assert runner.is_alive()
    standins.add(1)
    runner.join(timeout=30)
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())


def test_an_interrupted_run_withdraws_its_jobs(service: RolloutService) -> None:
    """Ctrl-C while jobs are out: they leave the queue instead of waiting for workers."""
    plan, _, _ = _plan(service)

    def interrupt_once_queued() -> None:
        deadline = time.monotonic() + 10
        while not service.scheduler.pending and time.monotonic() < deadline:
            time.sleep(0.01)  # polling the condition, not timing the test
        _thread.interrupt_main()

    threading.Thread(target=interrupt_once_queued, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        plan.run()
    deadline = time.monotonic() + 10
    while service.scheduler.pending and time.monotonic() < deadline:
        time.sleep(0.01)
    assert service.scheduler.pending == 0 and service.scheduler.leased == 0


def test_listen_endpoint_taken_or_malformed(service: RolloutService, table: NoiseTable) -> None:
    with pytest.raises(ServiceError, match="cannot listen on"):
        RolloutService(service.listen, table, namespace=NS).start()
    with pytest.raises(ServiceError, match="not of the form"):
        RolloutService("tcp/127.0.0.1:99999", table, namespace=NS).start()


def test_fake_rewards_are_deterministic() -> None:
    from protocol.messages import EnvSpec, Job

    job = Job(1, "mirrored", "h", EnvSpec(ENV, 0), 10, 0.1, np.array([3, 4]))
    np.testing.assert_array_equal(fake_rewards(job), fake_rewards(job))


def test_a_worker_computing_episodes_differently_is_refused(service: RolloutService) -> None:
    with _client(service) as session:
        assert _hello(session, service, "w-first", fingerprint="a" * 32).accepted
        refused = _hello(session, service, "w-other-cpu", fingerprint="b" * 32)
        assert not refused.accepted and "rollout fingerprint: worker bbbb" in refused.reason
        assert _hello(session, service, "w-same", fingerprint="a" * 32).accepted
