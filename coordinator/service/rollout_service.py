"""The rollout service: hands jobs to workers over Zenoh and collects their results.

The coordinator's Zenoh session is a router (``router.py``: authentication, access
control, limits) that workers (clients) connect to: on the user's ``--listen``
endpoint, and on a unix socket in a private directory for the coordinator's own
local workers.  It serves four queryables under the run's namespace
(``protocol.keys``): ``info``, ``hello``, ``work`` (long poll: results in, the next
batch out) and ``params``.  ``info`` and ``params`` are answered in Zenoh's callback
(a lookup each); hellos, work and liveliness changes are checked there and kept in
bounded inboxes (``intake``) that one dispatcher thread takes in batches between its
own typed events.  It owns all state, in three parts: who may work (``admission``),
which results may be committed (``vouching``, over ``verification``), and the jobs
(the ``Scheduler``, the held polls: this module), so there are no locks around it, and
no flood of queries can stall Zenoh's threads, grow memory without bound, or starve
dispatch.

Nothing from the network is trusted before it is checked, in this order: its size,
then who sent it (an admitted worker of this epoch with its session key and live
liveliness token), then, and only then, the results it carries, each of which must
come from the worker that was leased its job.  Every refusal and drop is counted by
reason (``counters``) and logged at most once a minute per reason.

The algorithm calls ``run(jobs)`` (from any thread): it blocks until every job has a
result and returns them in job order.  Several environments' jobs submitted in one
call (or in concurrent calls) are in flight together, so no worker idles while any
work is left.  With verification on, the algorithm also asks which of the results it
got are vouched for (``vouched_through``) before it commits them, and which remote
workers' results each iteration used (``take_contributors``); when a worker is
caught lying, every blocked or later call raises ``ResultsRevoked`` naming it until
the algorithm has gone back to before its first result (``rewound``).
"""

from __future__ import annotations

import logging
import queue
import secrets
import shutil
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from random import SystemRandom

import numpy as np
import zenoh

from coordinator.service import replies
from coordinator.service.admission import Admission
from coordinator.service.intake import Intake
from coordinator.service.params import ParamsStore
from coordinator.service.rollouts import ResultsRevoked
from coordinator.service.router import open_router
from coordinator.service.scheduler import Outcome, Scheduler, Ticket
from coordinator.service.tally import Tally
from coordinator.service.verification import DEFAULT_VERIFY_FRACTION, Verdict, Verifier
from coordinator.service.vouching import Vouching, VouchWaiter, ban_reason
from coordinator.service.workers import (
    DEFAULT_MAX_WORKERS,
    Ban,
    Refusal,
    RunMatch,
    WorkerRecord,
    WorkerRegistry,
)
from protocol import keys
from protocol.credentials import same_text
from protocol.errors import PoetError
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    Job,
    JobBatch,
    JobResult,
    ParamsReply,
    ParamsRequest,
    ProtocolError,
    ResultBatch,
    RunInfo,
    WorkRequest,
    results_allowance,
)
from protocol.noise_table import NoiseTable
from protocol.processes import package_version
from protocol.transport import SessionOptions, TransportError, zenoh_text

log = logging.getLogger("poet.service")
_SHUFFLE = SystemRandom()  # batch orders no worker can predict

POLL_HOLD_S = 2.0  # a held work request is answered (empty) after this; workers wait longer
DEFAULT_LEASE_S = 60.0
# A worker takes about 5 s of jobs at a time (worker.rollouts.jobs.BatchSizer) and its results count
# only while it holds their leases: a shorter lease would run out under every batch, and the
# jobs would be handed out again and again with no result ever counting.
MIN_LEASE_S = 10.0
WAITING_NOTICE_S = 10.0
EXPIRY_PERIOD_S = 0.1
HELLO_BATCH = 32  # hellos the dispatcher admits between its other events
WAIT_CALLBACK_S = 5.0  # how often a caller blocked in run() has ``while_waiting`` called


class ServiceError(PoetError, RuntimeError):
    """The service cannot start (for example, its listen endpoint is taken or malformed)."""


