"""What Zenoh's threads do with a query or a liveliness change before the dispatcher sees it.

A peer holding the run's secret can send queries far faster than one dispatcher thread
admits workers; had each query become an event, a flood would stall the run and grow
memory without bound.  So the callbacks do only what costs microseconds and refuse
there (counted by reason): the size, the message itself, and for work the sender's
epoch and session key against the table the dispatcher publishes.  What passes waits in
an inbox with one place per worker id: a newer query from an id replaces its older one,
which its sender gave up on (an older work query is answered empty).  Hellos wait at
most ``HELLO_INBOX`` at a time, those of ids with a live liveliness token apart and
first, since a genuine worker declares its token before its hello.  Liveliness changes
are kept per id the same way.  The dispatcher is woken once for any number of them and
takes them in batches between its own events.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from coordinator.service import replies
from coordinator.service.tally import Tally
from protocol.credentials import same_text
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    MAX_RESULTS_BYTES,
    Hello,
    HelloReply,
    JobBatch,
    ProtocolError,
    WorkRequest,
)

HELLO_INBOX = 256  # hellos waiting for the dispatcher, of ids with a token and of the others, each
BUSY = "the coordinator is busy with other hellos; try again"


@dataclass
class TokenChange:
    """What happened to an id's liveliness token since the dispatcher last looked."""

    deleted: bool = False  # it went away at least once (its worker, if admitted, is gone)
    live: bool = False  # it is there now


@dataclass
class Taken:
    """One batch for the dispatcher, and whether more is waiting."""

    work: list[tuple[zenoh.Query, WorkRequest]] = field(default_factory=list)
    hellos: list[tuple[zenoh.Query, Hello]] = field(default_factory=list)
    tokens: dict[str, TokenChange] = field(default_factory=dict)
    more: bool = False


class Intake:
    """Bounded inboxes between the Zenoh callbacks and the dispatcher."""

    def __init__(self, tally: Tally, epoch: str, secret: str | None, wake: Callable[[], None]) -> None:
        self.tally, self.epoch, self.secret = tally, epoch, secret
        self._wake = wake
        self._lock = threading.Lock()
        self._signalled = False
        self._work: dict[str, tuple[zenoh.Query, WorkRequest]] = {}
        self._hellos: tuple[dict[str, tuple[zenoh.Query, Hello]], ...] = ({}, {})  # token seen, not
        self._changes: dict[str, TokenChange] = {}
        self.tokens: set[str] = set()  # ids with a live token (changed under the lock)
        self.sessions: dict[str, str] = {}  # worker -> session key; the dispatcher replaces it whole

    # ------------------------------------------------------------ Zenoh's threads

    def on_work(self, query: zenoh.Query) -> None:
        """A work query: its header checked against the published sessions, then kept for the dispatcher."""
        try:
            if len(query.payload or b"") > MAX_RESULTS_BYTES:
                raise ProtocolError(f"results: {len(query.payload)} bytes, more than {MAX_RESULTS_BYTES}")
            request = replies.decoded(query.attachment, "work request", WorkRequest, MAX_MESSAGE_BYTES)
        except ProtocolError as error:
            replies.refuse(query, "work", error, self.tally)
            return
        refusal = self._work_refusal(request)
        if refusal:
            code, reason = refusal
            self.tally.count(f"work_refused_{code}", f"{request.worker_id}: {reason}")
            replies.send(query, JobBatch(self.epoch, refused=reason), self.tally)
            return
        with self._lock:
            older = self._work.pop(request.worker_id, None)
            self._work[request.worker_id] = (query, request)
            self._signal()
        if older is not None:  # answered empty, as a replaced held poll is: one poll per worker
            replies.send(older[0], JobBatch(self.epoch), self.tally)
            self.tally.count("polls_replaced", f"worker {request.worker_id} asked again", level=logging.INFO)

    def _work_refusal(self, request: WorkRequest) -> tuple[str, str] | None:
        if request.epoch != self.epoch:
            return "stale_epoch", f"stale epoch {request.epoch}: say hello again"
        session = self.sessions.get(request.worker_id)
        if session is None:
            return "unknown_worker", f"unknown worker {request.worker_id}: say hello"
        if not same_text(session, request.session):
            return "bad_session_key", f"wrong session key for worker {request.worker_id}: say hello"
        return None

    def on_hello(self, query: zenoh.Query) -> None:
        """A hello: decoded, then kept (one per id), or refused at once if its inbox is full."""
        try:
            hello = replies.decoded(query.payload, "message", Hello, MAX_MESSAGE_BYTES)
        except ProtocolError as error:
            replies.refuse(query, "hello", error, self.tally)
            return
        with self._lock:
            inbox = self._hellos[hello.worker_id not in self.tokens]
            older = inbox.pop(hello.worker_id, None)
            full = older is None and len(inbox) >= HELLO_INBOX
            if not full:
                inbox[hello.worker_id] = (query, hello)
                self._signal()
        if older is not None:
            older[0].drop()
            self.tally.count("hellos_superseded", f"{hello.worker_id} said hello again", level=logging.INFO)
        if full:
            self.tally.count("hello_refused_busy", f"{hello.worker_id}: {HELLO_INBOX} hellos wait")
            replies.send_hello_reply(
                query, hello, HelloReply(False, BUSY, self.epoch, final=False), self.secret, self.tally
            )

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        worker_id = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            change = self._changes.setdefault(worker_id, TokenChange())
            if sample.kind == zenoh.SampleKind.DELETE:
                change.deleted, change.live = True, False
                self.tokens.discard(worker_id)
            else:
                change.live = True
                self.tokens.add(worker_id)
            self._signal()

    def _signal(self) -> None:
        """Wake the dispatcher, once until it takes what waits (the lock is held)."""
        if not self._signalled:
            self._signalled = True
            self._wake()

    # ------------------------------------------------------------ the dispatcher's thread

    def take(self, hellos: int) -> Taken:
        """Every work query and token change, and up to ``hellos`` hellos, those of live tokens first."""
        with self._lock:
            taken = Taken(list(self._work.values()), [], self._changes)
            self._work, self._changes = {}, {}
            for inbox in self._hellos:
                while inbox and len(taken.hellos) < hellos:
                    worker_id = next(iter(inbox))
                    taken.hellos.append(inbox.pop(worker_id))
            taken.more = any(self._hellos)
            self._signalled = taken.more
        return taken

    def drain(self) -> list[zenoh.Query]:
        """Every query still waiting (the service is closing)."""
        with self._lock:
            queries = [query for query, _ in self._work.values()]
            queries += [query for inbox in self._hellos for query, _ in inbox.values()]
            self._work, self._hellos = {}, ({}, {})
        return queries
