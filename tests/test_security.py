"""Attacks on the rollout service, on loopback: each refused or dropped, the results unchanged.

Every test runs a real ``RolloutService`` with the run's secret; the attacker is a
hand-driven Zenoh client (``peers.Peer``) doing what a worker would, or what it should
not; honest stand-in workers then finish the work and the results must be exactly
those of an undisturbed run.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from peers import Peer, StandinPool

from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import RolloutService, ServiceError
from poet_zenoh.testing import STANDIN_FINGERPRINT, free_endpoint, make_certificates
from protocol import keys
from protocol.credentials import new_secret, reply_proof
from protocol.encoding import EnvEncoding
from protocol.messages import (
    MAX_RESULTS_BYTES,
    EnvSpec,
    Hello,
    HelloReply,
    JobBatch,
    JobResult,
    ResultBatch,
    WorkRequest,
    decode,
    encode,
)
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions, TlsFiles, client_config

NS = "poet/test-security"
ENV = EnvSpec(EnvEncoding.from_dict({"gap_width": [0.5, 1.0]}), 4)
SECRET = new_secret()
OPTIONS = SessionOptions(SECRET)


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(seed=1, size=2**18, cache_dir=tmp_path_factory.mktemp("noise"))


@pytest.fixture
def service(table: NoiseTable) -> Iterator[RolloutService]:
    with RolloutService(
        free_endpoint(), table, OPTIONS, NS, lease_s=30, max_workers=32, fingerprint=STANDIN_FINGERPRINT
    ) as svc:
        yield svc


class Honest(StandinPool):
    """Honest stand-in workers and a plan they run; ``finish`` checks its results."""

    def __init__(self, service: RolloutService) -> None:
        super().__init__(service.listen, NS, OPTIONS, service)
        self.plan = JobPlan(service, pairs_per_job=2)
        self.handle = self.plan.mirrored(np.zeros(2804), 0.1, np.arange(20, dtype=np.int64) * 3, ENV, 50)
        self.runner = threading.Thread(target=self.plan.run)

    def start_plan(self) -> None:
        if not self.runner.is_alive() and self.runner.ident is None:
            self.runner.start()

    def finish(self) -> None:
        """The plan completes with exactly the honest results."""
        self.start_plan()
        if not self.threads:
            self.add(2)
        self.runner.join(timeout=60)
        assert not self.runner.is_alive()
        plus = np.sin(np.arange(20) * 3.0) * 100.0
        np.testing.assert_array_equal(self.plan.returns(self.handle), np.stack([plus, -plus], axis=1))


@pytest.fixture
def honest(service: RolloutService) -> Iterator[Honest]:
    workers = Honest(service)
    yield workers
    workers.close()


def _peer(service: RolloutService, options: SessionOptions = OPTIONS) -> Peer:
    return Peer(service.listen, options, NS)


def _forged(job_id: int, rollouts: int) -> JobResult:
    return JobResult(
        job_id, np.full(rollouts, 31337.0), np.ones(rollouts, np.int32), np.zeros(rollouts, bool), 0.0
    )


def test_no_session_opens_without_the_secret(service: RolloutService, honest: Honest) -> None:
    for options in (SessionOptions(None), SessionOptions(new_secret())):
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(service.listen, options))
    honest.finish()


def test_an_authenticated_client_can_neither_answer_for_the_coordinator_nor_listen_in(
    service: RolloutService, honest: Honest
) -> None:
    calls: list[str] = []
    with _peer(service) as rogue, _peer(service) as victim:
        rogue.session.declare_queryable(keys.hello_key(NS), lambda q: calls.append("hello"))
        for key in (keys.info_key(NS), keys.work_key(NS), keys.params_key(NS)):  # a second coordinator
            rogue.session.declare_queryable(key, lambda q: calls.append("coordinator"))
        rogue.session.declare_subscriber(f"{NS}/**", lambda s: calls.append("subscriber"))
        rogue.session.liveliness().declare_subscriber(f"{NS}/**", lambda s: calls.append("liveliness"))
        honest.start_plan()
        honest.add(2)
        reply = victim.hello("victim", service.package)
        assert reply.accepted and reply.proof == reply_proof(SECRET, *reply.proof_fields("ab" * 16))
        victim.session.put(keys.work_key(NS), b"31337")  # reaches nobody: no put is routed
        honest.finish()
        assert [str(r.ok.key_expr) for r in rogue.session.liveliness().get(f"{NS}/**") if r.ok] == []
    assert calls == []


def test_results_count_only_from_the_lease_holder_with_its_session_key(
    service: RolloutService, honest: Honest
) -> None:
    honest.start_plan()
    with _peer(service) as holder, _peer(service) as thief:
        held = holder.hello("holder", service.package)
        jobs = holder.work("holder", held, 3).jobs
        assert jobs
        forged = tuple(_forged(job.job_id, job.rollouts) for job in jobs)
        refused = thief.work("holder", held, 0, forged, session="0" * 32)  # the holder's id, not its key
        assert "wrong session key" in refused.refused
        refused = thief.work("stranger", held, 0, forged)  # never said hello
        assert "unknown worker" in refused.refused
        stolen = thief.hello("thief", service.package)
        surplus = thief.work("thief", stolen, 0, forged)  # its own identity, another worker's jobs
        assert isinstance(surplus, str) and "for the 0 jobs this worker holds" in surplus
        (own,) = thief.work("thief", stolen, 1).jobs  # holding a job of its own, it tries again
        thief.work("thief", stolen, 0, forged[:1])  # the holder's ids mean nothing from the thief
        takeover = thief.hello("holder", service.package, token=False)  # its id, not its session key
        assert not takeover.accepted and "belongs to a connected worker" in takeover.reason
        holder.drop_token("holder")  # the holder vanishes: its jobs go to honest workers
        thief.drop_token("thief")
        honest.finish()
    counters = service.counters
    assert counters["work_refused_bad_session_key"] == 1 and counters["work_refused_unknown_worker"] == 1
    assert counters["rejected_work"] == 1 and counters["results_dropped_unknown"] == 1
    assert counters["hello_refused_id_taken"] == 1 and own.job_id not in {job.job_id for job in jobs}


def test_oversize_results_are_refused_before_they_are_decoded(
    service: RolloutService, honest: Honest
) -> None:
    with _peer(service) as peer:
        hello = peer.hello("big", service.package)
        request = WorkRequest("big", hello.epoch, 0, hello.session)
        huge = b"\x00" * (MAX_RESULTS_BYTES + 1)
        assert "more than" in peer.ask(keys.work_key(NS), huge, request).err.payload.to_bytes().decode()
        many = tuple(_forged(job_id, 8) for job_id in range(2000))  # ~200 kB; it holds no job
        text = peer.work("big", hello, 0, many)
        assert isinstance(text, str) and "more than the 4096 allowed" in text
    assert service.counters["rejected_work"] == 2
    assert not any(reason.startswith("results_dropped") for reason in service.counters)  # none decoded
    honest.finish()


def test_a_flood_of_hellos_cannot_grow_the_run_beyond_its_limit(
    service: RolloutService, honest: Honest, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="poet.service")
    with _peer(service) as flood:
        info = flood.info()
        for i in range(5000):
            flood.token(f"f{i}")
        pending = []
        for i in range(10_000):  # half of them with a token, half without
            hello = _hello_payload(f"f{i}", service.package, info.noise_checksum)
            pending.append(flood.session.get(keys.hello_key(NS), payload=hello, timeout=30))
        replies = [_decoded(next(iter(handler))) for handler in pending]
        assert sum(reply.accepted for reply in replies) == 32 == service.worker_count
        assert not any(reply.final for reply in replies if not reply.accepted)  # the worker may retry
    counters = service.counters
    refused = sum(n for reason, n in counters.items() if reason.startswith("hello_refused_"))
    assert refused == 10_000 - 32 and counters["hello_refused_run_full"] > 0
    reasons = [reason for reason in counters if reason.startswith("hello_refused_")]
    refusal_lines = [r for r in caplog.records if "hello refused" in r.getMessage()]
    assert len(refusal_lines) == len(reasons)  # one per reason and minute, not one per hello
    honest.finish()  # the flood's session is gone, and with it its tokens and workers


def _hello_payload(worker_id: str, package: str, checksum: str) -> bytes:
    return encode(Hello(worker_id, package, checksum, STANDIN_FINGERPRINT, nonce="cd" * 16))


def _decoded(reply: zenoh.Reply) -> HelloReply:
    return decode(reply.ok.payload.to_bytes(), HelloReply)


def test_a_hello_waits_for_its_liveliness_token(service: RolloutService) -> None:
    with _peer(service) as peer:
        refused = peer.hello("tokenless", service.package, token=False)
        assert not refused.accepted and not refused.final and "no liveliness token" in refused.reason
        info = peer.info()
        waiting = peer.session.get(
            keys.hello_key(NS), payload=_hello_payload("late", service.package, info.noise_checksum)
        )
        peer.token("late")  # declared after the hello went out: the hello waits for it
        assert _decoded(next(iter(waiting))).accepted
    assert service.counters["hello_refused_no_token"] == 1


def test_a_banned_worker_is_refused_for_good(table: NoiseTable) -> None:
    from coordinator.service import Ban

    ban = Ban("cheat", "host-x", "its result for job 3 differs from a's", 0.0)
    with RolloutService(
        free_endpoint(), table, OPTIONS, NS, bans=(ban,), fingerprint=STANDIN_FINGERPRINT
    ) as service:
        with _peer(service) as peer:
            refused = peer.hello("cheat", service.package)
    assert not refused.accepted and refused.final and "banned" in refused.reason


def test_mutual_tls_admits_only_certificates_of_the_runs_ca(table: NoiseTable, tmp_path: Path) -> None:
    pki = make_certificates(tmp_path / "pki", workers=["w1"])
    other = make_certificates(tmp_path / "other", workers=["w1"])
    listen = free_endpoint().replace("tcp/", "tls/")
    server = SessionOptions(SECRET, TlsFiles(*pki.coordinator, pki.ca))
    with RolloutService(listen, table, server, NS, fingerprint=STANDIN_FINGERPRINT) as service:
        with Peer(listen, SessionOptions(SECRET, TlsFiles(*pki.worker("w1"), pki.ca)), NS) as peer:
            assert peer.hello("tls-worker", service.package).accepted
        for options in (
            SessionOptions(SECRET, TlsFiles(*other.worker("w1"), pki.ca)),  # a certificate of another CA
            SessionOptions(SECRET, TlsFiles(None, None, pki.ca)),  # no certificate at all
        ):
            with pytest.raises(zenoh.ZError):
                zenoh.open(client_config(listen, options))
        with pytest.raises(zenoh.ZError):  # plain TCP on the TLS port
            zenoh.open(client_config(listen.replace("tls/", "tcp/"), OPTIONS))


def test_insecure_mode_admits_clients_without_credentials(table: NoiseTable) -> None:
    with RolloutService(
        free_endpoint(), table, SessionOptions(None), NS, fingerprint=STANDIN_FINGERPRINT
    ) as service:
        with _peer(service, SessionOptions(None)) as peer:
            reply = peer.hello("anyone", service.package)
    assert reply.accepted and reply.proof == ""


def test_a_zenoh_file_that_conflicts_with_the_projects_settings_is_named(
    table: NoiseTable, tmp_path: Path
) -> None:
    conflicting = tmp_path / "zenoh.json5"
    conflicting.write_text('{ access_control: { enabled: false, default_permission: "allow" } }')
    options = SessionOptions(SECRET, zenoh_config=str(conflicting))
    with pytest.raises(ServiceError, match=r"zenoh.json5: it sets access_control to"):
        RolloutService(free_endpoint(), table, options, NS).start()
    compatible = tmp_path / "ok.json5"
    compatible.write_text("{ transport: { link: { tx: { batch_size: 32768 } } } }")
    with RolloutService(
        free_endpoint(),
        table,
        SessionOptions(SECRET, zenoh_config=str(compatible)),
        NS,
        fingerprint=STANDIN_FINGERPRINT,
    ) as svc:
        with _peer(svc) as peer:
            assert peer.hello("w", svc.package).accepted


def test_no_remote_worker_decides_the_runs_fingerprint(table: NoiseTable) -> None:
    """Without a given fingerprint, remote hellos wait (not refused for good) until the first of the
    coordinator's own workers settles it; then a made-up one is refused for good, both values named."""
    with RolloutService(free_endpoint(), table, OPTIONS, NS) as service, _peer(service) as peer:
        liar = peer.hello("first", service.package, fingerprint="a" * 32)
        assert not liar.accepted and not liar.final and "not settled yet" in liar.reason
        local = peer.hello("local", service.package, fingerprint="c" * 32, local_key=service.local_key)
        assert local.accepted and service.fingerprint == "c" * 32
        again = peer.hello("first", service.package, fingerprint="a" * 32)
        assert not again.accepted and again.final
        assert f"worker {'a' * 32}, this run {'c' * 32}" in again.reason
        assert peer.hello("honest", service.package, fingerprint="c" * 32).accepted
        other_local = peer.hello(
            "local-2", service.package, fingerprint="d" * 32, local_key=service.local_key
        )
        assert not other_local.accepted and other_local.final  # settled: nobody changes it


