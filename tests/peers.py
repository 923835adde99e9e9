"""Zenoh clients speaking the worker protocol, for service and security tests.

``Peer`` is hand-driven: each step a real worker takes (info, liveliness token,
hello, work, params) is one method, so a test can leave steps out, repeat them or
forge them, as an attacker would.  ``StandinPool`` runs stand-in workers
(``poet_zenoh.testing``) in threads.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import zenoh

from poet_zenoh.testing import STANDIN_FINGERPRINT, fake_rewards, run_standin
from protocol import keys
from protocol.messages import (
    Hello,
    HelloReply,
    Job,
    JobBatch,
    JobResult,
    Message,
    ParamsRequest,
    ResultBatch,
    RunInfo,
    WorkRequest,
    decode,
    encode,
)
from protocol.transport import SessionOptions, client_config


class Peer:
    """One client session and the liveliness tokens it declared."""

    def __init__(self, endpoint: str, options: SessionOptions, namespace: str) -> None:
        self.namespace = namespace
        self.session = zenoh.open(client_config(endpoint, options))
        self.tokens: dict[str, zenoh.LivelinessToken] = {}

    def __enter__(self) -> Peer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.tokens.clear()
        self.session.close()

    def ask(
        self,
        key: str,
        payload: bytes | Message | None = None,
        attachment: bytes | Message | None = None,
        timeout=5.0,
    ) -> zenoh.Reply | None:
        """The first reply to one query, or None."""
        payload = encode(payload) if payload is not None and not isinstance(payload, bytes) else payload
        attachment = (
            encode(attachment) if attachment is not None and not isinstance(attachment, bytes) else attachment
        )
        replies = list(self.session.get(key, payload=payload, attachment=attachment, timeout=timeout))
        return replies[0] if replies else None

    def info(self) -> RunInfo:
        return decode(self.ask(keys.info_key(self.namespace)).ok.payload.to_bytes(), RunInfo)

    def token(self, worker_id: str) -> None:
        self.tokens[worker_id] = self.session.liveliness().declare_token(
            keys.worker_token_key(self.namespace, worker_id)
        )

    def drop_token(self, worker_id: str) -> None:
        self.tokens.pop(worker_id).undeclare()

    def hello(self, worker_id: str, package: str, token: bool = True, **changes) -> HelloReply:
        """Info and hello as a worker does them: its liveliness token first, unless ``token`` is False."""
        info = self.info()
        if token and worker_id not in self.tokens:
            self.token(worker_id)
        fields = {
            "package": package,
            "noise_checksum": info.noise_checksum,
            "fingerprint": STANDIN_FINGERPRINT,
            "nonce": "ab" * 16,
            **changes,
        }
        reply = self.ask(keys.hello_key(self.namespace), Hello(worker_id, **fields))
        return decode(reply.ok.payload.to_bytes(), HelloReply)

    def work(
        self, worker_id: str, hello: HelloReply, want: int, results: tuple[JobResult, ...] = (), **changes
    ) -> JobBatch | str:
        """One work request; the job batch, or the text of an error reply."""
        fields = {"epoch": hello.epoch, "session": hello.session, **changes}
        request = WorkRequest(worker_id, want=want, **fields)
        reply = self.ask(keys.work_key(self.namespace), ResultBatch(results), request)
        if reply.ok is None:
            return reply.err.payload.to_bytes().decode()
        return decode(reply.ok.payload.to_bytes(), JobBatch)

    def params(self, worker_id: str, hello: HelloReply, name: str) -> zenoh.Reply:
        return self.ask(keys.params_key(self.namespace), ParamsRequest(name, worker_id, hello.session))


class StandinPool:
    """Stand-in worker threads of one service; ``close`` stops the service and joins them."""

    def __init__(self, endpoint: str, namespace: str, options: SessionOptions, service=None) -> None:
        self.endpoint, self.namespace, self.options, self.service = endpoint, namespace, options, service
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []
        self.ids: set[str] = set()

    def add(
        self,
        count: int = 1,
        want: int = 4,
        rewards: Callable[[Job], np.ndarray] = fake_rewards,
        worker_id: str | None = None,
    ) -> None:
        for _ in range(count):
            args = (self.endpoint, self.namespace, self.stop, self.options, want, rewards, worker_id)
            self.threads.append(threading.Thread(target=run_standin, args=args))
            self.threads[-1].start()
            if worker_id is not None:
                self.ids.add(worker_id)

    def joined(self, workers: dict[str, Callable]) -> bool:
        """Whether stand-ins of all these ids were added."""
        return set(workers) <= self.ids

    def close(self) -> None:
        self.stop.set()
        if self.service is not None:
            self.service.close()  # answers the stand-ins' held polls at once
        for thread in self.threads:
            thread.join(timeout=15)
