"""The coordinator's job queue: pending jobs, leases, results; no network, no threads.

Jobs are deterministic (an environment's seed fixes its course and push, and noise
comes from the shared table), so any copy of a job's result is equal: a job whose
worker vanished or whose lease expired is simply handed out again.  A result counts
only when it comes from the worker holding the job's lease, or from the one whose
lease ran out while the job is still unfinished (a slow or delayed worker's results
are not wasted); everything else is dropped with its reason.  Pending jobs are
handed out oldest first.  A ticket's results are returned in job order, so what the
algorithm sees does not depend on the number of workers, their speed or their failures.

Besides tickets' jobs the queue holds *checks*: copies of finished jobs that
verification has another worker run (``submit_check``).  Checks, and jobs that
failed on some workers, have rules on who may run them (workers excluded, or only
trusted ones); they are handed out first, to the workers they allow.
"""

from __future__ import annotations

import heapq
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum

from protocol.messages import Job, JobResult

MAX_FAILURES = 3
TAIL_FACTOR = 2  # factoring: a request takes at most 1/(2 x workers) of the unassigned rollouts
MIN_SHARE_ROLLOUTS = 64  # ... but never fewer than a full lockstep batch (rollout.LOCKSTEP_WIDTH)


class Outcome(StrEnum):
    """What became of a result (``Scheduler.complete``), counted as ``results_<value>``."""

    ACCEPTED = "accepted"  # a ticket's job, from its lease holder (or the one whose lease ran out)
    CHECK = "check"  # the same for a check: the caller hands it to verification
    NOT_LEASE_HOLDER = "not_lease_holder"  # the job is live, leased to another worker or to none
    DUPLICATE = "duplicate"  # the job was issued and is finished (or cancelled)
    UNKNOWN = "unknown"  # no such job was issued
    INVALID = "invalid"  # it does not fit the job: a failure of its lease holder


@dataclass
class Ticket:
    """A group of jobs submitted together; done when every job has a result, or one failed.

    ``error`` is set when a job failed ``MAX_FAILURES`` times: a deterministic job that
    fails that often will fail forever, so the caller is told instead of waiting.
    """

    job_ids: tuple[int, ...]
    results: dict[int, JobResult] = field(default_factory=dict)
    error: str = ""

    @property
    def done(self) -> bool:
        return bool(self.error) or len(self.results) == len(self.job_ids)

    def ordered_results(self) -> list[JobResult]:
        """Results in the order the jobs were submitted."""
        return [self.results[job_id] for job_id in self.job_ids]


@dataclass
class _Lease:
    worker_id: str
    deadline: float


