"""The rollout service: hands jobs to workers over Zenoh and collects their results.

The coordinator's Zenoh session is a router that workers (clients) connect to.  It
serves four queryables under the run's namespace (``protocol.keys``): ``info``,
``hello``, ``work`` (long poll: results in, the next batch out) and ``params``.
Zenoh callbacks only put the query on a queue; one dispatcher thread owns all state
(the ``Scheduler``, the workers, the held polls), so there are no locks around it and
a slow or malicious message can never stall Zenoh's own threads.

The algorithm calls ``run(jobs)`` (from any thread): it blocks until every job has a
result and returns them in job order.  Several environments' jobs submitted in one
call (or in concurrent calls) are in flight together, so no worker idles while any
work is left.  Nothing a peer sends can crash the service: every malformed message is
refused with a logged reason and counted in ``counters``.
"""

from __future__ import annotations

import logging
import queue
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import zenoh

from coordinator.scheduler import Scheduler, Ticket
from protocol import keys
from protocol.messages import (
    PROTOCOL_VERSION,
    Hello,
    HelloReply,
    Job,
    JobBatch,
    JobResult,
    ParamsReply,
    ParamsRequest,
    ProtocolError,
    RunInfo,
    WorkRequest,
    decode,
    encode,
    params_hash,
)
from protocol.noise_table import NoiseTable
from protocol.processes import package_version
from protocol.transport import router_config

log = logging.getLogger("poet.service")

POLL_HOLD_S = 2.0  # a held work request is answered (empty) after this; workers wait longer
DEFAULT_LEASE_S = 60.0
WAITING_NOTICE_S = 10.0
EXPIRY_PERIOD_S = 0.1


class ServiceError(RuntimeError):
    """The service cannot start (for example, its listen endpoint is taken or malformed)."""


@dataclass
class _Worker:
    processes: int
    package: str


@dataclass
class _HeldPoll:
    query: zenoh.Query
    worker_id: str
    want: int
    deadline: float


@dataclass(eq=False)  # compared by identity
class _Submission:
    jobs: Sequence[Job]
    done: threading.Event = field(default_factory=threading.Event)
    ticket: Ticket | None = None


