"""A stand-in worker that speaks the real protocol but answers jobs instantly.

Its "rollouts" are a cheap deterministic function of the job, so the coordinator's
scheduling and transport can be tested and benchmarked without Box2D.  It trusts
the coordinator's noise checksum instead of building the table.  It authenticates
like a real worker (the session options: secret, TLS) and is an untrusted, remote
worker to the coordinator, so verification checks its results.
"""

from __future__ import annotations

import os
import secrets
import threading
from collections.abc import Callable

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

GET_TIMEOUT_S = 5.0
STANDIN_FINGERPRINT = "standin"  # their rollouts are no episodes: a service they serve expects this one


def fake_rewards(job: Job) -> np.ndarray:
    """A deterministic stand-in for a job's episode rewards."""
    if job.kind == "eval":
        return np.array([float(job.env.seed % 97) + len(job.params)])
    plus = np.sin(job.offsets.astype(np.float64)) * 100.0
    return np.stack([plus, -plus], axis=1).reshape(-1)


def _open(connect: str, options: SessionOptions, stop: threading.Event) -> zenoh.Session | None:
    """A session with the coordinator, tried again until ``stop`` (hundreds may connect at once)."""
    while not stop.is_set():
        try:
            return zenoh.open(client_config(connect, options))
        except zenoh.ZError:
            continue
    return None


def _ask(session: zenoh.Session, key: str, message=None, attachment=None):
    payload = encode(message) if message is not None else None
    extra = encode(attachment) if attachment is not None else None
    for reply in session.get(key, payload=payload, attachment=extra, timeout=GET_TIMEOUT_S):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes())
    return None


def run_standin(
    connect: str,
    namespace: str,
    stop: threading.Event,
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
    stop,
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
