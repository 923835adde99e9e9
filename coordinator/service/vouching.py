"""Vouching: which results the algorithm may commit, and which a ban revokes.

It numbers every accepted result, hands each remote one to verification
(``verification.Verifier``), keeps the highest number up to which all are vouched for,
the remote workers whose results came since the algorithm last asked, and the workers
banned since the algorithm last went back.  The dispatcher's thread drives it; the
algorithm's thread reads the vouched mark, takes the contributors and learns of a
revocation, under one lock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from coordinator.service.rollouts import ResultsRevoked
from coordinator.service.tally import Tally
from coordinator.service.verification import Verdict, Verifier
from coordinator.service.workers import WorkerRecord, WorkerRegistry
from protocol.messages import Job, JobResult

LONE_GRACE_S = 10.0  # how long a lone worker waits for company before its results count unverified


@dataclass(eq=False)
class VouchWaiter:
    """A caller waiting until every result up to ``mark`` is vouched for (or revoked)."""

    mark: int
    done: threading.Event = field(default_factory=threading.Event)
    revoked: frozenset[str] | None = None


class Vouching:
    """The results' sequence numbers, the vouched mark, the contributors and the revocations."""

    def __init__(
        self, verifier: Verifier, registry: WorkerRegistry, tally: Tally, clock: Callable[[], float]
    ):
        self.verifier, self.registry, self.tally = verifier, registry, tally
        self._clock = clock
        self._lock = threading.Lock()
        self.seq = 0  # accepted results (and checks' results) so far
        self._vouched = 0  # every result up to this sequence number is vouched for
        self._revoked: set[str] = set()  # banned workers the algorithm has not gone back from yet
        self._contributors: set[str] = set()  # remote workers with results accepted since the last take
        self.revocations = 0  # times a ban voided the algorithm's results since its last commit
        self._waiters: list[VouchWaiter] = []
        self._reported_checks: set[int] = set()
        self._last_crowd = -LONE_GRACE_S  # when two or more workers were last connected

    # ------------------------------------------------------------ the algorithm's thread

    def vouched_through(self, mark: int) -> bool:
        """Whether every result up to ``mark`` is vouched for; ResultsRevoked if some never will be."""
        with self._lock:
            if self._revoked:
                raise ResultsRevoked(frozenset(self._revoked))
            return mark <= self._vouched

    def take_contributors(self) -> frozenset[str]:
        with self._lock:
            taken, self._contributors = frozenset(self._contributors), set()
        return taken

    # ------------------------------------------------------------ the dispatcher's thread

    @property
    def revoked(self) -> frozenset[str] | None:
        """The workers whose results are revoked until the algorithm goes back (None: none)."""
        return frozenset(self._revoked) if self._revoked else None

    def accepted(self, job: Job, result: JobResult, worker: WorkerRecord) -> None:
        """A ticket's result: numbered, and handed to verification if its worker is remote."""
        self.seq += 1
        self.verifier.recorded(self.seq, job, result, worker.worker_id, worker.trusted)
        if not worker.trusted:
            with self._lock:
                self._contributors.add(worker.worker_id)

    def checked(self, check_id: int, result: JobResult, worker: WorkerRecord) -> Verdict | None:
        """A check's result: numbered, and compared (a verdict names the workers to ban)."""
        self.seq += 1
        return self.verifier.checked(check_id, self.seq, result, worker.worker_id, worker.trusted)

    def wait(self, waiter: VouchWaiter) -> None:
        self._waiters.append(waiter)
        self.force(waiter.mark)

    def refresh(self) -> None:
        """The vouched mark again, then the waiters it releases."""
        with self._lock:
            if not self._revoked:
                self._vouched = self.verifier.vouched_mark(self.seq)
        waiting = []
        for waiter in self._waiters:
            if waiter.mark <= self._vouched or self._revoked:
                waiter.revoked = self.revoked
                waiter.done.set()
            else:
                waiting.append(waiter)
        self._waiters = waiting

    def tick(self, now: float, periodic: bool) -> None:
        """Note who is connected; ``periodic`` (a few times a second): force the checks that waiters
        wait on, as workers come and go, and report those nobody can run."""
        if len(self.registry.workers) >= 2:
            self._last_crowd = now
        if periodic and self._waiters:
            self.force(min(waiter.mark for waiter in self._waiters))
            self._report_waiting_checks()

    def force(self, mark: int) -> None:
        for worker_id in self.verifier.force(mark, self._may_run):
            self.tally.count(
                "results_unverifiable",
                f"only {worker_id} is connected: its results cannot be compared with another "
                "worker's, so a worker that lies consistently goes unnoticed; verification "
                "resumes when a second worker joins",
            )

    def revoke(self, worker_id: str) -> frozenset[str]:
        """A worker is banned: whatever of its results the algorithm used, committed or not, is void;
        returns every worker revoked until the algorithm goes back."""
        self.verifier.discard(worker_id)
        with self._lock:
            self.revocations += not self._revoked
            self._revoked.add(worker_id)
            return frozenset(self._revoked)

    def rewound(self, workers: frozenset[str]) -> None:
        with self._lock:
            self._revoked -= workers
            if self._revoked:  # banned meanwhile: the algorithm goes back once more
                self.revocations += 1

    def release_all(self) -> None:
        """The service closes: nobody waits any more."""
        for waiter in self._waiters:
            waiter.done.set()
        self._waiters = []

    def _may_run(self, exclude: frozenset[str]) -> bool:
        """Whether a worker outside ``exclude`` is connected, or was within the last moments:
        a link that blinks must not make the others' results count as unverifiable."""
        return self.registry.connected_other_than(exclude) or self._clock() - self._last_crowd < LONE_GRACE_S

    def _report_waiting_checks(self) -> None:
        """Count (once each) the checks a commit waits on that no connected worker may run."""
        self._reported_checks &= set(self.verifier.cases)
        for case in self.verifier.waiting(self.registry.connected_other_than):
            if case.check_id not in self._reported_checks:
                self._reported_checks.add(case.check_id)
                who = ", ".join(sorted(case.exclude))
                self.tally.count(
                    "checks_waiting",
                    f"a check needs a worker other than {who}; start one more worker (a local one "
                    "settles a dispute at once)",
                )


def ban_reason(verdict: Verdict) -> str:
    """What a banned worker is told (it names no other worker)."""
    job = verdict.job
    return (
        f"its result for a {job.kind} job on {job.env.encoding.to_dict()} seed {job.env.seed} "
        "differs from other workers'"
    )
