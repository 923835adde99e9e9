"""Admission: which hellos become workers, and when a worker is gone (on the dispatcher's thread).

A hello that the registry does not refuse is answered at once when its sender's liveliness
token is live (a genuine worker declares it first); otherwise it waits for the token up to
``HELLO_TOKEN_WAIT_S``, at most as many hellos as the run admits workers, in arrival order,
and is refused if it does not come.  A token that goes away removes its worker.  Every
change of who is admitted is published to the Zenoh callbacks (``intake.sessions``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from coordinator.service import replies
from coordinator.service.intake import Intake, TokenChange
from coordinator.service.tally import Tally
from coordinator.service.workers import HELLO_TOKEN_WAIT_S, Ban, Refusal, WorkerRecord, WorkerRegistry
from protocol import keys
from protocol.messages import Hello, HelloReply


@dataclass
class _HeldHello:
    query: zenoh.Query
    hello: Hello
    deadline: float


class Admission:
    """Hellos held for their tokens, and the registry's changes as workers come and go."""

    def __init__(
        self,
        registry: WorkerRegistry,
        intake: Intake,
        tally: Tally,
        namespace: str,
        secret: str | None,
        on_change: Callable[[str], int],
    ) -> None:
        """``on_change(worker_id)``: a worker was admitted (again) or left: its jobs go back (how many)."""
        self.registry, self.intake, self.tally = registry, intake, tally
        self.namespace, self.secret = namespace, secret
        self.on_change = on_change
        self._hellos: dict[str, _HeldHello] = {}  # arrival order, so deadline order

    def hello(self, query: zenoh.Query, hello: Hello, now: float) -> None:
        """Admit a hello whose token is live; hold one whose token was not seen yet (or refuse it)."""
        refusal = self.registry.refusal(hello)
        if refusal is not None:
            self._refuse(query, hello, refusal)
        elif hello.worker_id in self.intake.tokens:
            self._admit(query, hello)
        else:
            older = self._hellos.pop(hello.worker_id, None)
            if older is not None:
                older.query.drop()
            if len(self._hellos) >= self.registry.max_workers:
                self._refuse(query, hello, Refusal("hellos_waiting", "too many hellos wait at once"))
            else:
                self._hellos[hello.worker_id] = _HeldHello(query, hello, now + HELLO_TOKEN_WAIT_S)

    def token_change(self, worker_id: str, change: TokenChange) -> None:
        """A token went away (its worker, if admitted, is gone) or is live (its held hello is answered)."""
        if change.deleted:
            self._gone(worker_id)
        held = self._hellos.pop(worker_id, None) if change.live else None
        if held is None:
            return
        refusal = self.registry.refusal(held.hello)  # the run may have changed meanwhile
        if refusal is None:
            self._admit(held.query, held.hello)
        else:
            self._refuse(held.query, held.hello, refusal)

    def expire(self, now: float) -> None:
        """Refuse the hellos whose token did not come in time."""
        while self._hellos:
            held = next(iter(self._hellos.values()))
            if held.deadline > now:
                break
            del self._hellos[held.hello.worker_id]
            key = keys.worker_token_key(self.namespace, held.hello.worker_id)
            reason = f"no liveliness token {key} was seen: declare it before saying hello"
            self._refuse(held.query, held.hello, Refusal("no_token", reason))

    def ban(self, worker_id: str, host: str, reason: str) -> Ban:
        """Ban a worker for good (its record for the owner to keep)."""
        ban = self.registry.ban(worker_id, host, reason)
        self.on_change(worker_id)
        self.publish()
        return ban

    def publish(self) -> None:
        """The session keys, to the Zenoh callbacks (a new dict: no lock needed to read it)."""
        self.intake.sessions = {worker_id: r.session for worker_id, r in self.registry.workers.items()}

    def close(self) -> list[zenoh.Query]:
        """The held hellos' queries, for the service to answer as it shuts down."""
        queries = [held.query for held in self._hellos.values()]
        self._hellos = {}
        return queries

    def _admit(self, query: zenoh.Query, hello: Hello) -> None:
        record: WorkerRecord = self.registry.admit(hello)
        self.on_change(record.worker_id)  # a renewed hello: its old jobs go back
        self.publish()
        self.tally.count("workers_joined", f"{record.worker_id} on {record.host}", level=logging.INFO)
        self._reply(
            query, hello, HelloReply(True, "", self.intake.epoch, final=False, session=record.session)
        )

    def _gone(self, worker_id: str) -> None:
        held = self._hellos.pop(worker_id, None)
        if held is not None:
            held.query.drop()
        if self.registry.remove(worker_id) is not None:
            lost = self.on_change(worker_id)
            self.publish()
            self.tally.count("workers_left", f"{worker_id}, {lost} jobs re-queued", level=logging.INFO)

    def _refuse(self, query: zenoh.Query, hello: Hello, refusal: Refusal) -> None:
        self.tally.count(f"hello_refused_{refusal.code}", f"{hello.worker_id}: {refusal.reason}")
        reply = HelloReply(False, refusal.reason, self.intake.epoch, final=refusal.final)
        self._reply(query, hello, reply)

    def _reply(self, query: zenoh.Query, hello: Hello, reply: HelloReply) -> None:
        replies.send_hello_reply(query, hello, reply, self.secret, self.tally)
