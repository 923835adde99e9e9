"""The rollout service over Zenoh on loopback, with stand-in workers."""

from __future__ import annotations

import _thread
import logging
import math
import random
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import msgpack
import numpy as np
import pytest
from peers import Peer, StandinPool

from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import RolloutService, ServiceError
from poet_zenoh.testing import STANDIN_FINGERPRINT, fake_rewards, free_endpoint
from protocol import keys
from protocol.credentials import new_secret
from protocol.encoding import EnvEncoding
from protocol.messages import (
    PROTOCOL_VERSION,
    Hello,
    HelloReply,
    Job,
    JobBatch,
    JobResult,
    ParamsReply,
    ParamsRequest,
    ResultBatch,
    WorkRequest,
    decode,
    encode,
)
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions

NS = "poet/test-service"
ENV = EnvEncoding.from_dict({"stump_height": [0.2, 0.4]})
OPTIONS = SessionOptions(new_secret())


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(seed=1, size=2**18, cache_dir=tmp_path_factory.mktemp("noise"))


@pytest.fixture
def service(table: NoiseTable) -> Iterator[RolloutService]:
    with RolloutService(
        free_endpoint(), table, OPTIONS, namespace=NS, lease_s=30, fingerprint=STANDIN_FINGERPRINT
    ) as svc:
        yield svc


@pytest.fixture
def standins(service: RolloutService) -> Iterator[StandinPool]:
    pool = StandinPool(service.listen, NS, OPTIONS, service)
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


def test_jobs_run_and_come_back_in_order(service: RolloutService, standins: StandinPool) -> None:
    standins.add(3)
    plan, mirrored, evaluation = _plan(service)
    plan.run()
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())
    assert plan.evaluation(evaluation).reward == 11 % 97 + 32
    assert service.scheduler.counters["results_accepted"] == 18


def _peer(service: RolloutService) -> Peer:
    return Peer(service.listen, OPTIONS, NS)


def test_hello_refused_when_checksum_or_version_differs(service: RolloutService) -> None:
    with _peer(service) as peer:
        refused = peer.hello("w-bad-table", service.package, noise_checksum="0" * 64)
        assert not refused.accepted and refused.final and "noise table checksum" in refused.reason
        assert service.table.checksum not in refused.reason  # says what differs, not what is expected
        refused = peer.hello("w-old", service.package, protocol=99)
        assert not refused.accepted and "protocol version: worker 99" in refused.reason
        refused = peer.hello("w-other", "0.0.1")
        assert not refused.accepted and "package version: worker 0.0.1" in refused.reason
        assert peer.hello("w-good", service.package).accepted
    assert service.counters["hello_refused_mismatch"] == 3


def test_lost_worker_jobs_are_rerun_elsewhere_with_the_same_outcome(
    service: RolloutService, standins: StandinPool
) -> None:
    plan, mirrored, _ = _plan(service)
    runner = threading.Thread(target=plan.run)
    runner.start()
    with _peer(service) as peer:  # a worker that takes jobs and dies without answering
        hello = peer.hello("w-doomed", service.package)
        taken = peer.work("w-doomed", hello, 10).jobs
        assert len(taken) == 10
        peer.drop_token("w-doomed")
    standins.add(2)
    runner.join(timeout=30)
    assert not runner.is_alive()
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())
    assert service.scheduler.counters["jobs_requeued_worker_lost"] == 10


def test_waiting_workers_get_equally_wide_shares(service: RolloutService, standins: StandinPool) -> None:
    plan, mirrored, _ = _plan(service)  # 18 jobs, 101 rollouts: 16 jobs of 6, one of 4, one of 1
    runner = threading.Thread(target=plan.run)
    with _peer(service) as peer:
        hellos = {name: peer.hello(name, service.package) for name in ("w-a", "w-b")}
        runner.start()
        taken = []
        for name, hello in hellos.items():  # both want everything; the first one's poll waits for the jobs
            taken.append(sum(job.rollouts for job in peer.work(name, hello, 64).jobs))
        # At most half of the 101 each: the second worker's batch is as wide as the first's.
        assert taken == [48, 48]
        for name in hellos:
            peer.drop_token(name)
    standins.add(2)
    runner.join(timeout=30)
    assert not runner.is_alive()
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())


