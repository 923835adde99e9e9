"""Testing utilities (like ``numpy.testing``): what the project's tests and benchmarks share.

Installed with the product so that tests, benchmarks and a user's own tests of a
service import one copy:

- a stand-in worker that speaks the real protocol but answers every job instantly
  (``run_standin``, ``run_sessions``), with cheap deterministic "rollouts"
  (``fake_rewards``, ``slow_rewards``);
- a free endpoint on 127.0.0.1 (``free_endpoint``);
- test TLS certificates made by the project's own script, exactly as README tells users
  (``make_certificates``). The script, ``deploy/tls/make-certificates.sh``, is not
  installed: it is found in the source checkout this module lies in, or else under the
  current folder, so run from a checkout's root;
- a peer holding the run's secret that floods the service with queries (``flood``), and a
  genuine worker timed until it is admitted meanwhile (``time_to_admission``).

A stand-in trusts the coordinator's noise checksum instead of building the table, and
shows ``STANDIN_FINGERPRINT``: a service it serves must expect that fingerprint. It
authenticates like a real worker (the session options: secret, TLS) and is an untrusted,
remote worker to the coordinator, so verification checks its results.
"""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.queues import Queue as ProcessQueue
from multiprocessing.synchronize import Event as ProcessEvent
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from protocol import keys
from protocol.messages import (
    Hello,
    HelloReply,
    Job,
    JobBatch,
    JobResult,
    ResultBatch,
    RunInfo,
    WorkRequest,
    decode,
    encode,
)
from protocol.processes import package_version
from protocol.transport import SessionOptions, client_config

__all__ = [
    "FLOOD_KINDS",
    "STANDIN_FINGERPRINT",
    "Certificates",
    "certificate_script",
    "fake_rewards",
    "flood",
    "free_endpoint",
    "make_certificates",
    "run_sessions",
    "run_standin",
    "slow_rewards",
    "time_to_admission",
]

STANDIN_FINGERPRINT = "standin"  # their rollouts are no episodes: a service they serve expects this one
FLOOD_KINDS = ("hello", "info", "work")  # the queries ``flood`` can send
GET_TIMEOUT_S = 5.0
CERTIFICATE_SCRIPT = Path("deploy") / "tls" / "make-certificates.sh"
_FLOOD_BATCH = 100  # queries a flooder sends between looks at the clock

Stop = threading.Event | ProcessEvent  # what tells a stand-in or a flooder to end


# --- loopback ---------------------------------------------------------------------------


def free_endpoint() -> str:
    """A Zenoh endpoint on 127.0.0.1 whose port was free a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


# --- the stand-in worker -----------------------------------------------------------------


def fake_rewards(job: Job) -> np.ndarray:
    """A deterministic stand-in for a job's episode rewards."""
    if job.kind == "eval":
        return np.array([float(job.env.seed % 97) + len(job.params)])
    plus = np.sin(job.offsets.astype(np.float64)) * 100.0
    return np.stack([plus, -plus], axis=1).reshape(-1)


def slow_rewards(delay_s: float, job: Job) -> np.ndarray:
    """``fake_rewards`` after ``delay_s`` per rollout: a stand-in for a worker's compute.

    A sleep, not work, so that the cores stay the coordinator's, as with workers on
    other machines.
    """
    time.sleep(delay_s * job.rollouts)
    return fake_rewards(job)


def _open(connect: str, options: SessionOptions, stop: Stop) -> zenoh.Session | None:
    """A session with the coordinator, tried again until ``stop`` (hundreds may connect at once)."""
    while not stop.is_set():
        try:
            return zenoh.open(client_config(connect, options))
        except zenoh.ZError:
            continue
    return None


def _ask(session: zenoh.Session, key: str, message: Any = None, attachment: Any = None) -> Any:
    payload = encode(message) if message is not None else None
    extra = encode(attachment) if attachment is not None else None
    for reply in session.get(key, payload=payload, attachment=extra, timeout=GET_TIMEOUT_S):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes())
    return None