@dataclass(frozen=True)
class _Checks:
    """What verification needs of the service: checks queued, their parameters kept, arbiters."""

    scheduler: Scheduler
    params: ParamsStore
    registry: WorkerRegistry

    def submit(self, job: Job, exclude: frozenset[str], trusted_only: bool) -> int:
        return self.scheduler.submit_check(job, exclude, trusted_only)

    def cancel(self, check_id: int) -> None:
        self.scheduler.cancel_check(check_id)

    def hold(self, job: Job) -> None:
        self.params.hold(job.params)

    def release(self, job: Job) -> None:
        self.params.release(job.params)

    def trusted_available(self) -> bool:
        return self.registry.trusted_connected()


@dataclass
class _HeldPoll:
    query: zenoh.Query
    worker_id: str
    want: int
    deadline: float


# The dispatcher's events: each put on its queue by another thread (or by itself), each handled
# by the method of the same name in ``RolloutService._handlers``.


@dataclass(eq=False)  # compared by identity
class _Submission:
    """The algorithm's jobs, until all have results (or they are revoked)."""

    jobs: Sequence[Job]
    done: threading.Event = field(default_factory=threading.Event)
    ticket: Ticket | None = None
    revoked: frozenset[str] | None = None  # the banned workers, if its results were revoked


@dataclass(frozen=True)
class _Withdraw:
    """An interrupted submission's caller gave up on it."""

    submission: _Submission


@dataclass(frozen=True)
class _Force:
    """Have the results up to ``mark`` checked at once."""

    mark: int


@dataclass(frozen=True)
class _Rewound:
    """The algorithm went back from these banned workers' results."""

    workers: frozenset[str]


@dataclass(eq=False)
class _CountersRequest:
    done: threading.Event = field(default_factory=threading.Event)
    counts: Counter[str] = field(default_factory=Counter)


@dataclass(eq=False)
class _FingerprintRequest:
    fingerprint: str
    done: threading.Event = field(default_factory=threading.Event)


@dataclass(frozen=True)
class _IntakeReady:
    """The Zenoh callbacks kept something (``intake``)."""


@dataclass(frozen=True)
class _Stop:
    pass