class RolloutService:
    """A Zenoh router serving rollout jobs to any number of workers."""

    def __init__(
        self,
        listen: str,
        table: NoiseTable,
        namespace: str = keys.DEFAULT_NAMESPACE,
        lease_s: float = DEFAULT_LEASE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.listen = listen
        self.namespace = keys.check_namespace(namespace)
        self.table = table
        self.epoch = secrets.token_hex(6)
        self.package = package_version()
        self.fingerprint = ""  # set by the first accepted worker; later ones must match it
        self.scheduler = Scheduler(lease_s)
        self.counters: Counter[str] = Counter()
        self.workers: dict[str, _Worker] = {}
        self._clock = clock
        self._events: queue.Queue = queue.Queue()
        self._params: dict[str, bytes] = {}
        self._params_refs: Counter[str] = Counter()
        self._params_lock = threading.Lock()
        self._held: list[_HeldPoll] = []
        self._submissions: list[_Submission] = []
        self._session: zenoh.Session | None = None
        self._entities: list = []
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._last_notice = 0.0
        self._last_expiry = 0.0

    # ------------------------------------------------------------ lifecycle

    def start(self) -> RolloutService:
        """Open the router session and start serving; raises ServiceError if it cannot listen."""
        try:
            self._session = zenoh.open(router_config(self.listen))
        except (zenoh.ZError, ValueError) as error:
            raise ServiceError(f"cannot listen on {self.listen}: {error}") from None
        ns = self.namespace
        declare = self._session.declare_queryable
        self._entities = [
            declare(keys.info_key(ns), lambda q: self._events.put(("info", q))),
            declare(keys.hello_key(ns), lambda q: self._events.put(("hello", q))),
            declare(keys.work_key(ns), lambda q: self._events.put(("work", q))),
            declare(keys.params_key(ns), self._serve_params),
            self._session.liveliness().declare_subscriber(
                keys.workers_pattern(ns), lambda s: self._events.put(("liveliness", s)), history=True
            ),
        ]
        self._thread = threading.Thread(target=self._dispatch, name="poet-dispatcher", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving; pending ``run`` calls raise ServiceError."""
        self._stopping.set()
        self._events.put(("stop", None))
        if self._thread is not None:
            self._thread.join(timeout=5)
        for entity in self._entities:
            try:
                entity.undeclare()
            except zenoh.ZError as error:
                log.debug("undeclare failed: %s", error)
        self._entities = []
        if self._session is not None:
            try:
                self._session.close()
            except zenoh.ZError as error:  # seen: 'close operation timed out'
                log.warning("closing the Zenoh session failed: %s", error)
            self._session = None

    def __enter__(self) -> RolloutService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ the algorithm's side

    def add_params(self, params: np.ndarray) -> str:
        """Make a parameter vector fetchable by workers; returns its content hash."""
        raw = np.asarray(params, dtype="<f8").tobytes()
        name = params_hash(params)
        with self._params_lock:
            self._params[name] = raw
            self._params_refs[name] += 1
        return name

    def release_params(self, name: str) -> None:
        """Forget a parameter vector once no submitted job needs it any more."""
        with self._params_lock:
            self._params_refs[name] -= 1
            if self._params_refs[name] <= 0:
                del self._params_refs[name]
                self._params.pop(name, None)

    def run(self, jobs: Sequence[Job]) -> list[JobResult]:
        """Run jobs (their ``job_id`` is assigned here); results come back in job order."""
        if not jobs:
            return []
        submission = _Submission(jobs)
        self._events.put(("submit", submission))
        try:
            while not submission.done.wait(timeout=0.5):
                if self._stopping.is_set():
                    break
        except BaseException:  # Ctrl-C or SIGTERM while waiting: nobody wants these jobs now
            self._events.put(("withdraw", submission))
            raise
        ticket = submission.ticket
        if ticket is not None and ticket.error:
            raise ServiceError(ticket.error)
        if ticket is None or not ticket.done:
            raise ServiceError("the rollout service was closed while jobs were running")
        return ticket.ordered_results()

    @property
    def worker_count(self) -> int:
        return len(self.workers)

    @property
    def process_count(self) -> int:
        return sum(worker.processes for worker in self.workers.values())

    # ------------------------------------------------------------ dispatcher thread

    def _dispatch(self) -> None:
        handlers = {
            "info": self._on_info,
            "hello": self._on_hello,
            "work": self._on_work,
            "liveliness": self._on_liveliness,
            "submit": self._on_submit,
            "withdraw": self._on_withdraw,
        }
        while True:
            try:
                kind, item = self._events.get(timeout=0.1)
            except queue.Empty:
                kind, item = "tick", None
            if kind == "stop":
                break
            try:
                if kind != "tick":
                    handlers[kind](item)
                self._housekeeping()
            except Exception:  # the dispatcher must survive anything; log and go on
                self.counters["dispatcher_errors"] += 1
                log.exception("error while handling %s", kind)
        for poll in self._held:
            self._reply(poll.query, JobBatch(self.epoch))
        self._held = []
        for submission in self._submissions:
            submission.done.set()

    def _housekeeping(self) -> None:
        now = self._clock()
        if now - self._last_expiry >= EXPIRY_PERIOD_S:
            self._last_expiry = now
            if self.scheduler.expire(now):
                log.info("leases expired: jobs re-queued")
        still_held = []
        for poll in self._held:
            if poll.deadline <= now:
                self._reply(poll.query, JobBatch(self.epoch))
            else:
                still_held.append(poll)
        self._held = still_held
        self._serve_held(now)
        self._finish_submissions()
        if self.scheduler.pending and not self.workers and now - self._last_notice >= WAITING_NOTICE_S:
            self._last_notice = now
            log.warning(
                "waiting for workers: 0 connected, %d jobs pending, listening on %s (namespace %s)",
                self.scheduler.pending,
                self.listen,
                self.namespace,
            )

    def _serve_held(self, now: float) -> None:
        while self._held and self.scheduler.pending:
            poll = self._held.pop(0)
            jobs = self._take(poll.worker_id, poll.want, now)
            self._reply(poll.query, JobBatch(self.epoch, tuple(jobs)))

    def _take(self, worker_id: str, want: int, now: float) -> list[Job]:
        """Lease a worker what it wants, up to its share of the outstanding rollouts."""
        return self.scheduler.take(worker_id, want, now, self.scheduler.rollout_share(self.process_count))

    def _finish_submissions(self) -> None:
        open_ = []
        for submission in self._submissions:
            if submission.ticket is not None and submission.ticket.done:
                submission.done.set()
            else:
                open_.append(submission)
        self._submissions = open_

    def _on_submit(self, submission: _Submission) -> None:
        submission.ticket = self.scheduler.submit(submission.jobs)
        self._submissions.append(submission)

    def _on_withdraw(self, submission: _Submission) -> None:
        """Drop an interrupted submission's unfinished jobs (workers' late results are unknown)."""
        if submission in self._submissions:
            self._submissions.remove(submission)
            if submission.ticket is not None and not submission.ticket.done:
                self.scheduler.cancel(submission.ticket)

    def _payload(self, query: zenoh.Query, expected: type):
        if query.payload is None:
            raise ProtocolError("query without payload")
        return decode(query.payload.to_bytes(), expected)

    def _refuse(self, query: zenoh.Query, kind: str, error: Exception) -> None:
        self.counters[f"rejected_{kind}"] += 1
        log.warning("rejected %s message: %s", kind, error)
        self._reply_error(query, str(error))

    def _on_info(self, query: zenoh.Query) -> None:
        info = RunInfo(self.table.seed, self.table.size, self.table.checksum, self.epoch)
        self._reply(query, info)

    def _on_hello(self, query: zenoh.Query) -> None:
        try:
            hello = self._payload(query, Hello)
        except ProtocolError as error:
            self._refuse(query, "hello", error)
            return
        reason = self._hello_mismatch(hello)
        if reason:
            self.counters["hellos_refused"] += 1
            log.warning("refused worker %s: %s", hello.worker_id, reason)
            self._reply(query, HelloReply(False, reason, self.epoch))
            return
        self.fingerprint = self.fingerprint or hello.fingerprint  # the first worker sets the run's
        self.workers[hello.worker_id] = _Worker(hello.processes, hello.package)
        self.counters["hellos_accepted"] += 1
        log.info(
            "worker %s joined (%d processes); %d workers", hello.worker_id, hello.processes, len(self.workers)
        )
        self._reply(query, HelloReply(True, "", self.epoch))

    def _hello_mismatch(self, hello: Hello) -> str:
        differences = []
        if hello.protocol != PROTOCOL_VERSION:
            differences.append(f"protocol version: worker {hello.protocol}, coordinator {PROTOCOL_VERSION}")
        if hello.package != self.package:
            differences.append(f"package version: worker {hello.package}, coordinator {self.package}")
        if self.fingerprint and hello.fingerprint != self.fingerprint:
            differences.append(
                f"rollout fingerprint: worker {hello.fingerprint}, this run's workers {self.fingerprint} "
                "(this host computes episodes differently: another CPU kind, NumPy or Box2D build)"
            )
        if hello.noise_checksum != self.table.checksum:
            differences.append(
                f"noise table checksum: worker {hello.noise_checksum}, coordinator {self.table.checksum} "
                f"(seed {self.table.seed}, size {self.table.size})"
            )
        return "; ".join(differences)

    def _on_work(self, query: zenoh.Query) -> None:
        try:
            request = self._payload(query, WorkRequest)
        except ProtocolError as error:
            self._refuse(query, "work", error)
            return
        if request.epoch != self.epoch:
            self.counters["results_stale_epoch"] += len(request.results)
            self._reply(query, JobBatch(self.epoch, refused=f"stale epoch {request.epoch}: say hello again"))
            return
        worker = self.workers.get(request.worker_id)
        for result in request.results:
            outcome = self.scheduler.complete(result, request.worker_id)
            if outcome != "accepted":
                log.info("result for job %d from %s: %s", result.job_id, request.worker_id, outcome)
        for failure in request.failures:
            if self.scheduler.fail(failure.job_id, request.worker_id, failure.reason):
                log.warning(
                    "worker %s could not run job %d: %s", request.worker_id, failure.job_id, failure.reason
                )
        answered = {r.job_id for r in request.results} | {f.job_id for f in request.failures}
        if self.scheduler.abandoned(request.worker_id, answered):
            log.info("worker %s lost a batch (a reply that did not reach it); re-queued", request.worker_id)
        self._finish_submissions()
        if worker is None:
            self._reply(query, JobBatch(self.epoch, refused=f"unknown worker {request.worker_id}: say hello"))
            return
        jobs = self._take(request.worker_id, request.want, self._clock())
        if jobs or request.want == 0:
            self._reply(query, JobBatch(self.epoch, tuple(jobs)))
        else:
            self._held.append(_HeldPoll(query, request.worker_id, request.want, self._clock() + POLL_HOLD_S))

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        worker_id = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        if self.workers.pop(worker_id, None) is not None:
            lost = self.scheduler.worker_lost(worker_id)
            self._held = [poll for poll in self._held if poll.worker_id != worker_id]
            log.info("worker %s left; %d jobs re-queued; %d workers", worker_id, len(lost), len(self.workers))

    def _serve_params(self, query: zenoh.Query) -> None:
        """Answered in Zenoh's callback: a dictionary lookup, nothing more."""
        try:
            name = self._payload(query, ParamsRequest).params
        except ProtocolError as error:
            self.counters["rejected_params"] += 1
            self._reply_error(query, str(error))
            return
        with self._params_lock:
            raw = self._params.get(name)
        if raw is None:
            self._reply(query, ParamsReply(name, None, f"unknown parameters {name}"))
        else:
            self._reply(query, ParamsReply(name, np.frombuffer(raw, dtype="<f8")))

    def _reply(self, query: zenoh.Query, message) -> None:
        try:
            query.reply(query.key_expr, encode(message))
        except zenoh.ZError as error:
            self.counters["reply_failures"] += 1
            log.info("reply failed: %s", error)
        finally:
            query.drop()

    def _reply_error(self, query: zenoh.Query, text: str) -> None:
        try:
            query.reply_err(text.encode())
        except zenoh.ZError as error:
            self.counters["reply_failures"] += 1
            log.info("error reply failed: %s", error)
        finally:
            query.drop()
