"""Who may work for the run: hellos, session keys, the rollout fingerprint, limits and bans.

A worker process takes part only after (1) its Zenoh session authenticated with the
run's secret, (2) a liveliness token for its id is live (the service checks that),
and (3) its hello matched the run (protocol, package, noise table, rollout
fingerprint).  It then gets a random session key that every later request must
carry, and a hello for an id already admitted must carry it too: an id, which other
workers may learn, proves nothing by itself.  Its token going away removes it (and
re-queues its jobs).  Banned ids are refused for good.  No network and no threads
here: the service's dispatcher thread calls it.

The run's rollout fingerprint is settled before any remote worker is admitted: given
(computed on the coordinator's host, named by the user, or stored with the run), or
else taken from the first of the coordinator's own (trusted) workers, remote hellos
waiting until then.  No remote worker ever decides it, so none can lock the honest
workers out with a made-up one; a worker whose fingerprint differs is refused for
good, both values named.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass

from protocol.credentials import same_text
from protocol.messages import PROTOCOL_VERSION, SESSION_HEX, Hello

DEFAULT_MAX_WORKERS = 1024
HELLO_TOKEN_WAIT_S = 3.0  # a hello waits this long for its liveliness token


@dataclass(frozen=True)
class WorkerRecord:
    """An admitted worker process.  ``trusted``: started by this coordinator itself."""

    worker_id: str
    host: str
    session: str
    trusted: bool
    fingerprint: str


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


@dataclass(frozen=True)
class RunMatch:
    """What every worker of the run must match: versions and the noise table."""

    package: str
    noise_checksum: str
    noise_seed: int
    noise_size: int


class WorkerRegistry:
    """The run's workers, their session keys, the run's fingerprint, and the banned ones."""

    def __init__(
        self,
        match: RunMatch,
        local_key: str,
        max_workers: int = DEFAULT_MAX_WORKERS,
        bans: tuple[Ban, ...] = (),
        fingerprint: str | None = None,
    ) -> None:
        if max_workers < 1:
            raise ValueError(f"max_workers must be >= 1, got {max_workers}")
        self.match = match
        self.local_key = local_key
        self.max_workers = max_workers
        self.fingerprint = fingerprint  # None: the first trusted worker's settles it
        self.workers: dict[str, WorkerRecord] = {}
        self.untrusted = 0  # how many of them are not local: kept as a number other threads may read
        self.banned: dict[str, Ban] = {ban.worker_id: ban for ban in bans}

    # ------------------------------------------------------------ hello

    def refusal(self, hello: Hello) -> Refusal | None:
        """Why this hello cannot be admitted now, or None.  Names what differs, never a secret."""
        if hello.worker_id in self.banned:
            return self._banned(hello.worker_id)
        trusted = bool(hello.local_key)
        if trusted and not same_text(hello.local_key, self.local_key):
            return Refusal("bad_local_key", "its local-worker key is not this coordinator's")
        mismatch = self._mismatch(hello)
        if mismatch:
            return Refusal("mismatch", mismatch, final=True)
        if self.fingerprint is None and not trusted:
            return Refusal("fingerprint_unsettled", UNSETTLED)
        if self.fingerprint is not None and hello.fingerprint != self.fingerprint:
            return Refusal("fingerprint", _fingerprint_text(hello.fingerprint, self.fingerprint), final=True)
        record = self.workers.get(hello.worker_id)
        if record is not None and not same_text(hello.session, record.session):
            return Refusal("id_taken", f"worker id {hello.worker_id} belongs to a connected worker")
        if record is None and len(self.workers) >= self.max_workers:
            return Refusal("run_full", f"the run already has its maximum of {self.max_workers} workers")
        return None

    def _mismatch(self, hello: Hello) -> str:
        match, differences = self.match, []
        if hello.protocol != PROTOCOL_VERSION:
            differences.append(f"protocol version: worker {hello.protocol}, coordinator {PROTOCOL_VERSION}")
        if hello.package != match.package:
            differences.append(f"package version: worker {hello.package}, coordinator {match.package}")
        if hello.noise_checksum != match.noise_checksum:
            differences.append(
                f"noise table checksum: worker {hello.noise_checksum} differs from the run's table "
                f"(seed {match.noise_seed}, size {match.noise_size})"
            )
        return "; ".join(differences)

    def admit(self, hello: Hello) -> WorkerRecord:
        """Admit a worker whose hello has no ``refusal`` (its token checked by the caller); it gets
        a new session key, and if it is the first trusted one, settles the run's fingerprint."""
        trusted = bool(hello.local_key)
        if self.fingerprint is None:  # only a trusted worker gets here (``refusal``)
            self.fingerprint = hello.fingerprint
        session = secrets.token_hex(SESSION_HEX // 2)
        record = WorkerRecord(hello.worker_id, hello.host, session, trusted, hello.fingerprint)
        self.remove(hello.worker_id)  # a worker saying hello again: its new key replaces the old
        self.workers[hello.worker_id] = record
        self.untrusted += not record.trusted
        return record

    def remove(self, worker_id: str) -> WorkerRecord | None:
        """A worker leaves (its token is gone, or it was removed); returns its record if it was admitted."""
        record = self.workers.pop(worker_id, None)
        if record is not None:
            self.untrusted -= not record.trusted
        return record

    # ------------------------------------------------------------ requests

    def authenticate(self, worker_id: str, session: str) -> WorkerRecord | Refusal:
        """The admitted worker a request comes from, or why it is refused."""
        if worker_id in self.banned:
            return self._banned(worker_id)
        record = self.workers.get(worker_id)
        if record is None:
            return Refusal("unknown_worker", f"unknown worker {worker_id}: say hello")
        if not same_text(session, record.session):
            return Refusal("bad_session_key", f"wrong session key for worker {worker_id}: say hello")
        return record

    # ------------------------------------------------------------ bans

    def ban(self, worker_id: str, host: str, reason: str) -> Ban:
        ban = Ban(worker_id, host, reason, time.time())
        self.banned[worker_id] = ban
        self.remove(worker_id)
        return ban

    def _banned(self, worker_id: str) -> Refusal:
        reason = f"this worker was banned from the run: {self.banned[worker_id].reason}"
        return Refusal("banned", reason, final=True)

    def connected_other_than(self, exclude: frozenset[str]) -> bool:
        """Whether any admitted worker outside ``exclude`` is connected (could run a check)."""
        return any(worker_id not in exclude for worker_id in self.workers)

    def trusted_connected(self) -> bool:
        """Whether one of this coordinator's own workers is connected (it can settle a dispute)."""
        return self.untrusted < len(self.workers)


UNSETTLED = (
    "the run's rollout fingerprint is not settled yet (the coordinator's own workers settle it as they "
    "start); try again"
)


def _fingerprint_text(fingerprint: str, reference: str) -> str:
    return (
        f"rollout fingerprint: worker {fingerprint or '(none)'}, this run {reference} (this host computes "
        "episodes differently from the run's: another CPU kind, NumPy or Box2D build)"
    )