class Scheduler:
    """Pending jobs, leased jobs and their tickets.

    Each method touches only the jobs concerned, except ``expire`` (all leases; the
    service calls it on a timer, not per message).
    """

    def __init__(self, lease_s: float) -> None:
        if not lease_s > 0:
            raise ValueError(f"lease_s must be > 0, got {lease_s!r}")
        self.lease_s = lease_s
        self._next_id = 0
        self._jobs: dict[int, Job] = {}
        self._ticket_of: dict[int, Ticket] = {}
        self._pending: list[int] = []
        self._leases: dict[int, _Lease] = {}
        self._held_by: dict[str, set[int]] = {}  # worker -> its leased jobs, for O(own) lookups
        self._expired_from: dict[str, set[int]] = {}  # worker -> jobs its lease of ran out (until it asks)
        self._failures: dict[int, list[tuple[str, str]]] = {}  # job -> (worker, reason) of each failure
        self._checks: set[int] = set()
        self._excludes: dict[int, frozenset[str]] = {}  # jobs some workers may not run
        self._trusted_only: set[int] = set()  # checks only a trusted worker may run
        self._pending_restricted: list[int] = []  # pending jobs with rules on who runs them: first out
        self._pending_rollouts = 0  # rollouts of all pending jobs, and of the leased ones: kept as they
        self._leased_rollouts = 0  # change, so that a share costs nothing however many jobs there are
        self.counters: Counter[str] = Counter()

    def submit(self, jobs: Sequence[Job]) -> Ticket:
        """Queue jobs (their ``job_id`` is assigned here) and return their ticket."""
        numbered = [replace(job, job_id=self._next_id + i) for i, job in enumerate(jobs)]
        self._next_id += len(numbered)
        ticket = Ticket(tuple(job.job_id for job in numbered))
        for job in numbered:
            self._jobs[job.job_id] = job
            self._ticket_of[job.job_id] = ticket
            heapq.heappush(self._pending, job.job_id)
        rollouts = sum(job.rollouts for job in numbered)
        self._pending_rollouts += rollouts
        self.counters["jobs_submitted"] += len(numbered)
        self.counters["rollouts_submitted"] += rollouts
        return ticket

    def submit_check(self, job: Job, exclude: frozenset[str], trusted_only: bool = False) -> int:
        """Queue a copy of ``job`` (a new id, no ticket) that no worker in ``exclude`` may run,
        and, if ``trusted_only``, no untrusted one either."""
        check = replace(job, job_id=self._next_id)
        self._next_id += 1
        self._jobs[check.job_id] = check
        self._checks.add(check.job_id)
        self._excludes[check.job_id] = exclude
        if trusted_only:
            self._trusted_only.add(check.job_id)
        self._pending_restricted.append(check.job_id)
        self._pending_rollouts += check.rollouts
        self.counters["checks_submitted"] += 1
        self.counters["check_rollouts_submitted"] += check.rollouts
        return check.job_id

    def is_check(self, job_id: int) -> bool:
        """Whether ``job_id`` is a live check."""
        return job_id in self._checks

    def cancel_check(self, job_id: int) -> None:
        """Forget a check (verification no longer needs it); its late result counts as a duplicate."""
        if job_id in self._checks:
            if self._drop_lease(job_id) is None:
                self._unqueue(job_id)
            self._forget(job_id)

    @property
    def pending(self) -> int:
        """Jobs waiting for a worker, checks included."""
        return len(self._pending) + len(self._pending_restricted)

    @property
    def leased(self) -> int:
        return len(self._leases)

    def rollout_share(self, workers: int) -> int:
        """The most rollouts one request may take (``take``): guided self-scheduling by factoring.

        A request gets 1/(``TAIL_FACTOR`` x ``workers``) of the rollouts nobody holds yet,
        at least ``MIN_SHARE_ROLLOUTS`` (a full lockstep batch, whose walkers step ~30%
        faster each than 8 do) and never more than an even share of all outstanding
        rollouts (pending or leased).  So an iteration's first batches are wide, and the
        rest goes out in smaller and smaller batches to whichever worker finishes first:
        with even shares, one worker idled while the other finished a longer batch.  A
        lone worker (or none known yet) may take everything: it has nobody to wait for.
        """
        workers = max(1, workers)
        even = -(-(self._pending_rollouts + self._leased_rollouts) // workers)
        if workers == 1:
            return even
        guided = -(-self._pending_rollouts // (TAIL_FACTOR * workers))
        return min(even, max(guided, MIN_SHARE_ROLLOUTS))

    def held_by(self, worker_id: str) -> tuple[int, int]:
        """How many jobs a worker holds or held until its lease ran out, and their rollouts (what its
        next results may hold)."""
        held = [*self._held_by.get(worker_id, ()), *self._late(worker_id)]
        return len(held), sum(self._jobs[job_id].rollouts for job_id in held)

    def _late(self, worker_id: str) -> list[int]:
        """The unfinished jobs whose lease of this worker ran out."""
        return [job_id for job_id in self._expired_from.get(worker_id, ()) if job_id in self._jobs]

    def take(
        self,
        worker_id: str,
        want: int,
        now: float,
        rollout_budget: int | None = None,
        trusted: bool = False,
    ) -> list[Job]:
        """Lease up to ``want`` of the oldest pending jobs to a worker.

        With a ``rollout_budget``, the jobs taken hold at most that many rollouts in
        all, unless one job alone holds more.  Jobs with rules on who runs them
        (checks, jobs that failed on some workers) come first, if this one may.
        """
        taken, rollouts = [], 0

        def fits(job: Job) -> bool:
            budget_ok = not taken or rollout_budget is None or rollouts + job.rollouts <= rollout_budget
            return len(taken) < want and budget_ok

        for job_id in list(self._pending_restricted):
            job = self._jobs[job_id]
            if not fits(job):
                break
            if worker_id not in self._excludes.get(job_id, ()) and (
                trusted or job_id not in self._trusted_only
            ):
                self._pending_restricted.remove(job_id)
                self._lease(job_id, worker_id, now)
                taken.append(job)
                rollouts += job.rollouts
        while self._pending and fits(self._jobs[self._pending[0]]):
            job = self._jobs[heapq.heappop(self._pending)]
            self._lease(job.job_id, worker_id, now)
            taken.append(job)
            rollouts += job.rollouts
        self._pending_rollouts -= rollouts
        self.counters["jobs_leased"] += len(taken)
        return taken

    def _lease(self, job_id: int, worker_id: str, now: float) -> None:
        self._leases[job_id] = _Lease(worker_id, now + self.lease_s)
        self._held_by.setdefault(worker_id, set()).add(job_id)
        self._leased_rollouts += self._jobs[job_id].rollouts

    def job(self, job_id: int) -> Job | None:
        """A live job (pending or leased), or None."""
        return self._jobs.get(job_id)

    def complete(self, result: JobResult, worker_id: str) -> Outcome:
        """Record a result; returns what happened to it (also counted in ``counters``)."""
        job, lease = self._jobs.get(result.job_id), self._leases.get(result.job_id)
        holder = lease is not None and lease.worker_id == worker_id
        if job is None:
            outcome = Outcome.DUPLICATE if 0 <= result.job_id < self._next_id else Outcome.UNKNOWN
        elif not holder and result.job_id not in self._expired_from.get(worker_id, ()):
            outcome = Outcome.NOT_LEASE_HOLDER
        elif len(result.rewards) != job.rollouts:
            outcome = Outcome.INVALID
            reason = f"{len(result.rewards)} rollouts in the result, {job.rollouts} in the job"
            if holder:
                self.fail(result.job_id, worker_id, reason)
        else:
            outcome = Outcome.CHECK if result.job_id in self._checks else Outcome.ACCEPTED
            if lease is None:
                self._unqueue(result.job_id)
            else:
                self._drop_lease(result.job_id)
            if outcome is Outcome.ACCEPTED:
                ticket = self._ticket_of[result.job_id]
                ticket.results[result.job_id] = result
            self._forget(result.job_id)
        self.counters[f"results_{outcome}"] += 1
        return outcome

    def _forget(self, job_id: int) -> None:
        """A job that is neither pending nor leased any more leaves every table."""
        del self._jobs[job_id]
        self._ticket_of.pop(job_id, None)
        self._failures.pop(job_id, None)
        self._checks.discard(job_id)
        self._excludes.pop(job_id, None)
        self._trusted_only.discard(job_id)

    def fail(
        self,
        job_id: int,
        worker_id: str,
        reason: str,
        others_connected: Callable[[frozenset[str]], bool] = lambda failers: False,
    ) -> bool:
        """A worker could not run a job it holds: re-queue it, away from the workers it failed on.

        The job's ticket fails once ``MAX_FAILURES`` different workers failed it, or
        once it failed ``MAX_FAILURES`` times and no other worker is connected
        (``others_connected(failers)``): one worker's reports cannot end a run while
        others could still run the job.  A check is dropped instead of failing a
        ticket (``is_check`` is then false).  Returns False (and changes nothing) if
        the worker holds no such job.
        """
        lease = self._leases.get(job_id)
        if lease is None or lease.worker_id != worker_id:
            self.counters["failures_ignored"] += 1
            return False
        self.counters["jobs_failed"] += 1
        reasons = self._failures.setdefault(job_id, [])
        reasons.append((worker_id, reason))
        failers = frozenset(worker for worker, _ in reasons)
        others = others_connected(failers)
        if len(failers) < MAX_FAILURES and (others or len(reasons) < MAX_FAILURES):
            if others:
                self._excludes[job_id] = self._excludes.get(job_id, frozenset()) | failers
            self._requeue(job_id)
            return True
        if job_id in self._checks:  # verification gives up on it (the caller is told)
            self._drop_lease(job_id)
            self._forget(job_id)
            return True
        job, ticket = self._jobs[job_id], self._ticket_of[job_id]
        ticket.error = (
            f"job {job_id} ({job.kind} on {job.env.encoding.to_dict()} seed {job.env.seed}) failed "
            f"{len(reasons)} times: " + "; ".join(f"{worker}: {text}" for worker, text in reasons)
        )
        self.cancel(ticket)
        return True

    def cancel(self, ticket: Ticket) -> None:
        """Forget a ticket's unfinished jobs (it failed, or its submitter gave up on it).

        Their late results count as duplicates.
        """
        for job_id in ticket.job_ids:
            if job_id in self._jobs:
                if self._drop_lease(job_id) is None:
                    self._unqueue(job_id, reorder=False)
                self._forget(job_id)
        heapq.heapify(self._pending)

    def abandoned(self, worker_id: str, keep: set[int]) -> list[int]:
        """Re-queue jobs leased to a worker that no longer holds them (all but ``keep``).

        A worker runs one batch at a time, so when it asks for more work every job still
        leased to it that its request does not answer was lost (a reply that never
        reached it) and can be handed out again at once instead of after its lease; and
        no late result of an expired lease of it can come any more.
        """
        self._expired_from.pop(worker_id, None)
        lost = sorted(self._held_by.get(worker_id, set()) - keep)
        for job_id in lost:
            self._requeue(job_id)
        self.counters["jobs_requeued_reply_lost"] += len(lost)
        return lost

    def expire(self, now: float) -> list[int]:
        """Re-queue jobs whose lease has run out; returns their ids."""
        expired = [(job_id, lease) for job_id, lease in self._leases.items() if lease.deadline <= now]
        for job_id, lease in expired:
            self._expired_from.setdefault(lease.worker_id, set()).add(job_id)
            self._requeue(job_id)
        self.counters["leases_expired"] += len(expired)
        return [job_id for job_id, _ in expired]

    def worker_lost(self, worker_id: str) -> list[int]:
        """Re-queue every job leased to a worker that is gone; returns their ids."""
        self._expired_from.pop(worker_id, None)
        lost = sorted(self._held_by.get(worker_id, ()))
        for job_id in lost:
            self._requeue(job_id)
        self.counters["jobs_requeued_worker_lost"] += len(lost)
        return lost

    def _requeue(self, job_id: int) -> None:
        if self._drop_lease(job_id) is not None:
            if job_id in self._excludes or job_id in self._trusted_only:
                self._pending_restricted.append(job_id)
            else:
                heapq.heappush(self._pending, job_id)
            self._pending_rollouts += self._jobs[job_id].rollouts

    def _unqueue(self, job_id: int, reorder: bool = True) -> None:
        """Take a pending job out of its queue (``reorder``: restore the heap now, else the caller will)."""
        if job_id in self._pending_restricted:
            self._pending_restricted.remove(job_id)
        else:
            self._pending.remove(job_id)
            if reorder:
                heapq.heapify(self._pending)
        self._pending_rollouts -= self._jobs[job_id].rollouts

    def _drop_lease(self, job_id: int) -> _Lease | None:
        lease = self._leases.pop(job_id, None)
        if lease is not None:
            self._leased_rollouts -= self._jobs[job_id].rollouts
            held = self._held_by[lease.worker_id]
            held.discard(job_id)
            if not held:
                del self._held_by[lease.worker_id]
        return lease