def test_stale_unknown_and_surplus_results_are_dropped_and_counted(
    service: RolloutService, standins: StandinPool
) -> None:
    plan, mirrored, _ = _plan(service)
    runner = threading.Thread(target=plan.run)
    runner.start()
    result = JobResult(12345, np.zeros(2), np.zeros(2, np.int32), np.zeros(2, bool), 0.0)
    with _peer(service) as peer:
        hello = peer.hello("w-known", service.package)
        (job,) = peer.work("w-known", hello, 1).jobs
        assert job.job_id >= 2**20  # a wire id: no hint of the scheduler's own numbering
        stale = peer.work("w-known", hello, 0, (result,), epoch="old-epoch")
        assert "stale epoch" in stale.refused
        peer.work("w-known", hello, 0, (result,))  # an id it was never given; its real job goes back
        surplus = peer.work("w-known", hello, 0, (result, result))  # it holds nothing now
        assert isinstance(surplus, str) and "2 answers for the 0 jobs this worker holds" in surplus
        peer.drop_token("w-known")
    standins.add(2)
    runner.join(timeout=30)
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())
    counters = service.counters
    assert counters["work_refused_stale_epoch"] == 1 and counters["results_dropped_unknown"] == 1
    assert counters["rejected_work"] == 1 and counters["jobs_requeued_reply_lost"] == 1


def test_params_are_served_by_hash(service: RolloutService) -> None:
    params = np.random.default_rng(0).normal(size=2804)
    name = service.add_params(params)
    with _peer(service) as peer:
        hello = peer.hello("w-params", service.package)
        reply = decode(peer.params("w-params", hello, name).ok.payload.to_bytes())
        np.testing.assert_array_equal(reply.values, params)
        service.release_params(name)
        reply = decode(peer.params("w-params", hello, name).ok.payload.to_bytes())
        assert isinstance(reply, ParamsReply) and reply.values is None and "unknown" in reply.reason
        refused = peer.params("w-params", HelloReply(True, "", hello.epoch, session="0" * 32), name)
        assert refused.ok is None and "session key" in refused.err.payload.to_bytes().decode()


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
        {"v": 2, "type": "work", "worker_id": "x", "epoch": "e", "want": 10**9, "session": "0"}
    )
    yield msgpack.packb([1, 2, 3])
    yield msgpack.packb({"v": 2, "type": "results", "results": "no", "failures": [1]})


def _answers(jobs: Sequence[Job]) -> dict[str, Any]:
    """The wire map of a results batch answering ``jobs`` as the stand-ins would."""
    results = tuple(_answer(job) for job in jobs)
    return {"v": PROTOCOL_VERSION, "type": "results", **ResultBatch(results).fields()}


def _answer(job: Job) -> JobResult:
    """A stand-in's correct result for ``job``."""
    count = job.rollouts
    return JobResult(job.job_id, fake_rewards(job), np.ones(count, np.int32), np.zeros(count, bool), 0.5)


def _first_result(**changes: object) -> Callable[[dict[str, Any]], None]:
    return lambda wire: wire["results"][0].update(changes)