class RolloutService:
    """A Zenoh router serving rollout jobs to any number of workers (``Rollouts``)."""

    def __init__(
        self,
        listen: str | None,
        table: NoiseTable,
        options: SessionOptions,
        namespace: str = keys.DEFAULT_NAMESPACE,
        lease_s: float = DEFAULT_LEASE_S,
        verify_fraction: float = DEFAULT_VERIFY_FRACTION,
        max_workers: int = DEFAULT_MAX_WORKERS,
        bans: tuple[Ban, ...] = (),
        fingerprint: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``listen``: the endpoint other machines' workers connect to (None: only this machine's, over
        the unix socket); ``fingerprint``: the rollout fingerprint every worker must show (None: the
        first of this coordinator's own workers settles it, remote ones waiting until then)."""
        self.listen = listen
        self.options = options
        self.namespace = keys.check_namespace(namespace)
        self.table = table
        self.epoch = secrets.token_hex(6)
        self.package = package_version()
        self.local_key = secrets.token_hex(16)  # proves a hello comes from one of our local workers
        self.local_endpoint = ""
        self.scheduler = Scheduler(lease_s)
        self.params = ParamsStore()
        match = RunMatch(self.package, table.checksum, table.seed, table.size)
        self.registry = WorkerRegistry(match, self.local_key, max_workers, bans, fingerprint)
        self.verifier = Verifier(verify_fraction, _Checks(self.scheduler, self.params, self.registry))
        self.tally = Tally(log)
        self.vouching = Vouching(self.verifier, self.registry, self.tally, clock)
        self.new_bans: queue.SimpleQueue[Ban] = queue.SimpleQueue()  # for the owner to persist
        self.while_waiting: Callable[[], None] | None = None  # called now and then from a blocked run()
        self._clock = clock
        self._events: queue.Queue = queue.Queue()
        self.intake = Intake(self.tally, self.epoch, options.secret, lambda: self._events.put(_IntakeReady()))
        self.admission = Admission(
            self.registry, self.intake, self.tally, self.namespace, options.secret, self._worker_changed
        )
        self._info = RunInfo(table.seed, table.size, table.checksum, self.epoch)
        # One held poll per worker, oldest first (so in deadline order): a worker's own poll, and the
        # ones that expire, are found without looking at the others.
        self._held: dict[str, _HeldPoll] = {}
        self._submissions: list[_Submission] = []
        self._wire_ids: dict[str, dict[int, int]] = {}  # worker -> the ids its current batch wears
        self._handlers: dict[type, Callable] = {
            _IntakeReady: self._on_intake,
            _Submission: self._on_submit,
            _Withdraw: self._on_withdraw,
            VouchWaiter: self.vouching.wait,
            _Force: lambda event: self.vouching.force(event.mark),
            _Rewound: lambda event: self.vouching.rewound(event.workers),
            _CountersRequest: self._on_counters,
            _FingerprintRequest: self._on_fingerprint,
        }
        self._runtime_dir: Path | None = None
        self._session: zenoh.Session | None = None
        self._entities: list = []
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._joined = threading.Condition()  # notified whenever a worker is admitted
        self._last_notice = 0.0
        self._last_expiry = 0.0

    # ------------------------------------------------------------ lifecycle

    def start(self) -> RolloutService:
        """Open the router session and start serving; raises ServiceError if it cannot listen."""
        self._runtime_dir = Path(tempfile.mkdtemp(prefix="poet-coordinator-"))  # mode 0700
        self.local_endpoint = f"unixsock-stream/{self._runtime_dir / 'workers.sock'}"
        try:
            endpoints = [self.local_endpoint] if self.listen is None else [self.listen, self.local_endpoint]
            self._session = open_router(
                endpoints,
                self.options,
                self.namespace,
                self._runtime_dir,
                self.registry.max_workers,
            )
        except (zenoh.ZError, TransportError, ValueError) as error:
            self._remove_runtime_dir()
            raise ServiceError(_listen_problem(self.listen or self.local_endpoint, error)) from None
        ns = self.namespace
        declare = self._session.declare_queryable
        self._entities = [
            declare(keys.info_key(ns), self._serve_info),
            declare(keys.hello_key(ns), self.intake.on_hello),
            declare(keys.work_key(ns), self.intake.on_work),
            declare(keys.params_key(ns), self._serve_params),
            self._session.liveliness().declare_subscriber(
                keys.workers_pattern(ns), self.intake.on_liveliness, history=True
            ),
        ]
        self._thread = threading.Thread(target=self._dispatch, name="poet-dispatcher", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving; pending ``run`` calls raise ServiceError."""
        self._stopping.set()
        self._events.put(_Stop())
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
        self._remove_runtime_dir()

    def _remove_runtime_dir(self) -> None:
        if self._runtime_dir is not None:
            shutil.rmtree(self._runtime_dir, ignore_errors=True)
            self._runtime_dir = None

    def __enter__(self) -> RolloutService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ the algorithm's side

    def add_params(self, params: np.ndarray) -> str:
        """Make a parameter vector fetchable by workers; returns its content hash."""
        return self.params.add(params)

    def release_params(self, name: str) -> None:
        """The caller's jobs no longer need a parameter vector (checks may keep it a while)."""
        self.params.release(name)

    def run(self, jobs: Sequence[Job]) -> list[JobResult]:
        """Run jobs (their ``job_id`` is assigned here); results come back in job order."""
        if not jobs:
            return []
        submission = _Submission(jobs)
        self._events.put(submission)
        self._wait(submission.done, lambda: self._events.put(_Withdraw(submission)))
        if submission.revoked is not None:
            raise ResultsRevoked(submission.revoked)
        ticket = submission.ticket
        if ticket is not None and ticket.error:
            raise ServiceError(ticket.error)
        if ticket is None or not ticket.done:
            raise ServiceError("the rollout service was closed while jobs were running")
        return ticket.ordered_results()

    @property
    def result_mark(self) -> int:
        """The sequence number of the latest accepted result: what the caller has received so far."""
        return self.vouching.seq

    def vouched_through(self, mark: int) -> bool:
        """Whether every result up to ``mark`` is vouched for; ResultsRevoked if some never will be."""
        return self.vouching.vouched_through(mark)

    def take_contributors(self) -> frozenset[str]:
        """The remote workers whose results were accepted since the last call: at the end of an
        iteration, those it used (what a ban must undo, ``coordinator.storage.history``)."""
        return self.vouching.take_contributors()

    @property
    def revocations(self) -> int:
        """Times a ban voided results the algorithm had (each made it go back once)."""
        return self.vouching.revocations

    @property
    def fingerprint(self) -> str | None:
        """The run's rollout fingerprint, once settled (for the owner to store with the run)."""
        return self.registry.fingerprint

    def settle_fingerprint(self, fingerprint: str) -> None:
        """Make ``fingerprint`` the run's, unless one is settled already; returns once it is applied."""
        request = _FingerprintRequest(fingerprint)
        self._events.put(request)
        self._wait(request.done, lambda: None)

    def request_vouch(self, mark: int) -> None:
        """Have every result up to ``mark`` verified soon (checks at once), without waiting."""
        self._events.put(_Force(mark))

    def wait_vouched(self, mark: int) -> None:
        """Block until every result up to ``mark`` is vouched for (forcing checks)."""
        waiter = VouchWaiter(mark)
        self._events.put(waiter)
        self._wait(waiter.done, lambda: None)
        if waiter.revoked is not None:
            raise ResultsRevoked(waiter.revoked)
        if not self.vouched_through(mark):
            raise ServiceError("the rollout service was closed while results were being verified")

    def rewound(self, workers: frozenset[str]) -> None:
        """The algorithm dropped everything ``workers``' results reached (those of a ResultsRevoked):
        new results count again, unless more workers were banned meanwhile."""
        self._events.put(_Rewound(workers))

    def _wait(self, done: threading.Event, on_interrupt: Callable[[], None]) -> None:
        """Block until ``done``, calling ``while_waiting`` every ``WAIT_CALLBACK_S`` (a live status)."""
        called = time.monotonic()
        try:
            while not done.wait(timeout=0.5):
                if self._stopping.is_set():
                    break
                if self.while_waiting is not None and time.monotonic() - called >= WAIT_CALLBACK_S:
                    called = time.monotonic()
                    self.while_waiting()
        except BaseException:  # Ctrl-C or SIGTERM while waiting: nobody wants these jobs now
            on_interrupt()
            raise

    def wait_for_workers(self, count: int, timeout: float) -> bool:
        """Wait until at least ``count`` workers are admitted (False if ``timeout`` s pass first):
        for callers that need every worker of theirs taking part, as tests and benchmarks do."""
        with self._joined:
            return self._joined.wait_for(lambda: self.worker_count >= count, timeout)

    @property
    def worker_count(self) -> int:
        return len(self.registry.workers)

    @property
    def remote_workers(self) -> int:
        """Admitted workers that are not this coordinator's own (their results get verified)."""
        return self.registry.untrusted

    @property
    def verify_fraction(self) -> float:
        return self.verifier.fraction

    @property
    def counters(self) -> Counter[str]:
        """Refusals and drops by reason, and the scheduler's counts: a copy made by the dispatcher
        thread (which owns them), after every event queued before this call."""
        if self._thread is None or not self._thread.is_alive():
            return self._count_all()
        request = _CountersRequest()
        self._events.put(request)
        self._wait(request.done, lambda: None)
        return request.counts if request.done.is_set() else self._count_all()

    def _count_all(self) -> Counter[str]:
        with self.tally.lock:
            return Counter(self.tally.counts) + self.scheduler.counters

    # ------------------------------------------------------------ dispatcher thread

    def _dispatch(self) -> None:
        while True:
            try:
                event = self._events.get(timeout=0.1)
            except queue.Empty:
                event = None
            if isinstance(event, _Stop):
                break
            try:
                if event is not None:
                    self._handlers[type(event)](event)
                self._housekeeping()
            except Exception:  # the dispatcher must survive anything; log and go on
                self.tally.count("dispatcher_errors", level=logging.ERROR)
                log.exception("error while handling %s", type(event).__name__)
        for poll in self._held.values():
            self._reply(poll.query, JobBatch(self.epoch))
        for query in self.admission.close() + self.intake.drain():
            self._reply_error(query, "the coordinator is shutting down")
        self._held = {}
        for submission in self._submissions:
            submission.done.set()
        self.vouching.release_all()
        while not self._events.empty():  # a counters request that came too late is answered too
            event = self._events.get()
            if isinstance(event, _CountersRequest):
                self._on_counters(event)

    def _housekeeping(self) -> None:
        now = self._clock()
        periodic = now - self._last_expiry >= EXPIRY_PERIOD_S
        if periodic:
            self._last_expiry = now
            expired = self.scheduler.expire(now)
            if expired:
                self.tally.count("leases_expired", f"{len(expired)} jobs re-queued", n=len(expired))
            self.admission.expire(now)
        self.vouching.tick(now, periodic)  # workers come and go: checks nobody can run must not block
        while self._held:
            poll = next(iter(self._held.values()))
            if poll.deadline > now:
                break
            del self._held[poll.worker_id]
            self._reply(poll.query, JobBatch(self.epoch))
        self._serve_held(now)
        self._finish_submissions()  # which refreshes the vouched mark the waiters need
        if (
            self.scheduler.pending
            and not self.registry.workers
            and now - self._last_notice >= WAITING_NOTICE_S
        ):
            self._last_notice = now
            log.warning(
                "waiting for workers: 0 connected, %d jobs pending, listening on %s (namespace %s)",
                self.scheduler.pending,
                self.listen or self.local_endpoint,
                self.namespace,
            )

    def _serve_held(self, now: float) -> None:
        """Give waiting workers what they may take (a check never goes to its author)."""
        served = []
        for poll in self._held.values():
            if not self.scheduler.pending:
                break
            jobs = self._take(poll.worker_id, poll.want, now)
            if jobs:
                served.append(poll.worker_id)
                self._reply(poll.query, JobBatch(self.epoch, tuple(jobs)))
        for worker_id in served:
            del self._held[worker_id]

    def _finish_submissions(self) -> None:
        self.vouching.refresh()  # before a submission is done: its caller asks right after
        open_ = []
        for submission in self._submissions:
            if submission.ticket is not None and submission.ticket.done:
                submission.done.set()
            else:
                open_.append(submission)
        self._submissions = open_

    def _on_submit(self, submission: _Submission) -> None:
        revoked = self.vouching.revoked
        if revoked is not None:  # the algorithm has not gone back yet: these jobs belong to a dropped past
            submission.revoked = revoked
            submission.done.set()
            return
        submission.ticket = self.scheduler.submit(submission.jobs)
        self._submissions.append(submission)

    def _on_withdraw(self, event: _Withdraw) -> None:
        """Drop an interrupted submission's unfinished jobs (workers' late results are unknown)."""
        submission = event.submission
        if submission in self._submissions:
            self._submissions.remove(submission)
            if submission.ticket is not None and not submission.ticket.done:
                self.scheduler.cancel(submission.ticket)

    def _on_counters(self, request: _CountersRequest) -> None:
        request.counts = self._count_all()
        request.done.set()

    def _on_fingerprint(self, request: _FingerprintRequest) -> None:
        if self.registry.fingerprint is None:
            self.registry.fingerprint = request.fingerprint
        request.done.set()

    def _on_intake(self, _: _IntakeReady) -> None:
        """What the callbacks kept (``intake``): token changes, then work, then a batch of hellos."""
        taken = self.intake.take(HELLO_BATCH)
        for worker_id, change in taken.tokens.items():
            self.admission.token_change(worker_id, change)
        for query, request in taken.work:
            self._on_work(query, request)
        for query, hello in taken.hellos:
            self.admission.hello(query, hello, self._clock())
        if taken.more:  # the rest after the events queued meanwhile: admission never starves dispatch
            self._events.put(_IntakeReady())

    def _worker_changed(self, worker_id: str) -> int:
        """A worker was admitted (again), left or was banned: what it held goes back (how many jobs)."""
        lost = self.scheduler.worker_lost(worker_id)
        self._held.pop(worker_id, None)
        self._wire_ids.pop(worker_id, None)
        with self._joined:
            self._joined.notify_all()
        return len(lost)

    # ------------------------------------------------------------ verdicts

    def _judge(self, verdict: Verdict) -> None:
        """Ban the workers whose result differed, and revoke everything of theirs the algorithm has."""
        reason = ban_reason(verdict)
        for liar in verdict.liars:
            if liar.worker_id in self.registry.banned:  # another of its cases decided after its ban
                continue
            record = self.registry.workers.get(liar.worker_id)
            host = record.host if record is not None else "unknown"
            agreeing = ", ".join(verdict.agreeing) or "no two workers agreed"
            log.error("banned worker %s (host %s): %s (agreeing: %s)", liar.worker_id, host, reason, agreeing)
            self.new_bans.put(self.admission.ban(liar.worker_id, host, reason))
            revoked = self.vouching.revoke(liar.worker_id)
            log.warning("worker %s is banned: the run goes back to before its first result", liar.worker_id)
            for submission in self._submissions:
                if submission.ticket is not None:
                    self.scheduler.cancel(submission.ticket)
                submission.revoked = revoked
                submission.done.set()
            self._submissions = []

    # ------------------------------------------------------------ queries

    def _serve_info(self, query: zenoh.Query) -> None:
        """Answered in Zenoh's callback: the same message for everyone."""
        replies.send(query, self._info, self.tally)

    def _on_work(self, query: zenoh.Query, request: WorkRequest) -> None:
        """Sender (checked again: it may have left since), size against what it holds; only then its
        results, then more work."""
        worker = self._sender(request)
        if isinstance(worker, Refusal):
            self.tally.count(f"work_refused_{worker.code}", f"{request.worker_id}: {worker.reason}")
            self._reply(query, JobBatch(self.epoch, refused=worker.reason))
            return
        held, rollouts = self.scheduler.held_by(worker.worker_id)
        try:
            batch = replies.decoded(query.payload, "message", ResultBatch, results_allowance(held, rollouts))
            answers = len(batch.results) + len(batch.failures)
            if answers > held:
                raise ProtocolError(f"results: {answers} answers for the {held} jobs this worker holds")
        except ProtocolError as error:
            replies.refuse(query, "work", error, self.tally)
            return
        self._take_results(worker, batch)
        older = self._held.pop(worker.worker_id, None)
        if older is not None:  # one held poll per worker: an older one is answered empty
            self._reply(older.query, JobBatch(self.epoch))
            self.tally.count("polls_replaced", f"worker {worker.worker_id} asked again", level=logging.INFO)
        now = self._clock()
        taken = self._take(worker.worker_id, request.want, now) if request.want else []
        if taken or request.want == 0:
            self._reply(query, JobBatch(self.epoch, tuple(taken)))
        else:
            self._held[worker.worker_id] = _HeldPoll(query, worker.worker_id, request.want, now + POLL_HOLD_S)

    def _sender(self, request: WorkRequest) -> WorkerRecord | Refusal:
        if request.epoch != self.epoch:
            return Refusal("stale_epoch", f"stale epoch {request.epoch}: say hello again")
        return self.registry.authenticate(request.worker_id, request.session)

    def _take(self, worker_id: str, want: int, now: float) -> list[Job]:
        """Lease a worker what it wants, up to its share of the outstanding rollouts.

        The worker sees its jobs under fresh random ids and in a random order, so that
        nothing tells it which of them are checks.
        """
        record = self.registry.workers[worker_id]
        share = self.scheduler.rollout_share(self.worker_count)
        jobs = self.scheduler.take(worker_id, want, now, share, trusted=record.trusted)
        wire = {secrets.randbits(62): job for job in jobs}
        self._wire_ids[worker_id] = {wire_id: job.job_id for wire_id, job in wire.items()}
        shown = [replace(job, job_id=wire_id) for wire_id, job in wire.items()]
        _SHUFFLE.shuffle(shown)
        return shown

    def _take_results(self, worker: WorkerRecord, batch: ResultBatch) -> None:
        """Results and failures of an authenticated worker's last batch (under its jobs' wire ids)."""
        wire = self._wire_ids.pop(worker.worker_id, {})
        answered = set()
        for result in batch.results:
            job_id = wire.get(result.job_id, -1)
            answered.add(job_id)
            self._take_result(worker, replace(result, job_id=job_id))
        for failure in batch.failures:
            job_id = wire.get(failure.job_id, -1)
            answered.add(job_id)
            self._take_failure(worker, job_id, failure.reason)
        lost = self.scheduler.abandoned(worker.worker_id, answered)
        if lost:
            detail = f"worker {worker.worker_id}: {len(lost)} jobs re-queued"
            self.tally.count("batches_lost", detail, level=logging.INFO)
        self._finish_submissions()

    def _take_result(self, worker: WorkerRecord, result: JobResult) -> None:
        job_id, job = result.job_id, self.scheduler.job(result.job_id)
        check = self.scheduler.is_check(job_id)
        outcome = self.scheduler.complete(result, worker.worker_id)
        if outcome is Outcome.ACCEPTED:
            self.vouching.accepted(job, result, worker)
        elif outcome is Outcome.CHECK:
            verdict = self.vouching.checked(job_id, result, worker)
            if verdict is not None:
                self._judge(verdict)
        else:  # a duplicate or unknown result is normal after a re-issue or a withdrawn plan
            level = logging.INFO if outcome in (Outcome.DUPLICATE, Outcome.UNKNOWN) else logging.WARNING
            self.tally.count(f"results_dropped_{outcome}", f"from {worker.worker_id}", level=level)
            if check and not self.scheduler.is_check(job_id):  # three invalid results retired it
                self.verifier.check_lost(job_id)

    def _take_failure(self, worker: WorkerRecord, job_id: int, reason: str) -> None:
        check = self.scheduler.is_check(job_id)
        if self.scheduler.fail(job_id, worker.worker_id, reason, self.registry.connected_other_than):
            self.tally.count("jobs_failed", f"worker {worker.worker_id}: {reason}")
            if check and not self.scheduler.is_check(job_id):
                self.verifier.check_lost(job_id)
        else:
            self.tally.count("failures_dropped_not_lease_holder", f"from {worker.worker_id}")

    def _serve_params(self, query: zenoh.Query) -> None:
        """Answered in Zenoh's callback: a session-key check and a dictionary lookup, nothing more."""
        try:
            request = replies.decoded(query.payload, "message", ParamsRequest, MAX_MESSAGE_BYTES)
        except ProtocolError as error:
            replies.refuse(query, "params", error, self.tally)
            return
        session = self.intake.sessions.get(request.worker_id)
        if session is None or not same_text(session, request.session):
            self.tally.count("params_refused_unknown_session", request.worker_id)
            self._reply_error(query, f"unknown worker or session key for {request.worker_id}: say hello")
            return
        values = self.params.get(request.params)
        if values is None:
            self._reply(query, ParamsReply(request.params, None, f"unknown parameters {request.params}"))
        else:
            self._reply(query, ParamsReply(request.params, values))

    def _reply(self, query: zenoh.Query, message) -> None:
        replies.send(query, message, self.tally)

    def _reply_error(self, query: zenoh.Query, text: str) -> None:
        replies.send_error(query, text, self.tally)


def _listen_problem(listen: str, error: Exception) -> str:
    """One line for a router that cannot start, with the likely cause."""
    text = zenoh_text(error)
    if isinstance(error, TransportError):
        return str(error)
    if "in use" in text.lower() or "addrinuse" in text.lower().replace(" ", ""):
        return (
            f"cannot listen on {listen}: the address is in use (is another coordinator running? "
            "give it another port with --listen)"
        )
    return f"cannot listen on {listen}: {text}"
