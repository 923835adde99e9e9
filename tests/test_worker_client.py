"""``python -m worker`` against a small fake coordinator on loopback.

The fake is a Zenoh router session declaring the info/hello/work/params queryables
and answering with real protocol messages (long-polling empty work requests briefly),
so these tests exercise the worker program exactly as a coordinator would see it:
refusal at hello, correct results, SIGTERM, starting before the coordinator, a
coordinator restart on the same port, bad replies, a killed program, Ctrl-C, and
bad command lines.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import psutil
import pytest
import zenoh

from coordinator.service.router import open_router
from poet_zenoh.testing import free_endpoint
from protocol import keys
from protocol.controller import initial_parameters
from protocol.credentials import SECRET_ENV_VAR, new_secret, reply_proof
from protocol.encoding import FLAT, EnvEncoding
from protocol.messages import (
    ERROR_ENCODING,
    EnvSpec,
    Hello,
    HelloReply,
    Job,
    JobBatch,
    JobResult,
    ParamsReply,
    ParamsRequest,
    ResultBatch,
    RunInfo,
    WorkRequest,
    decode,
    encode,
    params_hash,
)
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions
from worker import client
from worker.cli import parse_options
from worker.client import REFUSED_EXIT
from worker.rollouts.perturbed import perturbed_rollouts
from worker.rollouts.rollout import rollout, rollout_fingerprint

NAMESPACE = "poet/test-worker"
NOISE_SEED, NOISE_SIZE = 0, 2**18
STEPS = 50
HOLD_S = 0.5
HANG_S = 30  # only for a program that hangs: how fast a stop must be is the supervisor's STOP_GRACE_S
HILLY = EnvEncoding.from_dict({"roughness": 2.0, "stump_height": [0.2, 0.6]})
THETAS = [initial_parameters(seed) for seed in range(2)]
PARAMS = {params_hash(theta): theta for theta in THETAS}
HASHES = list(PARAMS)
SECRET = new_secret()
SESSION_KEY = "5e" * 16
ANSWER, ZENOH_TIMEOUT = object(), object()  # canned replies of the fake coordinator


def wait_until(condition: Callable[[], object], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def has_exited(process: psutil.Process) -> bool:
    """Gone or a zombie (an orphan that its new parent has not reaped yet)."""
    try:
        return process.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def mirrored(job_id: int, offsets: list[int], params: str = HASHES[0], max_steps: int = STEPS) -> Job:
    return Job(job_id, "mirrored", params, EnvSpec(HILLY, 3), max_steps, 0.05, np.array(offsets, dtype="<i8"))


def evaluation(job_id: int, params: str, env: EnvSpec) -> Job:
    return Job(job_id, "eval", params, env, STEPS)


class FakeCoordinator:
    """Just enough coordinator: real messages on the four keys, answered on one thread.

    Callbacks only queue the query (never block Zenoh's delivery); work requests that
    find no job are held for HOLD_S, then answered with an empty batch.  ``canned``
    holds, per key kind, replies given before the real ones: bytes as the payload,
    text as the coordinator's error reply, ``ZENOH_TIMEOUT`` as the error reply Zenoh gives
    a query unanswered in time, ``ANSWER`` as the real reply, a callable as a function of
    the hello it answers.  It
    authenticates workers with ``SECRET`` (or ``secret``) and proves it in hello replies.
    """

    def __init__(
        self,
        endpoint: str,
        checksum: str,
        epoch: str,
        jobs: Sequence[Job] = (),
        canned: dict[str, list] | None = None,
        runtime_dir: Path | None = None,
        secret: str = SECRET,
    ) -> None:
        self.checksum, self.epoch = checksum, epoch
        self.canned = canned or {}
        self.pending = list(jobs)
        self.hellos: list[Hello] = []
        self.results: dict[int, JobResult] = {}
        self.handed: dict[str, int] = {}
        self._inbox: queue.Queue = queue.Queue()
        self._held: list[tuple[float, zenoh.Query]] = []
        self._closed = threading.Event()
        self.secret = secret
        self.session = open_router([endpoint], SessionOptions(secret), NAMESPACE, runtime_dir, 16)
        handlers = {
            "info": keys.info_key,
            "hello": keys.hello_key,
            "work": keys.work_key,
            "params": keys.params_key,
        }
        self._queryables = [
            self.session.declare_queryable(key(NAMESPACE), lambda q, kind=kind: self._inbox.put((kind, q)))
            for kind, key in handlers.items()
        ]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._thread.join(timeout=5)
        for _, query in self._held:
            query.drop()
        self.session.close()

    def _serve(self) -> None:
        while not self._closed.is_set():
            try:
                kind, query = self._inbox.get(timeout=0.05)
                if self.canned.get(kind):
                    self._reply_canned(query, self.canned[kind].pop(0), kind)
                else:
                    getattr(self, f"_on_{kind}")(query, query.payload.to_bytes() if query.payload else b"")
            except queue.Empty:
                pass
            now = time.monotonic()
            for entry in [entry for entry in self._held if entry[0] <= now]:
                self._held.remove(entry)
                self._reply(entry[1], encode(JobBatch(self.epoch)))

    def _reply(self, query: zenoh.Query, payload: bytes) -> None:
        query.reply(query.key_expr, payload)
        query.drop()

    def _reply_canned(self, query: zenoh.Query, reply, kind: str) -> None:
        if reply is ANSWER:
            getattr(self, f"_on_{kind}")(query, query.payload.to_bytes() if query.payload else b"")
            return
        if reply is ZENOH_TIMEOUT:  # as Zenoh's router answers a query nobody answered in time
            query.reply_err(b"Timeout")
            query.drop()
            return
        if callable(reply):
            reply = reply(decode(query.payload.to_bytes(), Hello), self.secret)
        if isinstance(reply, str):
            query.reply_err(reply.encode(), encoding=zenoh.Encoding(ERROR_ENCODING))
            query.drop()
        else:
            self._reply(query, reply)

    def _on_info(self, query: zenoh.Query, payload: bytes) -> None:
        self._reply(query, encode(RunInfo(NOISE_SEED, NOISE_SIZE, self.checksum, self.epoch)))

    def _on_hello(self, query: zenoh.Query, payload: bytes) -> None:
        hello = decode(payload, Hello)
        self.hellos.append(hello)
        accepted = hello.noise_checksum == self.checksum
        reason = "" if accepted else f"noise table checksum: worker {hello.noise_checksum} differs"
        reply = HelloReply(accepted, reason, self.epoch, final=True, session=SESSION_KEY if accepted else "")
        proof = reply_proof(self.secret, *reply.proof_fields(hello.nonce))
        self._reply(query, encode(replace(reply, proof=proof)))

    def _on_params(self, query: zenoh.Query, payload: bytes) -> None:
        request = decode(payload, ParamsRequest)
        assert request.session == SESSION_KEY
        name = request.params
        values = PARAMS.get(name)
        self._reply(query, encode(ParamsReply(name, values, "" if values is not None else "unknown")))

    def _on_work(self, query: zenoh.Query, payload: bytes) -> None:
        request = decode(query.attachment.to_bytes(), WorkRequest)
        batch = decode(payload, ResultBatch)
        if request.epoch != self.epoch or request.worker_id not in {h.worker_id for h in self.hellos}:
            self._reply(query, encode(JobBatch(self.epoch, refused=f"stale epoch {request.epoch}")))
            return
        assert request.session == SESSION_KEY
        for result in batch.results:
            self.results.setdefault(result.job_id, result)
        jobs, self.pending = self.pending[: request.want], self.pending[request.want :]
        self.handed[request.worker_id] = self.handed.get(request.worker_id, 0) + len(jobs)
        if jobs:
            self._reply(query, encode(JobBatch(self.epoch, tuple(jobs))))
        else:
            self._held.append((time.monotonic() + HOLD_S, query))


class WorkerProgram:
    """``python -m worker`` in its own process group, its stderr collected line by line."""

    def __init__(self, endpoint: str, cache_dir: Path, processes: int = 1) -> None:
        command = [
            sys.executable,
            "-m",
            "worker",
            "--connect",
            endpoint,
            "--processes",
            str(processes),
            "--namespace",
            NAMESPACE,
            "--cache-dir",
            str(cache_dir),
        ]
        env = {**os.environ, SECRET_ENV_VAR: SECRET}
        self.proc = subprocess.Popen(
            command,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
            env=env,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for_output(self, text: str, timeout: float = 20) -> None:
        wait_until(lambda: text in self.output, timeout, f"{text!r} in the worker's output:\n{self.output}")

    def finish(self, timeout: float) -> int:
        code = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=5)
        return code

    def kill(self) -> None:
        """Kill the whole process group (the main process and its workers), whatever state it is in."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("noise")


@pytest.fixture(scope="module")
def table(cache_dir: Path) -> NoiseTable:
    """The run's table, built here once; the workers then find it in the shared cache."""
    return NoiseTable.open(NOISE_SEED, NOISE_SIZE, cache_dir)


class Launcher:
    """Starts fakes and worker programs and, at the end, closes or kills whatever it started."""

    def __init__(self, cache_dir: Path, runtime_dir: Path) -> None:
        self.cache_dir = cache_dir
        self.runtime_dir = runtime_dir
        self.fakes: list[FakeCoordinator] = []
        self.programs: list[WorkerProgram] = []

    def fake(self, *args: object, **kwargs: object) -> FakeCoordinator:
        self.fakes.append(FakeCoordinator(*args, runtime_dir=self.runtime_dir, **kwargs))
        return self.fakes[-1]

    def worker(self, endpoint: str, processes: int = 1) -> WorkerProgram:
        self.programs.append(WorkerProgram(endpoint, self.cache_dir, processes))
        return self.programs[-1]

    def cleanup(self) -> None:
        for program in self.programs:
            program.kill()
        for fake in self.fakes:
            fake.close()


@pytest.fixture
def start(cache_dir: Path, table: NoiseTable, tmp_path: Path) -> Iterator[Launcher]:
    """A launcher for one test; the table is built first so that no worker waits on its build."""
    launcher = Launcher(cache_dir, tmp_path)
    try:
        yield launcher
    finally:
        launcher.cleanup()


def refused_by_version(epoch: str):
    """A hello reply of a future protocol version, readable because the handshake is version-tolerant."""
    reason = "protocol version: worker 3, coordinator 4"

    def reply(hello: Hello, secret: str) -> bytes:
        proof = reply_proof(secret, hello.nonce, False, True, reason, epoch, "")
        fields = {"v": 4, "type": "hello_reply", "accepted": False, "epoch": epoch, "reason": reason}
        return msgpack.packb({**fields, "proof": proof}, use_bin_type=True)

    return reply


@pytest.mark.parametrize("case", ["checksum", "version"])
def test_a_refused_hello_ends_the_program_with_the_reason(
    start: Launcher, table: NoiseTable, case: str
) -> None:
    endpoint = free_endpoint()
    if case == "checksum":
        fake = start.fake(endpoint, "f" * 64, "e1")
        reason = f"noise table checksum: worker {table.checksum} differs"
    else:
        fake = start.fake(endpoint, table.checksum, "e1", canned={"hello": [refused_by_version("e1")]})
        reason = "protocol version: worker 3, coordinator 4"
    program = start.worker(endpoint, processes=2)
    assert program.finish(timeout=30) == REFUSED_EXIT
    assert reason in program.output and "refused" in program.output
    assert fake.results == {}


def test_the_worker_runs_jobs_and_returns_correct_results(start: Launcher, table: NoiseTable) -> None:
    endpoint = free_endpoint()
    unknown = "0" * 32
    jobs = [
        mirrored(1, [0, 100]),
        evaluation(2, HASHES[1], EnvSpec(FLAT, 0)),
        evaluation(3, unknown, EnvSpec(FLAT, 1)),
        evaluation(4, HASHES[0], EnvSpec(HILLY, 5)),
        mirrored(5, [7], HASHES[1]),
    ]
    fake = start.fake(endpoint, table.checksum, "e1", jobs)
    program = start.worker(endpoint)
    wait_until(lambda: set(fake.results) == {1, 2, 4, 5}, 30, f"results; worker output:\n{program.output}")
    program.wait_for_output("job 3 failed")
    for job in jobs:
        if job.job_id == 3:
            continue
        result, theta = fake.results[job.job_id], PARAMS[job.params]
        if job.kind == "mirrored":
            direct = perturbed_rollouts(
                theta, job.sigma, job.offsets, table, job.env.encoding, job.env.seed, job.max_steps
            )
            np.testing.assert_array_equal(result.rewards, direct.rewards.reshape(-1))
            np.testing.assert_array_equal(result.steps, direct.steps.reshape(-1))
        else:
            direct = rollout(theta, job.env.encoding, job.env.seed, job.max_steps)
            assert (result.rewards[0], result.steps[0]) == (direct.reward, direct.steps)
    (hello,) = fake.hellos
    tokens = [
        str(reply.ok.key_expr) for reply in fake.session.liveliness().get(keys.workers_pattern(NAMESPACE))
    ]
    assert tokens == [keys.worker_token_key(NAMESPACE, hello.worker_id)]


def test_sigterm_stops_the_program_and_its_workers_in_the_middle_of_their_jobs(
    start: Launcher, table: NoiseTable
) -> None:
    """Both workers are busy with long jobs (seconds each).  SIGTERM reaches the supervisor,
    which sends one to each worker and SIGKILLs, saying so, any that has not ended within
    STOP_GRACE_S: no "killing" line means each worker broke off its rollout and ended itself.
    That grace is the bound, kept by the supervisor; this test times nothing (its timeouts only
    stop a hung run)."""
    endpoint = free_endpoint()
    long_jobs = [mirrored(job_id, list(range(0, 3200, 100)), max_steps=2000) for job_id in range(20)]
    fake = start.fake(endpoint, table.checksum, "e1", long_jobs)
    program = start.worker(endpoint, processes=2)
    wait_until(
        lambda: len(fake.handed) == 2 and all(fake.handed.values()),
        30,
        f"both workers busy; output:\n{program.output}",
    )
    children = psutil.Process(program.proc.pid).children()  # the 2 workers and spawn's resource tracker
    assert len(children) >= 2
    program.proc.send_signal(signal.SIGTERM)
    assert program.finish(timeout=HANG_S) == 0, program.output
    wait_until(lambda: all(map(has_exited, children)), HANG_S, "the worker processes to exit")
    assert program.output.count(": stopping") == 3 and "killing" not in program.output  # a clean stop


def test_a_worker_started_first_waits_for_the_coordinator(start: Launcher, table: NoiseTable) -> None:
    endpoint = free_endpoint()
    program = start.worker(endpoint)
    program.wait_for_output(f"cannot reach the coordinator at {endpoint}")
    fake = start.fake(endpoint, table.checksum, "e1", [mirrored(1, [3])])
    wait_until(lambda: 1 in fake.results, 30, f"a result; output:\n{program.output}")
    assert program.proc.poll() is None


def test_the_worker_survives_a_coordinator_restart(start: Launcher, table: NoiseTable) -> None:
    endpoint = free_endpoint()
    first = start.fake(endpoint, table.checksum, "epoch-1", [mirrored(1, [3])])
    program = start.worker(endpoint)
    wait_until(lambda: 1 in first.results, 30, f"the first result; output:\n{program.output}")
    first.close()
    program.wait_for_output(f"the coordinator at {endpoint} is unreachable")
    second = start.fake(endpoint, table.checksum, "epoch-2", [mirrored(2, [4])])
    wait_until(lambda: 2 in second.results, 30, f"a result after the restart; output:\n{program.output}")
    assert [h.worker_id for h in second.hellos] == [h.worker_id for h in first.hellos]
    assert "reconnected" in program.output and program.proc.poll() is None


def test_bad_replies_are_reported_and_retried(start: Launcher, table: NoiseTable) -> None:
    endpoint = free_endpoint()
    canned = {
        "info": [b"\xc1 not msgpack"],
        "hello": ["hello is closed today"],
        "work": [encode(RunInfo(0, 2**18, "x", "e1"))],
    }
    fake = start.fake(endpoint, table.checksum, "e1", [mirrored(1, [3]), mirrored(2, [5])], canned=canned)
    program = start.worker(endpoint)
    wait_until(lambda: {1, 2} <= set(fake.results), 30, f"results; output:\n{program.output}")
    for text in [
        f"{NAMESPACE}/info: message: not valid msgpack",
        f"rejected the query on {NAMESPACE}/hello: hello is closed today",
        f"{NAMESPACE}/work: message.type: expected 'jobs', got 'run_info'",
    ]:
        assert text in program.output
    assert program.proc.poll() is None


def test_a_query_timeout_keeps_the_results_for_the_next_try(start: Launcher, table: NoiseTable) -> None:
    """Zenoh's own timeout reply (an error reply, but not the coordinator's) refuses nothing: the
    worker sends the same results again, without a new hello."""
    endpoint = free_endpoint()
    canned = {"work": [ANSWER, ZENOH_TIMEOUT, ZENOH_TIMEOUT]}  # the results come back twice unanswered
    fake = start.fake(endpoint, table.checksum, "e1", [mirrored(1, [3])], canned=canned)
    program = start.worker(endpoint)
    wait_until(lambda: 1 in fake.results, 30, f"the result; output:\n{program.output}")
    assert len(fake.hellos) == 1, program.output
    assert "dropping" not in program.output and "rejected" not in program.output


def test_workers_exit_when_the_program_is_killed(start: Launcher, table: NoiseTable) -> None:
    endpoint = free_endpoint()
    long_jobs = [mirrored(job_id, list(range(0, 3200, 100)), max_steps=2000) for job_id in range(5)]
    fake = start.fake(endpoint, table.checksum, "e1", long_jobs)
    program = start.worker(endpoint)
    wait_until(lambda: fake.handed, 30, f"a busy worker; output:\n{program.output}")
    children = psutil.Process(program.proc.pid).children()
    program.proc.kill()
    program.finish(timeout=5)
    wait_until(lambda: all(map(has_exited, children)), 2, "the orphaned workers to exit")


def test_ctrl_c_interrupts_a_worker_that_cannot_reach_its_coordinator(start: Launcher) -> None:
    endpoint = free_endpoint()
    program = start.worker(endpoint, processes=2)
    program.wait_for_output(f"cannot reach the coordinator at {endpoint}")
    os.killpg(program.proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
    assert program.finish(timeout=HANG_S) == 0
    # Each worker stopped itself within the supervisor's grace (none was killed), mid-retry.
    assert program.output.count(": stopping") == 3, program.output
    assert "Traceback" not in program.output and "killing" not in program.output


class FakeTime:
    """``worker.client``'s clock and sleep: sleeping moves the clock on, nothing waits."""

    def __init__(self) -> None:
        self.now = 5000.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def offline_worker(monkeypatch: pytest.MonkeyPatch) -> tuple[client.Worker, FakeTime]:
    clock = FakeTime()
    monkeypatch.setattr(client, "time", clock)
    options, _ = parse_options(["--connect", "tcp/127.0.0.1:7447", "--insecure"])
    return client.Worker(options, "w-1", client.StopSignals()), clock


def failing(
    clock: FakeTime, tries: int, seconds: float, error: Exception, answer: object
) -> Callable[..., object]:
    """A stand-in for a network call that fails ``tries`` times, each after ``seconds``."""
    calls = 0

    def call(*args: object) -> object:
        nonlocal calls
        calls += 1
        clock.now += seconds
        if calls > tries:
            return answer
        raise error

    return call


def assert_reported_ever_less_often(lines: list[str], pattern: str, waited: float) -> None:
    """Said again within 30 s, then after 20 and 40 s, then once a minute (each late by a retry at most)."""
    times = [int(m[1]) for line in lines if (m := re.search(pattern, line))]
    gaps = [b - a for a, b in zip(times, times[1:])]
    late = 8  # one retry: a query's timeout and the longest backoff, and rounding
    assert len(times) == len(lines) >= 6 and times[0] <= 30, times
    assert all(i <= gap <= i + late for gap, i in zip(gaps, [20, 40] + [60] * len(gaps))), times
    assert waited - times[-1] <= 60 + late, (waited, times)


def test_a_worker_that_cannot_connect_repeats_its_waiting_line_with_the_time_waited(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    worker, clock = offline_worker(monkeypatch)
    began = clock.now
    session = object()
    monkeypatch.setattr(client.zenoh, "open", failing(clock, 150, 1.0, zenoh.ZError("no route"), session))
    worker._connect()
    assert worker.session is session
    lines = capsys.readouterr().err.splitlines()
    assert "cannot reach the coordinator at tcp/127.0.0.1:7447 (no route): it is not running" in lines[1]
    assert_reported_ever_less_often(
        lines[2:],
        r"still cannot reach the coordinator at \S+ after (\d+) s \(no route\); retrying",
        clock.now - began,
    )


def test_a_worker_whose_coordinator_is_gone_repeats_its_waiting_line_with_the_time_waited(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    worker, clock = offline_worker(monkeypatch)
    began = clock.now
    answer = object()
    no_answer = client.NoAnswer("no reply on poet/default/work")
    monkeypatch.setattr(worker, "_ask", failing(clock, 100, client.WORK_TIMEOUT_S, no_answer, answer))
    assert worker._ask_patiently("poet/default/work", None, RunInfo, client.WORK_TIMEOUT_S) is answer
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].endswith(
        "is unreachable (no reply on poet/default/work); retrying with backoff up to 2 s"
    )
    assert lines[-1].endswith("the coordinator at tcp/127.0.0.1:7447 answers again")
    assert_reported_ever_less_often(lines[1:-1], r"; still retrying after (\d+) s$", clock.now - began)


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["--connect", "localhost:7447"], "is not of the form tcp/HOST:PORT"),
        (["--connect", "tcp/host:99999"], "is not of the form tcp/HOST:PORT"),
        (["--connect", "tcp/host:7447", "--processes", "0"], "--processes: 0 is outside [1, 4096]"),
        (["--connect", "tcp/host:7447", "--processes", "many"], "'many' is not a whole number"),
        (["--connect", "tcp/host:7447", "--namespace", "run/*"], "segment '*' may only hold"),
        ([], "the following arguments are required: --connect"),
    ],
)
def test_bad_arguments_exit_with_code_2_before_anything_starts(
    arguments: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse_options(arguments)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_a_cache_dir_that_cannot_be_created_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exit_info:
        parse_options(["--connect", "tcp/host:7447", "--insecure", "--cache-dir", str(blocker / "cache")])
    assert (
        exit_info.value.code == 2
        and f"--cache-dir {blocker / 'cache'}: cannot create it" in capsys.readouterr().err
    )


def _files(tmp_path: Path) -> dict[str, str]:
    """Files the security argument cases refer to, by name."""
    contents = {
        "short.secret": "abc\n",
        "good.secret": SECRET + "\n",
        "colon.secret": "a:" + "b" * 40 + "\n",
        "mode.json5": '{ mode: "peer" }',
        "broken.json5": "{ mode: ",
        "fine.json5": "{ transport: { link: { tx: { batch_size: 32768 } } } }",
        "cert.pem": "-----BEGIN CERTIFICATE-----\n",
        "text.pem": "just text\n",
    }
    for name, text in contents.items():
        (tmp_path / name).write_text(text)
    return {name: str(tmp_path / name) for name in contents}


@pytest.mark.parametrize(
    "arguments, message",
    [
        ([], "no secret: give --secret-file PATH"),
        (["--secret-file", "@missing.secret"], "missing.secret: no such file"),
        (["--secret-file", "@short.secret"], "a secret has 22 to 256 characters, this one 3"),
        (["--secret-file", "@colon.secret"], "may only hold letters, digits"),
        (["--secret-file", "@good.secret", "--insecure"], "--insecure, yet a secret is given"),
        (["--insecure", "--tls-cert", "@cert.pem"], "--tls-cert and --tls-key go together"),
        (["--insecure", "--tls-ca", "@text.pem"], "text.pem: not a PEM file"),
        (["--insecure", "--tls-ca", "@cert.pem"], "TLS files are given, but the endpoint is not tls/"),
        (["--insecure", "--zenoh-config", "@missing.json5"], "missing.json5: no such file"),
        (["--insecure", "--zenoh-config", "@broken.json5"], "not a valid Zenoh configuration"),
        (
            ["--insecure", "--zenoh-config", "@mode.json5"],
            'it sets mode to "peer", which poet sets to "client"',
        ),
    ],
)
def test_bad_security_arguments_exit_with_code_2(
    arguments: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch
) -> None:
    for name in (SECRET_ENV_VAR, "POET_SECRET_FILE"):
        monkeypatch.delenv(name, raising=False)
    files = {**_files(tmp_path), "missing.secret": str(tmp_path / "missing.secret")}
    files["missing.json5"] = str(tmp_path / "missing.json5")
    filled = [files[argument[1:]] if argument.startswith("@") else argument for argument in arguments]
    with pytest.raises(SystemExit) as exit_info:
        parse_options(["--connect", "tcp/host:7447", *filled])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_a_tls_endpoint_needs_the_coordinators_ca(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse_options(["--connect", "tls/host:7447", "--insecure"])
    assert "a tls/ endpoint needs --tls-ca" in capsys.readouterr().err


def test_the_secret_comes_from_the_flag_or_the_environment(tmp_path: Path, monkeypatch) -> None:
    files = _files(tmp_path)
    monkeypatch.setenv(SECRET_ENV_VAR, "e" * 40)
    assert (
        parse_options(["--connect", "tcp/h:1", "--secret-file", files["good.secret"]])[0].session.secret
        == SECRET
    )
    assert parse_options(["--connect", "tcp/h:1"])[0].session.secret == "e" * 40
    monkeypatch.delenv(SECRET_ENV_VAR)
    monkeypatch.setenv("POET_SECRET_FILE", files["good.secret"])
    options, _ = parse_options(["--connect", "tcp/h:1", "--zenoh-config", files["fine.json5"]])
    assert options.session.secret == SECRET and options.session.zenoh_config == files["fine.json5"]


def test_a_refusal_that_does_not_prove_the_secret_is_not_final(start: Launcher, table: NoiseTable) -> None:
    """Only the run's coordinator can stop a worker: a refusal with a wrong proof is retried."""

    def impostor(hello: Hello, secret: str) -> bytes:
        reply = HelloReply(False, "go away", "e1", final=True)
        return encode(replace(reply, proof=reply_proof(new_secret(), *reply.proof_fields(hello.nonce))))

    endpoint = free_endpoint()
    fake = start.fake(endpoint, table.checksum, "e1", [mirrored(1, [3])], canned={"hello": [impostor]})
    program = start.worker(endpoint)
    wait_until(lambda: 1 in fake.results, 30, f"a result; output:\n{program.output}")
    assert "does not prove the run's secret" in program.output and "go away" not in program.output
    assert program.proc.poll() is None


def test_a_secret_on_the_command_line_is_refused_without_repeating_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``--secret X`` was taken for ``--secret-file`` (argparse's abbreviations), naming X as a file:
    no flag may be abbreviated, and a secret is never echoed."""
    for arguments in (["--secret", "hunter2hunter2"], ["--secret=hunter2hunter2"], ["--secret-fil", "s"]):
        with pytest.raises(SystemExit) as exit_info:
            parse_options(["--connect", "tcp/h:1", *arguments])
        error = capsys.readouterr().err
        assert exit_info.value.code == 2 and "hunter2" not in error, error
    with pytest.raises(SystemExit):
        parse_options(["--connect", "tcp/h:1", "--secret", "hunter2hunter2"])
    assert "never given on the command line" in capsys.readouterr().err


def test_a_secret_file_others_can_read_is_warned_about(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch
) -> None:
    monkeypatch.delenv(SECRET_ENV_VAR, raising=False)
    secret = Path(_files(tmp_path)["good.secret"])
    secret.chmod(0o644)
    parse_options(["--connect", "tcp/h:1", "--secret-file", str(secret)])
    assert f"the secret file {secret} is readable by other users" in capsys.readouterr().err
    secret.chmod(0o600)
    parse_options(["--connect", "tcp/h:1", "--secret-file", str(secret)])
    assert "readable" not in capsys.readouterr().err


def test_print_fingerprint_needs_no_coordinator(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse_options(["--print-fingerprint"])
    assert exit_info.value.code == 0 and capsys.readouterr().out.split() == [rollout_fingerprint()]