def run_standin(
    connect: str,
    namespace: str,
    stop: Stop,
    options: SessionOptions,
    want: int = 16,
    rewards: Callable[[Job], np.ndarray] = fake_rewards,
    worker_id: str | None = None,
) -> int:
    """Serve jobs until ``stop`` is set; returns how many jobs it answered."""
    worker_id = worker_id or f"standin-{os.getpid()}-{secrets.token_hex(4)}"
    answered = 0
    session = _open(connect, options, stop)
    if session is None:
        return 0
    with session:
        info = None
        while info is None and not stop.is_set():
            info = _ask(session, keys.info_key(namespace))
        if info is None:
            return 0
        assert isinstance(info, RunInfo)
        token = session.liveliness().declare_token(keys.worker_token_key(namespace, worker_id))
        hello = Hello(
            worker_id,
            package_version(),
            info.noise_checksum,
            STANDIN_FINGERPRINT,
            host="standin",
            nonce=os.urandom(16).hex(),
        )
        reply = None
        while reply is None and not stop.is_set():  # no answer yet: hundreds may say hello at once
            reply = _ask(session, keys.hello_key(namespace), hello)
        if reply is None:  # the coordinator closed while it said hello
            return 0
        if not isinstance(reply, HelloReply) or not reply.accepted:
            raise RuntimeError(f"stand-in worker refused: {reply}")
        request = WorkRequest(worker_id, reply.epoch, want, reply.session)
        results: tuple[JobResult, ...] = ()
        while not stop.is_set():
            batch = _ask(session, keys.work_key(namespace), ResultBatch(results), request)
            if not isinstance(batch, JobBatch) or batch.refused:
                results = ()
                continue
            results = tuple(_answer(job, rewards) for job in batch.jobs)
            answered += len(results)
        token.undeclare()
    return answered


def run_sessions(
    connect: str,
    namespace: str,
    options: SessionOptions,
    sessions: int,
    want: int,
    stop: Stop,
    rewards: Callable[[Job], np.ndarray] = fake_rewards,
) -> None:
    """``sessions`` stand-in workers in this process (one thread each) until ``stop`` is set.

    The target of a stand-in process: a process holds many sessions, since one process
    per stand-in would cost more memory and CPU than the coordinator being measured.
    """
    local_stop = threading.Event()
    threads = [
        threading.Thread(target=run_standin, args=(connect, namespace, local_stop, options, want, rewards))
        for _ in range(sessions)
    ]
    for thread in threads:
        thread.start()
    stop.wait()
    local_stop.set()
    for thread in threads:
        thread.join()


def _answer(job: Job, rewards: Callable[[Job], np.ndarray]) -> JobResult:
    values = rewards(job)
    return JobResult(
        job.job_id, values, np.ones(len(values), dtype=np.int32), np.zeros(len(values), bool), 0.0
    )


# --- TLS certificates --------------------------------------------------------------------


def certificate_script() -> Path:
    """The script in the source checkout (the one this module lies in, or the current folder)."""
    for root in (Path(__file__).resolve().parents[1], Path.cwd()):
        if (root / CERTIFICATE_SCRIPT).is_file():
            return root / CERTIFICATE_SCRIPT
    raise FileNotFoundError(f"{CERTIFICATE_SCRIPT} not found: run from a source checkout of the project")


@dataclass(frozen=True)
class Certificates:
    """Where the files are: the CA, the coordinator's certificate, and each worker's."""

    directory: Path

    @property
    def ca(self) -> str:
        return str(self.directory / "ca.pem")

    @property
    def coordinator(self) -> tuple[str, str]:
        return str(self.directory / "coordinator.pem"), str(self.directory / "coordinator.key")

    def worker(self, name: str = "worker") -> tuple[str, str]:
        return str(self.directory / f"{name}.pem"), str(self.directory / f"{name}.key")