def test_a_given_fingerprint_is_the_only_one_admitted(service: RolloutService) -> None:
    with _peer(service) as peer:
        liar = peer.hello("made-up", service.package, fingerprint="a" * 32)
        assert not liar.accepted and liar.final and f"this run {STANDIN_FINGERPRINT}" in liar.reason
        local = peer.hello("local", service.package, fingerprint="a" * 32, local_key=service.local_key)
        assert not local.accepted and local.final  # not even the coordinator's own workers
        assert peer.hello("honest", service.package).accepted and service.fingerprint == STANDIN_FINGERPRINT


def test_a_check_retired_by_invalid_results_does_not_block_commits(table: NoiseTable) -> None:
    with RolloutService(
        free_endpoint(), table, OPTIONS, NS, verify_fraction=1.0, fingerprint=STANDIN_FINGERPRINT
    ) as service:
        plan = JobPlan(service)
        handle = plan.evaluate(np.zeros(2804), ENV, 10)
        runner = threading.Thread(target=plan.run)
        runner.start()
        with _peer(service) as peer:
            author = peer.hello("author", service.package)
            (job,) = peer.work("author", author, 1).jobs
            peer.work("author", author, 0, (_forged(job.job_id, 1),))  # accepted: every result is checked
            runner.join(timeout=10)
            mark = service.result_mark
            for name in ("b", "c", "d"):  # each returns a result that does not fit the check
                hello = peer.hello(name, service.package)
                (check,) = peer.work(name, hello, 1).jobs
                peer.work(name, hello, 0, (_forged(check.job_id, 2),))
            assert not service.verifier.cases  # given up on, not left open to block commits forever
            service.request_vouch(mark)  # so the commit asks for a fresh check of the author's result
            checker = peer.hello("e", service.package)
            (check,) = peer.work("e", checker, 1).jobs
            peer.work("e", checker, 0, (_forged(check.job_id, 1),))  # the same result: vouched
            service.wait_vouched(mark)
        assert plan.evaluation(handle).reward == 31337.0


def test_a_worker_holds_one_poll_at_most(service: RolloutService) -> None:
    with _peer(service) as peer:
        hello = peer.hello("poller", service.package)
        header = WorkRequest("poller", hello.epoch, 4, hello.session)
        polls = [
            peer.session.get(keys.work_key(NS), payload=encode(ResultBatch()), attachment=encode(header))
            for _ in range(50)
        ]
        deadline = time.monotonic() + 20
        while service.counters["polls_replaced"] < 49 and time.monotonic() < deadline:
            time.sleep(0.05)  # polling the condition, not timing the test
        assert service.counters["polls_replaced"] == 49  # each older poll answered at once, empty
        assert all(decode(next(iter(poll)).ok.payload.to_bytes(), JobBatch).jobs == () for poll in polls)
