"""The coordinator's job queue: pending jobs, leases, results; no network, no threads.

Jobs are deterministic (an environment's seed fixes its course and push, and noise
comes from the shared table), so any copy of a job's result is equal: a job whose
worker vanished or whose lease expired is simply handed out again.  A result counts
only when it comes from the worker holding the job's lease; everything else is
dropped with its reason.  Pending jobs are handed out oldest first.  A ticket's
results are returned in job order, so what the algorithm sees does not depend on the
number of workers, their speed or their failures.

Besides tickets' jobs the queue holds *checks*: copies of finished jobs that
verification has another worker run (``submit_check``), never handed to the workers
it excludes, and handed out before tickets' jobs.
"""

from __future__ import annotations

import heapq
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from protocol.messages import Job, JobResult

MAX_FAILURES = 3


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
        self._failures: dict[int, list[str]] = {}
        self._check_excludes: dict[int, frozenset[str]] = {}  # live checks -> workers not to run them
        self._pending_checks: list[int] = []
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
        self.counters["jobs_submitted"] += len(numbered)
        self.counters["rollouts_submitted"] += sum(job.rollouts for job in numbered)
        return ticket

    def submit_check(self, job: Job, exclude: frozenset[str]) -> int:
        """Queue a copy of ``job`` (a new id, no ticket) that no worker in ``exclude`` may run."""
        check = replace(job, job_id=self._next_id)
        self._next_id += 1
        self._jobs[check.job_id] = check
        self._check_excludes[check.job_id] = exclude
        self._pending_checks.append(check.job_id)
        self.counters["checks_submitted"] += 1
        self.counters["check_rollouts_submitted"] += check.rollouts
        return check.job_id

    def is_check(self, job_id: int) -> bool:
        return job_id in self._check_excludes

    def cancel_check(self, job_id: int) -> None:
        """Forget a check (verification no longer needs it); its late result counts as unknown."""
        if self._check_excludes.pop(job_id, None) is not None:
            del self._jobs[job_id]
            self._failures.pop(job_id, None)
            if self._drop_lease(job_id) is None:
                self._pending_checks.remove(job_id)

    @property
    def pending(self) -> int:
        """Jobs waiting for a worker, checks included."""
        return len(self._pending) + len(self._pending_checks)

    @property
    def leased(self) -> int:
        return len(self._leases)

    def rollout_share(self, workers: int) -> int:
        """An even share among ``workers`` of the outstanding (pending or leased) jobs' rollouts.

        A request takes at most this many rollouts (``take``): when an iteration's jobs
        arrive while all workers wait, each gets an equally wide batch (rollouts stepped
        in lockstep are much faster per step when many), instead of the first ones
        taking what the others would have run beside them; leased jobs count, so a
        later request does not get a smaller half of the rest.
        """
        outstanding = sum(
            self._jobs[job_id].rollouts for job_id in (*self._pending, *self._pending_checks, *self._leases)
        )
        return -(-outstanding // max(1, workers))

    def held_by(self, worker_id: str) -> tuple[int, int]:
        """How many jobs a worker holds, and their rollouts (what its next results may hold)."""
        held = self._held_by.get(worker_id, ())
        return len(held), sum(self._jobs[job_id].rollouts for job_id in held)

    def take(self, worker_id: str, want: int, now: float, rollout_budget: int | None = None) -> list[Job]:
        """Lease up to ``want`` of the oldest pending jobs to a worker.

        With a ``rollout_budget``, the jobs taken hold at most that many rollouts in
        all, unless one job alone holds more.  Checks the worker may run come first.
        """
        taken, rollouts = [], 0
        for job_id in list(self._pending_checks):
            job = self._jobs[job_id]
            if len(taken) >= want or (
                taken and rollout_budget is not None and rollouts + job.rollouts > rollout_budget
            ):
                break
            if worker_id not in self._check_excludes[job_id]:
                self._pending_checks.remove(job_id)
                self._lease(job_id, worker_id, now)
                taken.append(job)
                rollouts += job.rollouts
        while self._pending and len(taken) < want:
            job = self._jobs[self._pending[0]]
            if taken and rollout_budget is not None and rollouts + job.rollouts > rollout_budget:
                break
            heapq.heappop(self._pending)
            self._lease(job.job_id, worker_id, now)
            taken.append(job)
            rollouts += job.rollouts
        self.counters["jobs_leased"] += len(taken)
        return taken

    def _lease(self, job_id: int, worker_id: str, now: float) -> None:
        self._leases[job_id] = _Lease(worker_id, now + self.lease_s)
        self._held_by.setdefault(worker_id, set()).add(job_id)

    def job(self, job_id: int) -> Job | None:
        """A live job (pending or leased), or None."""
        return self._jobs.get(job_id)

    def complete(self, result: JobResult, worker_id: str) -> str:
        """Record a result; returns what happened to it (also counted in ``counters``).

        ``accepted``: the result of a ticket's job, from the worker holding its lease.
        ``check``: the same for a check (the caller hands it to verification).
        ``not_lease_holder``: the job is live, but leased to another worker or to
        none.  ``duplicate``: the job was issued and is no longer live (it has its
        result, or its ticket was cancelled).  ``unknown``: no such job was issued.  ``invalid``: the
        lease holder's result does not fit the job, which counts as a failure of it.
        """
        job, lease = self._jobs.get(result.job_id), self._leases.get(result.job_id)
        if job is None:
            # Ids are only ever retired by their first result, so an issued id that is
            # no longer live has finished.
            outcome = "duplicate" if 0 <= result.job_id < self._next_id else "unknown"
        elif lease is None or lease.worker_id != worker_id:
            outcome = "not_lease_holder"
        elif len(result.rewards) != job.rollouts:
            outcome = "invalid"
            self.fail(
                result.job_id,
                worker_id,
                f"{len(result.rewards)} rollouts in the result, {job.rollouts} in the job",
            )
        else:
            outcome = "check" if result.job_id in self._check_excludes else "accepted"
            self._retire(result.job_id)
            if outcome == "accepted":
                ticket = self._ticket_of.pop(result.job_id)
                ticket.results[result.job_id] = result
        self.counters[f"results_{outcome}"] += 1
        return outcome

    def _retire(self, job_id: int) -> None:
        """A leased job is done: forget it."""
        del self._jobs[job_id]
        self._check_excludes.pop(job_id, None)
        self._failures.pop(job_id, None)
        self._drop_lease(job_id)

    def fail(self, job_id: int, worker_id: str, reason: str) -> bool:
        """A worker could not run a job it holds: re-queue it now, or after ``MAX_FAILURES``
        fail its ticket (a check is dropped instead: ``is_check`` is then false).
        Returns False (and changes nothing) if the worker holds no such job."""
        lease = self._leases.get(job_id)
        if lease is None or lease.worker_id != worker_id:
            self.counters["failures_ignored"] += 1
            return False
        self.counters["jobs_failed"] += 1
        reasons = self._failures.setdefault(job_id, [])
        reasons.append(f"{worker_id}: {reason}")
        if len(reasons) < MAX_FAILURES:
            self._requeue(job_id)
            return True
        if job_id in self._check_excludes:  # verification gives up on it (the caller is told)
            self._retire(job_id)
            return True
        job, ticket = self._jobs[job_id], self._ticket_of[job_id]
        ticket.error = (
            f"job {job_id} ({job.kind} on {job.env.encoding.to_dict()} seed {job.env.seed}) failed "
            f"{len(reasons)} times: " + "; ".join(reasons)
        )
        self.cancel(ticket)
        return True

    def cancel(self, ticket: Ticket) -> None:
        """Forget a ticket's unfinished jobs (it failed, or its submitter gave up on it).

        Their late results count as unknown.
        """
        for job_id in ticket.job_ids:
            if job_id in self._jobs:
                del self._jobs[job_id], self._ticket_of[job_id]
                self._failures.pop(job_id, None)
                if self._drop_lease(job_id) is None:
                    self._pending.remove(job_id)
        heapq.heapify(self._pending)

    def abandoned(self, worker_id: str, keep: set[int]) -> list[int]:
        """Re-queue jobs leased to a worker that no longer holds them (all but ``keep``).

        A worker runs one batch at a time, so when it asks for more work every job still
        leased to it that its request does not answer was lost (a reply that never
        reached it) and can be handed out again at once instead of after its lease.
        """
        lost = sorted(self._held_by.get(worker_id, set()) - keep)
        for job_id in lost:
            self._requeue(job_id)
        self.counters["jobs_requeued_reply_lost"] += len(lost)
        return lost

    def expire(self, now: float) -> list[int]:
        """Re-queue jobs whose lease has run out; returns their ids."""
        expired = [job_id for job_id, lease in self._leases.items() if lease.deadline <= now]
        for job_id in expired:
            self._requeue(job_id)
        self.counters["leases_expired"] += len(expired)
        return expired

    def worker_lost(self, worker_id: str) -> list[int]:
        """Re-queue every job leased to a worker that is gone; returns their ids."""
        lost = sorted(self._held_by.get(worker_id, ()))
        for job_id in lost:
            self._requeue(job_id)
        self.counters["jobs_requeued_worker_lost"] += len(lost)
        return lost

    def _requeue(self, job_id: int) -> None:
        if self._drop_lease(job_id) is not None:
            if job_id in self._check_excludes:
                self._pending_checks.append(job_id)
            else:
                heapq.heappush(self._pending, job_id)

    def _drop_lease(self, job_id: int) -> _Lease | None:
        lease = self._leases.pop(job_id, None)
        if lease is not None:
            held = self._held_by[lease.worker_id]
            held.discard(job_id)
            if not held:
                del self._held_by[lease.worker_id]
        return lease
