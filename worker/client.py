"""One worker process: connect to the coordinator, hello, then pull and run job batches.

Everything goes through blocking ``session.get()`` queries to the coordinator's
queryables (``protocol.keys``), so no compute ever runs inside a Zenoh callback:

1. ``info``: the run's noise table and epoch; the worker opens that table.
2. ``hello``: accepted (with a session key every later request carries), or refused
   with a reason.  A refusal the coordinator marks final -- a version or checksum
   mismatch, a ban -- is printed and the process exits with ``REFUSED_EXIT``; others
   (the run is full, the token was not seen yet) are retried.  A reply counts only
   when it comes from the router this worker connected to and, on a run with a
   secret, proves that its sender knows the secret: nobody else can make a worker
   stop.
3. ``work`` in a loop: the last batch's results out, the next batch in.  A refusal
   (the coordinator restarted, or this worker's epoch is stale) means: hello again and
   drop the old epoch's results.  No reply at all (coordinator down, restarting or
   too busy to answer in time: Zenoh's own timeout reply) means: keep the results,
   retry with backoff, and say so (again, with the time waited, ever less often:
   ``Waiting``).  Only the coordinator's own error reply (``ERROR_ENCODING``) refuses.

SIGTERM raises ``StopRequested`` in the main thread, which interrupts even a long
lockstep rollout at once; the session is closed in ``finally`` (an unclosed session
can hang the interpreter's exit).  SIGINT is ignored: Ctrl-C reaches the whole process
group, and the supervisor (``worker.cli``) turns it into one SIGTERM per worker.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import secrets
import signal
import socket
import sys
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType
from typing import NoReturn, TypeVar

import numpy as np
import zenoh

from protocol import keys
from protocol.credentials import reply_proof, same_text
from protocol.errors import PoetError
from protocol.messages import (
    ERROR_ENCODING,
    NONCE_HEX,
    Hello,
    HelloReply,
    JobBatch,
    JobFailure,
    JobResult,
    Message,
    ParamsReply,
    ParamsRequest,
    ProtocolError,
    ResultBatch,
    RunInfo,
    WorkRequest,
    decode,
    encode,
)
from protocol.noise_table import NoiseTable, NoiseTableError
from protocol.processes import die_with_parent, package_version
from protocol.transport import SessionOptions, client_config, zenoh_text
from worker.rollouts.jobs import BatchSizer, ParamsCache, run_jobs
from worker.rollouts.rollout import rollout_fingerprint

QUERY_TIMEOUT_S = 5.0
# The coordinator answers a held work query within its long-poll hold (2 s); the
# margin covers a busy coordinator without mistaking a slow answer for an outage.
WORK_TIMEOUT_S = 5.0
BACKOFF_START_S = 0.25
BACKOFF_MAX_S = 2.0
REPORT_AFTER_MISSES = 2
WAIT_REPORT_FIRST_S = 10.0  # a wait goes on: said again after this, then at doubling intervals
WAIT_REPORT_MAX_S = 60.0  # ... but at most once a minute
REFUSED_EXIT = 3
STOP_RETRY_S = 0.1

Reply = TypeVar("Reply", bound=Message)


@dataclass(frozen=True)
class WorkerOptions:
    """What a worker process needs; picklable, so it crosses the spawn boundary."""

    connect: str
    session: SessionOptions
    namespace: str = keys.DEFAULT_NAMESPACE
    cache_dir: str | None = None
    local_key: str = ""  # set by a coordinator for the workers it starts itself


class StopRequested(BaseException):
    """SIGTERM; a BaseException so that no ``except Exception`` swallows it."""


class Refused(PoetError):
    """The coordinator refused this worker at hello; the text says what differs."""


class Transient(PoetError):
    """A problem that may go away: retried after a pause."""


class NoAnswer(Transient):
    """A query without a usable reply: coordinator down, restarting, or answering garbage."""


class BadReply(NoAnswer):
    """A reply that is not a valid message of the expected type."""


class Rejected(NoAnswer):
    """The coordinator answered with an error: it got the query and refuses its content,
    so sending the same query again cannot help."""


class StopSignals:
    """Turns SIGTERM into ``StopRequested`` in the main thread, until acknowledged.

    An exception raised by a signal handler is lost when it lands in a ``__del__``
    (Box2D frees objects all through a rollout: "Exception ignored in ..."), so each
    raise arms a SIGALRM timer that raises it again after STOP_RETRY_S, until the
    worker acknowledges the stop.  Inside ``deferred()`` the stop is only noted and
    raised when the block ends, so that e.g. a freshly opened session is stored before
    unwinding (and then closed).
    """

    def __init__(self) -> None:
        self.requested = False
        self._deferring = False
        self._acknowledged = False

    def install(self) -> None:
        for number in (signal.SIGTERM, signal.SIGALRM):
            signal.signal(number, self._handle)
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    def _handle(self, number: int, frame: FrameType | None) -> None:
        if self._acknowledged:
            return
        self.requested = True
        if self._deferring:
            return
        signal.setitimer(signal.ITIMER_REAL, STOP_RETRY_S)
        raise StopRequested(signal.Signals(number).name)

    @contextmanager
    def deferred(self) -> Iterator[None]:
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False
            if self.requested and not self._acknowledged:
                raise StopRequested("stop requested")

    def acknowledge(self) -> None:
        """The worker is shutting down: stop re-raising, and ignore signals from now on."""
        self._acknowledged = True
        signal.setitimer(signal.ITIMER_REAL, 0)


class Backoff:
    """Pauses between retries: 0.25 s, doubling up to 2 s."""

    def __init__(self) -> None:
        self.delay = BACKOFF_START_S

    def wait(self) -> None:
        time.sleep(self.delay)
        self.delay = min(2 * self.delay, BACKOFF_MAX_S)


class Waiting:
    """When a worker that keeps retrying says so: at once, then ever less often, at most once a minute.

    Retries come every couple of seconds; one line per retry would flood the log, and
    one line in all leaves the user unsure, an hour later, whether the worker still
    tries.  Each line after the first says how long the wait has lasted.
    """

    def __init__(self) -> None:
        self.started = time.monotonic()
        self.reports = 0
        self._next = 0.0
        self._interval = WAIT_REPORT_FIRST_S

    @property
    def seconds(self) -> float:
        return time.monotonic() - self.started

    def due(self) -> bool:
        """Whether to say now that the wait goes on (counted in ``reports``)."""
        elapsed = self.seconds
        if elapsed < self._next:
            return False
        self._next = elapsed + self._interval
        self._interval = min(2 * self._interval, WAIT_REPORT_MAX_S)
        self.reports += 1
        return True


def host_name() -> str:
    """This machine's name as a key-safe word (letters, digits, '_', '.', '-')."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:60] or "host"