def make_certificates(
    directory: Path, names: Sequence[str] = ("localhost", "127.0.0.1"), workers: Sequence[str] = ("worker",)
) -> Certificates:
    """A new CA in ``directory``, a coordinator certificate for ``names``, and worker certificates."""
    command = ["sh", str(certificate_script()), str(directory), *names, "--", *workers]
    subprocess.run(command, check=True, capture_output=True, text=True)
    return Certificates(Path(directory))


# --- a flood, and a worker admitted during it --------------------------------------------


def flood(
    connect: str,
    namespace: str,
    options: SessionOptions,
    rate: float,
    kinds: tuple[str, ...],
    stop: Stop,
    sent_to: ProcessQueue,
    niceness: int = 19,
) -> None:
    """Send ``rate`` queries a second (as many as it can, if fewer), the ``kinds`` in turn, never
    waiting for a reply; puts how many it sent on ``sent_to`` once ``stop`` is set.  At the lowest
    priority by default: an attacker's machine is not the coordinator's, but here they share cores.

    ``kinds`` are of ``FLOOD_KINDS``: hellos of made-up workers without a liveliness token,
    info queries, work queries of workers never admitted.
    """
    os.nice(niceness)
    with zenoh.open(client_config(connect, options)) as session:
        info = None
        while info is None and not stop.is_set():
            info = _first(session, keys.info_key(namespace), None, RunInfo)
        targets = {kind: getattr(keys, f"{kind}_key")(namespace) for kind in FLOOD_KINDS}
        started, sent = time.monotonic(), 0
        while info is not None and not stop.is_set():
            due = min(int((time.monotonic() - started) * rate), sent + _FLOOD_BATCH)
            for n in range(sent, due):
                kind = kinds[n % len(kinds)]
                payload, attachment = _flood_query(kind, info, n)
                # a ring of one, dropped at once: replies are discarded (a callback costs a thread)
                session.get(
                    targets[kind],
                    zenoh.handlers.RingChannel(1),
                    payload=payload,
                    attachment=attachment,
                    timeout=5,
                )
            sent = max(sent, due)
            time.sleep(0.001)
    sent_to.put(sent)


def _flood_query(kind: str, info: RunInfo, n: int) -> tuple[bytes | None, bytes | None]:
    worker_id = f"flood-{os.getpid()}-{n}"
    if kind == "hello":
        hello = Hello(worker_id, package_version(), info.noise_checksum, STANDIN_FINGERPRINT, nonce="ab" * 16)
        return encode(hello), None
    if kind == "work":
        return encode(ResultBatch(())), encode(WorkRequest(worker_id, info.epoch, 8, "00" * 16))
    return None, None


def time_to_admission(connect: str, namespace: str, options: SessionOptions, answer: ProcessQueue) -> None:
    """A genuine worker's hello (its token first), retried as a worker retries, timed until accepted;
    puts the seconds it took on ``answer``."""
    worker_id = f"genuine-{secrets.token_hex(3)}"
    with zenoh.open(client_config(connect, options)) as session:
        token = session.liveliness().declare_token(keys.worker_token_key(namespace, worker_id))
        started, delay = time.monotonic(), 0.25
        while True:
            info = _first(session, keys.info_key(namespace), None, RunInfo)
            hello = info and Hello(worker_id, package_version(), info.noise_checksum, STANDIN_FINGERPRINT)
            reply = _first(session, keys.hello_key(namespace), hello, HelloReply) if hello else None
            if reply is not None and reply.accepted:
                answer.put(time.monotonic() - started)
                token.undeclare()
                return
            time.sleep(delay)  # worker.client's backoff
            delay = min(2 * delay, 2.0)


def _first(session: zenoh.Session, key: str, message: Any, expected: type) -> Any:
    payload = None if message is None else encode(message)
    for reply in session.get(key, payload=payload, timeout=5):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), expected)
    return None