# One bad field in the results of the two jobs the sender holds (6 rollouts each), and the
# refusal naming it ({size}: the message's length).  The allowance is 4096 + 320 per job + 32
# per rollout held: 5120 bytes.
LIVE_JOB_SPOILERS = [
    pytest.param(
        _first_result(rewards=np.full(6, np.nan).tobytes()),
        "results.results[0].rewards: non-finite reward",
        id="nan-rewards",
    ),
    pytest.param(
        _first_result(rewards=bytes(47)),
        "results.results[0].rewards: 47 bytes is not a whole number of <f8 values",
        id="ragged-rewards",
    ),
    pytest.param(
        _first_result(steps=np.ones(5, "<i4").tobytes()),
        "results.results[0].steps: expected 6 values, got 5",
        id="steps-count",
    ),
    pytest.param(
        _first_result(steps=np.array([1, 1, -1, 1, 1, 1], "<i4").tobytes()),
        "results.results[0].steps: negative step count",
        id="negative-steps",
    ),
    pytest.param(
        _first_result(reached_end=bytes([0, 0, 0, 2, 0, 0])),
        "results.results[0].reached_end: flags must be 0 or 1",
        id="reached-end-flag",
    ),
    pytest.param(
        _first_result(elapsed=math.nan),
        "results.results[0].elapsed: must be finite, got nan",
        id="elapsed-nan",
    ),
    pytest.param(_first_result(id="7"), "results.results[0].id: expected int, got str", id="id-text"),
    pytest.param(
        lambda wire: wire["failures"].append({"id": 1, "reason": "r" * 201}),
        "results.failures[0].reason: longer than 200 characters",
        id="failure-reason",
    ),
    pytest.param(
        lambda wire: wire["failures"].append({"id": 1, "reason": "one answer too many"}),
        "results: 3 answers for the 2 jobs this worker holds",
        id="more-answers-than-jobs",
    ),
    pytest.param(
        _first_result(rewards=np.zeros(700).tobytes()),
        "message: {size} bytes, more than the 5120 allowed",
        id="over-the-allowance",
    ),
]


def test_bad_results_for_live_jobs_are_refused_naming_the_field_and_keep_the_leases(
    service: RolloutService, standins: StandinPool
) -> None:
    """Results for jobs the sender really holds reach every check (results for jobs it does not
    hold are refused before): each bad field is refused by name, the jobs stay leased to it, and
    nothing of it is taken; its correct answers then are."""
    plan, mirrored, _ = _plan(service)
    runner = threading.Thread(target=plan.run)
    runner.start()
    with _peer(service) as peer:
        hello = peer.hello("live", service.package)
        jobs = peer.work("live", hello, 2).jobs
        assert [job.rollouts for job in jobs] == [6, 6]
        header = encode(WorkRequest("live", hello.epoch, 0, hello.session))
        for spoiler in LIVE_JOB_SPOILERS:
            change, message = spoiler.values
            wire = _answers(jobs)
            change(wire)
            data = msgpack.packb(wire, use_bin_type=True)
            reply = peer.ask(keys.work_key(NS), data, header)
            refusal = reply.err.payload.to_bytes().decode() if reply.err is not None else None
            assert refusal == message.format(size=len(data)), spoiler.id
            assert service.scheduler.held_by("live") == (2, 12), spoiler.id
        counters = service.counters
        assert counters["rejected_work"] == len(LIVE_JOB_SPOILERS) and counters["results_accepted"] == 0
        reply = peer.ask(keys.work_key(NS), msgpack.packb(_answers(jobs), use_bin_type=True), header)
        assert decode(reply.ok.payload.to_bytes(), JobBatch).jobs == ()
        assert service.counters["results_accepted"] == 2 and service.scheduler.held_by("live") == (0, 0)
    standins.add(2)
    runner.join(timeout=30)
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())
    assert service.counters["results_accepted"] == 18  # every job once: the 2 answered above, 16 more