def new_worker_id() -> str:
    """Unique per process: host, pid and random hex, without the key characters '/' and '*'."""
    return f"{host_name()}-{os.getpid()}-{secrets.token_hex(3)}"


def _parent_alive() -> bool:
    parent = multiprocessing.parent_process()
    return parent is None or parent.is_alive()


def _die_with_parent() -> None:
    """SIGTERM from the kernel when the ``poet-worker`` main process dies, even by SIGKILL.

    Without it a killed ``poet-worker`` would leave orphans running jobs; the work
    loop's parent check catches a parent that died before this took effect.
    """
    parent = multiprocessing.parent_process()
    if parent is None:
        return
    die_with_parent()
    if os.getppid() != parent.pid:
        raise StopRequested("the parent process is gone")


class Worker:
    """The handshake and work loop of one worker process."""

    def __init__(self, options: WorkerOptions, worker_id: str, stop: StopSignals) -> None:
        self.options = options
        self.worker_id = worker_id
        self.stop = stop
        self.session: zenoh.Session | None = None
        self.token: zenoh.LivelinessToken | None = None
        self.table: NoiseTable | None = None
        self.fingerprint: str | None = None  # computed once, at the first handshake
        self.epoch = ""
        self.session_key = ""
        self.params = ParamsCache(self._fetch_params)
        self.sizer = BatchSizer()
        self.batches = 0

    def say(self, text: str) -> None:
        """One line on stderr, written at once so that sibling processes' lines never interleave."""
        sys.stderr.write(f"poet-worker {self.worker_id}: {text}\n")
        sys.stderr.flush()

    def run(self) -> int:
        """Work until stopped (exit code 0) or refused at hello (``REFUSED_EXIT``)."""
        try:
            self._connect()
            self._serve()
        except StopRequested:
            self.stop.acknowledge()
            self.say("stopping")
            return 0
        except Refused as refusal:
            self.say(f"refused by the coordinator at {self.options.connect}: {refusal}")
            return REFUSED_EXIT
        finally:
            self._close()

    def _connect(self) -> None:
        """Open the client session, retrying while no router listens at the endpoint."""
        # client_config keeps open()'s timeout short: it blocks in native code, deaf to
        # SIGTERM, so a stop while the coordinator is unreachable waits a second at most.
        config = client_config(self.options.connect, self.options.session)
        self.say(
            f"connecting to the coordinator at {self.options.connect} (namespace {self.options.namespace})"
        )
        backoff, waiting = Backoff(), Waiting()
        while True:
            try:
                with self.stop.deferred():
                    self.session = zenoh.open(config)
                return
            except zenoh.ZError as error:
                if waiting.due():
                    self.say(self._unreachable(zenoh_text(error), waiting))
                backoff.wait()

    def _unreachable(self, error: str, waiting: Waiting) -> str:
        if waiting.reports > 1:
            return (
                f"still cannot reach the coordinator at {self.options.connect} after {waiting.seconds:.0f} s "
                f"({error}); retrying (Ctrl-C to stop)"
            )
        return (
            f"cannot reach the coordinator at {self.options.connect} ({error}): "
            f"it is not running, or it refuses this worker's {self._credentials()}; "
            f"retrying with backoff up to {BACKOFF_MAX_S:g} s (Ctrl-C to stop)"
        )

    def _credentials(self) -> str:
        session = self.options.session
        what = ["secret" if session.secret is not None else "lack of a secret (--insecure)"]
        if session.tls:
            what.append("TLS certificate or CA")
        return " or ".join(what)

    def _close(self) -> None:
        """Close the session (undeclaring the token); later signals no longer interrupt."""
        self.stop.acknowledge()
        if self.session is None:
            return
        try:
            self.session.close()
        except Exception as error:  # close() has been seen to time out; nothing left to save
            self.say(f"closing the Zenoh session failed: {zenoh_text(error)}")

    def _serve(self) -> NoReturn:
        """Handshake and work, again after every refusal; only Stop or Refused leave.

        The backoff restarts only once a batch went through, so a problem that comes
        back right after each handshake is retried ever more slowly, not in a hot loop.
        """
        backoff, batches = Backoff(), self.batches
        while True:
            try:
                self._handshake()
                self._work()
                problem = ""
            except Transient as error:
                problem = str(error)
            except Refused:
                raise
            except Exception:  # a bug must not kill the worker: say it and start over
                problem = f"unexpected error:\n{traceback.format_exc()}"
            if self.batches != batches:
                backoff, batches = Backoff(), self.batches
            if problem:
                self.say(f"{problem}; starting over in {backoff.delay:g} s")
            backoff.wait()

    def _handshake(self) -> None:
        """info, then hello; sets the epoch and the noise table, or raises Refused."""
        namespace = self.options.namespace
        info = self._ask_patiently(keys.info_key(namespace), None, RunInfo, QUERY_TIMEOUT_S)
        table = self._open_table(info)
        if self.token is None:  # before hello: a worker that dies after it is always noticed
            token_key = keys.worker_token_key(namespace, self.worker_id)
            self.token = self.session.liveliness().declare_token(token_key)
        # Each process is a worker of its own (own id, token and pulls): it runs 1 process.
        if self.fingerprint is None:
            self.fingerprint = rollout_fingerprint()
        hello = Hello(
            self.worker_id,
            package_version(),
            table.checksum,
            self.fingerprint,
            host_name(),
            secrets.token_hex(NONCE_HEX // 2),
            self.options.local_key,
            self.session_key,  # saying hello again renews this worker's key; nobody else can
        )
        reply = self._ask_patiently(keys.hello_key(namespace), hello, HelloReply, QUERY_TIMEOUT_S)
        self._check_proof(hello, reply)
        if not reply.accepted and reply.final:
            raise Refused(reply.reason or "no reason given")
        if not reply.accepted:
            raise Transient(f"the coordinator cannot take this worker now ({reply.reason})")
        if reply.epoch != info.epoch:
            raise Transient(
                f"the coordinator restarted during the handshake (epoch {info.epoch!r}, then {reply.epoch!r})"
            )
        verb = "reconnected" if self.epoch else "connected"
        self.epoch, self.session_key = info.epoch, reply.session
        self.say(f"{verb} to the coordinator at {self.options.connect} (epoch {self.epoch})")

    def _check_proof(self, hello: Hello, reply: HelloReply) -> None:
        """On a run with a secret, a hello reply counts only if its sender knows the secret."""
        secret = self.options.session.secret
        if secret is None:
            return
        if not same_text(reply.proof, reply_proof(secret, *reply.proof_fields(hello.nonce))):
            raise BadReply(
                "the hello reply does not prove the run's secret: it is not from this run's coordinator"
            )

    def _open_table(self, info: RunInfo) -> NoiseTable:
        """The run's noise table, built into the cache on first use, reused while unchanged."""
        wanted = (info.noise_seed, info.noise_size)
        if self.table is not None and (self.table.seed, self.table.size) == wanted:
            return self.table
        self.say(
            f"opening the noise table (seed {info.noise_seed}, {info.noise_size} values) in "
            f"{self.options.cache_dir or 'the default cache'}; its first use on a host builds it"
        )
        try:
            self.table = NoiseTable.open(info.noise_seed, info.noise_size, self.options.cache_dir)
        except (OSError, NoiseTableError) as error:
            raise Transient(
                f"cannot open noise table (seed {info.noise_seed}, size {info.noise_size}) "
                f"in {self.options.cache_dir or 'the default cache'}: {error}"
            ) from None
        return self.table

    def _work(self) -> None:
        """Pull and run batches; returns when the coordinator no longer knows this epoch."""
        results: tuple[JobResult, ...] = ()
        failures: tuple[JobFailure, ...] = ()
        key = keys.work_key(self.options.namespace)
        while _parent_alive():
            request = WorkRequest(self.worker_id, self.epoch, self.sizer.want(), self.session_key)
            try:
                batch = self._ask_patiently(
                    key, ResultBatch(results, failures), JobBatch, WORK_TIMEOUT_S, request
                )
            except Rejected as rejection:
                raise Transient(f"{rejection}; dropping {len(results)} results, saying hello again") from None
            if batch.refused or batch.epoch != self.epoch:
                why = batch.refused or f"its epoch is {batch.epoch!r}, this worker's {self.epoch!r}"
                self.say(
                    f"the coordinator at {self.options.connect} does not take this worker's work "
                    f"({why}); reconnecting, dropping {len(results)} result(s) of the old epoch"
                )
                return
            results, failures = self._run(batch)
            self.batches += 1
        raise StopRequested("the parent process is gone")

    def _run(self, batch: JobBatch) -> tuple[tuple[JobResult, ...], tuple[JobFailure, ...]]:
        """Run a batch: its results, and the jobs that failed (reported so they are re-queued)."""
        assert self.table is not None  # set by the handshake
        outcome = run_jobs(batch.jobs, self.table, self.params)
        for failure in outcome.failures:
            self.say(f"job {failure.job_id} failed (reported to the coordinator): {failure.reason}")
        self.sizer.record(result.elapsed for result in outcome.results)
        return outcome.results, outcome.failures

    def _fetch_params(self, name: str) -> np.ndarray:
        """The parameter vector with content hash ``name`` (ParamsReply.parse checks the hash)."""
        request = ParamsRequest(name, self.worker_id, self.session_key)
        reply = self._ask(keys.params_key(self.options.namespace), request, ParamsReply, QUERY_TIMEOUT_S)
        if reply.params != name:
            raise BadReply(f"asked for parameters {name}, the reply is for {reply.params}")
        if reply.values is None:
            raise LookupError(f"the coordinator does not know them ({reply.reason or 'no reason given'})")
        return reply.values

    def _ask(
        self,
        key: str,
        message: Message | None,
        expected: type[Reply],
        timeout: float,
        attachment: Message | None = None,
    ) -> Reply:
        """One query; the first reply from the router decoding as ``expected``, else NoAnswer saying why."""
        assert self.session is not None  # opened by _connect
        payload = None if message is None else encode(message)
        extra = None if attachment is None else encode(attachment)
        problem: NoAnswer = NoAnswer(f"no reply on {key}")
        try:
            routers = {str(zid) for zid in self.session.info.routers_zid()}
            for reply in self.session.get(key, payload=payload, attachment=extra, timeout=timeout):
                if reply.replier_id is not None and str(reply.replier_id.zid) not in routers:
                    problem = BadReply(f"on {key}: a reply from {reply.replier_id.zid}, not the coordinator")
                elif reply.ok is not None:
                    try:
                        return decode(reply.ok.payload.to_bytes(), expected)
                    except ProtocolError as error:
                        problem = BadReply(f"on {key}: {error}")
                elif str(reply.err.encoding) != ERROR_ENCODING:  # Zenoh's own: its timeout
                    problem = NoAnswer(f"no reply on {key} within {timeout:g} s")
                else:
                    problem = Rejected(
                        f"the coordinator rejected the query on {key}: {_error_text(reply.err)}"
                    )
        except zenoh.ZError as error:
            problem = NoAnswer(f"query on {key} failed: {zenoh_text(error)}")
        raise problem

    def _ask_patiently(
        self,
        key: str,
        message: Message | None,
        expected: type[Reply],
        timeout: float,
        attachment: Message | None = None,
    ) -> Reply:
        """``_ask`` until it gets an answer, backing off; an outage is reported as ``Waiting`` says.

        A single miss without a reply goes unreported: right after (re)connecting, Zenoh
        takes a moment to learn the coordinator's queryables.  A rejection is raised at once:
        repeating the same query would be rejected again.
        """
        backoff, misses, waiting = Backoff(), 0, Waiting()
        while True:
            try:
                answer = self._ask(key, message, expected, timeout, attachment)
            except Rejected:
                raise
            except NoAnswer as problem:
                misses += 1
                if (misses >= REPORT_AFTER_MISSES or isinstance(problem, BadReply)) and waiting.due():
                    what = "sent a bad reply" if isinstance(problem, BadReply) else "is unreachable"
                    self.say(
                        f"the coordinator at {self.options.connect} {what} ({problem}); "
                        + (
                            f"retrying with backoff up to {BACKOFF_MAX_S:g} s"
                            if waiting.reports == 1
                            else f"still retrying after {waiting.seconds:.0f} s"
                        )
                    )
                backoff.wait()
                continue
            if waiting.reports:
                self.say(f"the coordinator at {self.options.connect} answers again")
            return answer


def _error_text(error: zenoh.ReplyError | None) -> str:
    if error is None:
        return "unknown error"
    return error.payload.to_bytes().decode("utf-8", "replace")[:200]


def run_worker(options: WorkerOptions, worker_id: str | None = None) -> int:
    """Run one worker in this process until stopped or refused; returns the exit code."""
    stop = StopSignals()
    stop.install()
    try:
        _die_with_parent()
    except StopRequested:
        return 0
    return Worker(options, worker_id or new_worker_id(), stop).run()


def process_main(options: WorkerOptions) -> None:
    """Entry point of a spawned worker process: its exit code is run_worker's."""
    try:
        code = run_worker(options)
    except StopRequested:  # a repeated stop signal that caught the worker while it was unwinding
        code = 0
    sys.exit(code)
