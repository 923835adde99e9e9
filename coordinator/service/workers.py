"""Who may work for the run: hellos, liveliness tokens, session keys, limits and bans.

A worker process takes part only after (1) its Zenoh session authenticated with the
run's secret, (2) it declared its liveliness token, and (3) its hello matched the
run (protocol, package, noise table, rollout fingerprint).  It then gets a random
session key that every later request must carry: its id alone, which other workers
can guess, proves nothing.  Its token going away removes it (and re-queues its jobs).
Banned workers are refused for good.  No network and no threads here: the service's
dispatcher thread calls it.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass

from protocol.credentials import same_text
from protocol.messages import PROTOCOL_VERSION, SESSION_HEX, Hello
from protocol.noise_table import NoiseTable

DEFAULT_MAX_WORKERS = 1024
HELLO_TOKEN_WAIT_S = 3.0  # a hello waits this long for its liveliness token
TOKENS_PER_WORKER = 4


@dataclass(frozen=True)
class WorkerRecord:
    """An admitted worker process.  ``trusted``: started by this coordinator itself."""

    worker_id: str
    host: str
    session: str
    trusted: bool


@dataclass(frozen=True)
class Ban:
    """A worker excluded from the run, and why (kept in the run's database)."""

    worker_id: str
    host: str
    reason: str
    at: float


@dataclass(frozen=True)
class Refusal:
    """Why a hello or request is refused; ``final``: trying again cannot help."""

    code: str
    reason: str
    final: bool = False


class WorkerRegistry:
    """The run's workers, their tokens and session keys, and the banned ones."""

    def __init__(
        self,
        table: NoiseTable,
        package: str,
        local_key: str,
        max_workers: int = DEFAULT_MAX_WORKERS,
        bans: tuple[Ban, ...] = (),
    ) -> None:
        if max_workers < 1:
            raise ValueError(f"max_workers must be >= 1, got {max_workers}")
        self.table = table
        self.package = package
        self.local_key = local_key
        self.max_workers = max_workers
        self.max_tokens = TOKENS_PER_WORKER * max_workers  # tokens of workers admitted or on their way
        self.fingerprint = ""  # set by the first admitted worker; later ones must match it
        self.workers: dict[str, WorkerRecord] = {}
        self.untrusted = 0  # how many of them are not local: kept as a number other threads may read
        self.tokens: set[str] = set()
        self.banned: dict[str, Ban] = {ban.worker_id: ban for ban in bans}

    # ------------------------------------------------------------ hello

    def refusal(self, hello: Hello) -> Refusal | None:
        """Why this hello cannot be admitted now, or None.  Names what differs, never a secret."""
        ban = self.banned.get(hello.worker_id)
        if ban is not None:
            return Refusal("banned", f"this worker was banned from the run: {ban.reason}", final=True)
        mismatch = self._mismatch(hello)
        if mismatch:
            return Refusal("mismatch", mismatch, final=True)
        if hello.local_key and not same_text(hello.local_key, self.local_key):
            return Refusal("bad_local_key", "its local-worker key is not this coordinator's")
        if hello.worker_id not in self.workers and len(self.workers) >= self.max_workers:
            return Refusal("run_full", f"the run already has its maximum of {self.max_workers} workers")
        return None

    def _mismatch(self, hello: Hello) -> str:
        differences = []
        if hello.protocol != PROTOCOL_VERSION:
            differences.append(f"protocol version: worker {hello.protocol}, coordinator {PROTOCOL_VERSION}")
        if hello.package != self.package:
            differences.append(f"package version: worker {hello.package}, coordinator {self.package}")
        if self.fingerprint and hello.fingerprint != self.fingerprint:
            differences.append(
                f"rollout fingerprint: worker {hello.fingerprint} differs from this run's workers' "
                "(this host computes episodes differently: another CPU kind, NumPy or Box2D build)"
            )
        if hello.noise_checksum != self.table.checksum:
            differences.append(
                f"noise table checksum: worker {hello.noise_checksum} differs from the run's table "
                f"(seed {self.table.seed}, size {self.table.size})"
            )
        return "; ".join(differences)

    def has_token(self, worker_id: str) -> bool:
        return worker_id in self.tokens

    def admit(self, hello: Hello) -> WorkerRecord:
        """Admit a worker whose hello has no ``refusal`` (so a local key in it is this coordinator's)
        and whose token is live; it gets a new session key."""
        self.fingerprint = self.fingerprint or hello.fingerprint
        record = WorkerRecord(
            hello.worker_id, hello.host, secrets.token_hex(SESSION_HEX // 2), trusted=bool(hello.local_key)
        )
        self._remove(hello.worker_id)  # a worker saying hello again gets a new session key
        self.workers[hello.worker_id] = record
        self.untrusted += not record.trusted
        return record

    def _remove(self, worker_id: str) -> WorkerRecord | None:
        record = self.workers.pop(worker_id, None)
        if record is not None:
            self.untrusted -= not record.trusted
        return record

    # ------------------------------------------------------------ requests

    def authenticate(self, worker_id: str, session: str) -> WorkerRecord | Refusal:
        """The admitted worker a request comes from, or why it is refused."""
        if worker_id in self.banned:
            return Refusal("banned", f"this worker was banned from the run: {self.banned[worker_id].reason}")
        record = self.workers.get(worker_id)
        if record is None:
            return Refusal("unknown_worker", f"unknown worker {worker_id}: say hello")
        if not same_text(session, record.session):
            return Refusal("bad_session_key", f"wrong session key for worker {worker_id}: say hello")
        return record

    # ------------------------------------------------------------ tokens and bans

    def token_declared(self, worker_id: str) -> bool:
        """Note a live token; False (ignored) beyond ``max_tokens``, so tokens cannot fill memory."""
        if len(self.tokens) >= self.max_tokens:
            return False
        self.tokens.add(worker_id)
        return True

    def token_dropped(self, worker_id: str) -> WorkerRecord | None:
        """The worker's token is gone: it leaves the run; returns its record if it was admitted."""
        self.tokens.discard(worker_id)
        return self._remove(worker_id)

    def ban(self, worker_id: str, host: str, reason: str) -> Ban:
        ban = Ban(worker_id, host, reason, time.time())
        self.banned[worker_id] = ban
        self._remove(worker_id)
        return ban

    def connected_other_than(self, exclude: frozenset[str]) -> bool:
        """Whether any admitted worker outside ``exclude`` is connected (could run a check)."""
        return any(worker_id not in exclude for worker_id in self.workers)