def test_fuzzed_messages_leave_the_service_running_and_results_unchanged(
    service: RolloutService, standins: StandinPool, caplog: pytest.LogCaptureFixture
) -> None:
    """Random damage to every message, sent while the fuzzing worker holds live jobs (so results
    are read against its leases, not refused for holding nothing), and a results batch that
    answers only a job it does not hold (damage can then never pass for a real result)."""
    caplog.set_level(logging.CRITICAL, logger="poet.service")
    rng = random.Random(1234)
    result = JobResult(0, np.zeros(2), np.zeros(2, np.int32), np.zeros(2, bool), 0.0)
    nan_result = msgpack.packb(
        {
            "v": 2,
            "type": "results",
            "failures": [],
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
    plan, mirrored, evaluation = _plan(service)
    runner = threading.Thread(target=plan.run)
    runner.start()
    with _peer(service) as peer:
        hello = peer.hello("fuzz", service.package)
        assert len(peer.work("fuzz", hello, 3).jobs) == 3
        header = encode(WorkRequest("fuzz", hello.epoch, 0, hello.session))
        results = encode(ResultBatch((result,)))
        peer.ask(keys.work_key(NS), nan_result, header, timeout=2)
        assert service.scheduler.held_by("fuzz")[0] == 3  # refused whole: its leases stand
        cases = [
            (keys.info_key(NS), b"", None),
            (keys.hello_key(NS), encode(Hello("fuzz2", service.package, service.table.checksum)), None),
            (keys.work_key(NS), header, results),  # the request header fuzzed, then the results
            (keys.work_key(NS), results, header),
            (keys.params_key(NS), encode(ParamsRequest("ab" * 16, "fuzz", hello.session)), None),
        ]
        for key, message, other in cases:
            for mutated in _mutations(message, rng):
                if key == keys.work_key(NS) and message is header:
                    peer.ask(key, other, mutated, timeout=2)
                else:
                    peer.ask(key, mutated, other, timeout=2)
    assert service._thread.is_alive()
    assert service.counters["rejected_work"] > 20 and service.counters["dispatcher_errors"] == 0
    assert service.counters["rejected_hello"] > 10 and service.counters["rejected_params"] > 10
    standins.add(2)
    runner.join(timeout=30)
    np.testing.assert_array_equal(plan.returns(mirrored), _expected_returns())
    assert plan.evaluation(evaluation).reward == 11 % 97 + 32
    assert service.counters["results_accepted"] == 18  # none from the fuzzer


def test_no_workers_means_waiting_and_saying_so(
    service: RolloutService, standins: StandinPool, caplog: pytest.LogCaptureFixture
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


@pytest.fixture
def ctrl_c_raises() -> Iterator[None]:
    """Python's own SIGINT handler, which ``interrupt_main`` needs.

    A shell starts a background job (``pytest &``) with SIGINT ignored, and then
    ``interrupt_main`` does nothing: the test would wait for workers forever.
    """
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.usefixtures("ctrl_c_raises")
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
        RolloutService(service.listen, table, OPTIONS, namespace=NS).start()
    with pytest.raises(ServiceError, match="not of the form"):
        RolloutService("tcp/127.0.0.1:99999", table, OPTIONS, namespace=NS).start()


def test_fake_rewards_are_a_function_of_the_job() -> None:
    """The stand-in's rewards, which these tests' expected returns assume: 100 sin(offset) and its
    negation per mirrored pair; an evaluation scores its env seed mod 97 plus its params' length."""
    from protocol.messages import EnvSpec, Job

    mirrored = Job(1, "mirrored", "h", EnvSpec(ENV, 0), 10, 0.1, np.array([3, 4]))
    plus_3, plus_4 = 100 * math.sin(3.0), 100 * math.sin(4.0)
    # NumPy's sin may differ from libm's in the last bit on some CPUs.
    np.testing.assert_allclose(fake_rewards(mirrored), [plus_3, -plus_3, plus_4, -plus_4], rtol=1e-15)
    assert fake_rewards(Job(2, "eval", "ab" * 16, EnvSpec(ENV, 200), 10)).tolist() == [200 % 97 + 32]


def test_hundreds_of_sessions_are_admitted(service: RolloutService) -> None:
    """400 workers, each its own Zenoh session: with Zenoh's shared memory on, the router took a
    counter of one fixed segment per session and refused every session after about 350."""
    peers: list[Peer] = []
    try:
        for _ in range(400):
            peers.append(Peer(service.listen, OPTIONS, NS))  # raises once the router refuses sessions
        replies = [peer.hello(f"w{i}", service.package) for i, peer in enumerate(peers)]
        assert all(reply.accepted for reply in replies) and service.worker_count == 400
    finally:
        for peer in peers:
            peer.close()


def test_waiting_for_workers_ends_when_they_are_admitted(service: RolloutService) -> None:
    assert service.wait_for_workers(1, timeout=0.05) is False  # nobody came
    with Peer(service.listen, OPTIONS, NS) as peer:
        assert peer.hello("w0", service.package).accepted
        assert service.wait_for_workers(1, timeout=30)
