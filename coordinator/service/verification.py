"""Verification: remote workers' results re-run on another worker and compared bit for bit.

Rollouts are deterministic, so two honest workers return identical results for a job.
A worker holding the run's secret can still lie about rewards; verification is how a
lie is found and undone:

- Every result of an untrusted (remote) worker gets a sequence number and stays
  *unvouched* until a job of that worker returned at or after it has been verified,
  and never while that result's own check is open.  Results of trusted workers (the
  coordinator's own local workers) count as vouched.
- Each untrusted result is, with probability ``fraction``, re-run as a *check* on a
  worker other than its author, chosen by whoever asks first; the draw comes from the
  operating system's randomness, so no worker can predict it (and it never touches
  the run's own seeded generator: verification cannot change a run's outcome).  The
  service shows workers their jobs under random ids in random order, so a check
  looks like any other job.
- The algorithm commits an iteration only when every result before its mark is
  vouched (``vouched_mark``).  When it gets too far ahead it ``force``s: each worker
  still holding it back has its latest result checked at once.
- Equal results vouch for both workers.  Different ones go to a further worker (a
  trusted one if one is connected, whose result decides) until two agree; whoever
  disagrees with them is banned, and all its results are void: the service makes
  the algorithm recompute everything from before its first one, so the run ends as
  an honest run would.
- A check no other connected worker can run (a single worker) cannot be done: when a
  commit waits on one, the worker's results are vouched as *unverifiable* and the
  service says so.  A dispute is never given up: it waits for a worker to decide it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from random import SystemRandom
from typing import Protocol

import numpy as np

from protocol.messages import Job, JobResult

_SYSTEM_RANDOM = SystemRandom()  # unpredictable to workers, and apart from the run's own generator
MAX_OPINIONS = 5  # a job whose results never agree after this many workers bans them all
DEFAULT_VERIFY_FRACTION = 0.05


class CheckQueue(Protocol):
    """Where checks run: the service's scheduler, and its parameters kept for them."""

    def submit(self, job: Job, exclude: frozenset[str], trusted_only: bool) -> int:
        """Queue a copy of ``job`` that no worker in ``exclude`` (and, if ``trusted_only``, no
        untrusted worker) may run; returns its id."""

    def cancel(self, check_id: int) -> None:
        """Forget a queued check."""

    def hold(self, job: Job) -> None:
        """Keep what ``job`` needs (its parameters) until ``release``: a check may come later."""

    def release(self, job: Job) -> None:
        """``job`` may no longer be checked."""

    def trusted_available(self) -> bool:
        """Whether a trusted (local) worker is connected to settle a dispute."""


@dataclass(frozen=True)
class Opinion:
    """One worker's result for a job, with its sequence number."""

    worker_id: str
    trusted: bool
    seq: int
    result: JobResult


def same_result(a: JobResult, b: JobResult) -> bool:
    """Bit-for-bit equality of what a job computed (its elapsed time aside)."""
    return (
        a.rewards.tobytes() == b.rewards.tobytes()
        and np.array_equal(a.steps, b.steps)
        and np.array_equal(a.reached_end, b.reached_end)
    )


@dataclass
class Case:
    """A job under verification: the opinions so far and the check now out for it."""

    job: Job
    opinions: list[Opinion]
    check_id: int = -1
    trusted_only: bool = False  # a dispute, sent to a trusted worker while one is connected

    @property
    def exclude(self) -> frozenset[str]:
        return frozenset(opinion.worker_id for opinion in self.opinions)


@dataclass(frozen=True)
class Verdict:
    """A decided case with disagreement: the workers whose results were wrong."""

    job: Job
    liars: tuple[Opinion, ...]
    agreeing: tuple[str, ...]


@dataclass
class _WorkerResults:
    unvouched: deque[int] = field(default_factory=deque)  # sequence numbers, ascending
    latest: tuple[Job, Opinion] | None = None
    forced: Case | None = None


class Verifier:
    """Sampling, vouching and verdicts; the service runs the checks it submits."""

    def __init__(
        self, fraction: float, checks: CheckQueue, chance: Callable[[], float] = _SYSTEM_RANDOM.random
    ) -> None:
        if not 0 <= fraction <= 1:
            raise ValueError(f"verify fraction must be in [0, 1], got {fraction!r}")
        self.fraction = fraction
        self._checks = checks
        self._chance = chance
        self._workers: dict[str, _WorkerResults] = {}
        self.cases: dict[int, Case] = {}  # check job id -> case

    @property
    def enabled(self) -> bool:
        return self.fraction > 0

    # ------------------------------------------------------------ results in

    def recorded(self, seq: int, job: Job, result: JobResult, worker_id: str, trusted: bool) -> None:
        """An accepted result of a ticket's job: unvouched if untrusted, and maybe sampled."""
        if not self.enabled or trusted:
            return
        mine = self._workers.setdefault(worker_id, _WorkerResults())
        opinion = Opinion(worker_id, trusted, seq, result)
        mine.unvouched.append(seq)
        self._set_latest(mine, (job, opinion))
        if self._chance() < self.fraction:
            self._open(Case(job, [opinion]))

    def checked(
        self, check_id: int, seq: int, result: JobResult, worker_id: str, trusted: bool
    ) -> Verdict | None:
        """A check's result: vouches, asks one more worker, or decides who was wrong."""
        case = self.cases.pop(check_id, None)
        if case is None:
            return None
        case.opinions.append(Opinion(worker_id, trusted, seq, result))
        truth = _majority(case.opinions)
        if truth is None and len(case.opinions) < MAX_OPINIONS:
            self._open(case)  # no two agree yet: one more worker decides
            return None
        self._close(case)
        agrees = [truth is not None and same_result(o.result, truth) for o in case.opinions]
        for opinion, agreed in zip(case.opinions, agrees):
            if agreed:
                self._vouch(opinion.worker_id, opinion.seq)
        liars = tuple(o for o, agreed in zip(case.opinions, agrees) if not agreed and not o.trusted)
        if not liars:
            return None
        agreeing = tuple(o.worker_id for o, agreed in zip(case.opinions, agrees) if agreed)
        return Verdict(case.job, liars, agreeing)

    def check_lost(self, check_id: int) -> None:
        """A check that failed on every worker that tried it: the case is dropped unresolved."""
        case = self.cases.pop(check_id, None)
        if case is not None:
            self._close(case)

    # ------------------------------------------------------------ commits

    def vouched_mark(self, latest_seq: int) -> int:
        """The highest sequence number up to which every result is vouched.

        A result whose own check is still open is not, whatever later checks said: its
        author may have answered those honestly and lied on this one.
        """
        firsts = [mine.unvouched[0] for mine in self._workers.values() if mine.unvouched]
        firsts += [case.opinions[0].seq for case in self.cases.values()]
        return min(firsts) - 1 if firsts else latest_seq

    def force(self, mark: int, can_run: Callable[[frozenset[str]], bool]) -> list[str]:
        """Check at once the latest result of each worker with unvouched results up to ``mark``.

        ``can_run(exclude)`` says whether a connected worker outside ``exclude`` exists.
        A worker whose check nobody else can run is vouched as unverifiable, unless it
        is in an open dispute (then the commit waits for a worker that can decide it);
        returns the unverifiable workers' ids.
        """
        self._retarget_disputes()
        unverifiable = {  # a result's own check that nobody may run holds commits back too
            case.opinions[0].worker_id
            for case in self.cases.values()
            if len(case.opinions) == 1 and case.opinions[0].seq <= mark and not can_run(case.exclude)
        }
        disputed = {
            o.worker_id for case in self.cases.values() if len(case.opinions) > 1 for o in case.opinions
        }
        unverifiable -= disputed
        for worker_id, mine in self._workers.items():
            if not mine.unvouched or mine.unvouched[0] > mark or mine.latest is None:
                continue
            case = mine.forced or Case(mine.latest[0], [mine.latest[1]])
            if not can_run(case.exclude):
                if worker_id not in disputed:
                    unverifiable.add(worker_id)
            elif mine.forced is None:
                mine.forced = case
                self._open(case)
        for worker_id in sorted(unverifiable):
            self._give_up_on(worker_id)
        return sorted(unverifiable)

    def discard(self, worker_id: str) -> None:
        """Forget a banned worker's results: the algorithm undoes them all (``ResultsRevoked``)."""
        for check_id, case in list(self.cases.items()):
            if case.exclude == {worker_id}:  # its results are void: no need to check them
                self._cancel(check_id, case)
        mine = self._workers.pop(worker_id, None)
        if mine is not None:
            self._set_latest(mine, None)

    def waiting(self, can_run: Callable[[frozenset[str]], bool]) -> list[Case]:
        """Cases whose check no connected worker may run (for the service to report)."""
        return [case for case in self.cases.values() if not can_run(case.exclude)]

    # ------------------------------------------------------------ internals

    def _open(self, case: Case) -> None:
        """Queue the case's (next) check; a new case holds its job's parameters until it closes.

        A dispute goes to a trusted worker if one is connected: a liar's own processes
        could otherwise outvote an honest worker.
        """
        if case.check_id < 0:
            self._checks.hold(case.job)
        case.trusted_only = len(case.opinions) > 1 and self._checks.trusted_available()
        case.check_id = self._checks.submit(case.job, case.exclude, case.trusted_only)
        self.cases[case.check_id] = case

    def _retarget_disputes(self) -> None:
        """Disputes sent to trusted workers go to any worker once no trusted one is connected."""
        if self._checks.trusted_available():
            return
        for check_id, case in list(self.cases.items()):
            if case.trusted_only:
                self._checks.cancel(check_id)
                del self.cases[check_id]
                self._open(case)

    def _cancel(self, check_id: int, case: Case) -> None:
        del self.cases[check_id]
        self._checks.cancel(check_id)
        self._close(case)

    def _close(self, case: Case) -> None:
        """A case is decided or given up: its job is no longer needed."""
        self._checks.release(case.job)
        self._close_forced(case)

    def _set_latest(self, mine: _WorkerResults, latest: tuple[Job, Opinion] | None) -> None:
        """A worker's latest result (what a forced check re-runs), its parameters held."""
        if latest is not None:
            self._checks.hold(latest[0])
        if mine.latest is not None:
            self._checks.release(mine.latest[0])
        mine.latest = latest

    def _vouch(self, worker_id: str, seq: int) -> None:
        mine = self._workers.get(worker_id)
        if mine is None:
            return
        while mine.unvouched and mine.unvouched[0] <= seq:
            mine.unvouched.popleft()
        self._forget_if_settled(worker_id)

    def _forget_if_settled(self, worker_id: str) -> None:
        """Nothing of this worker waits any more: keep no record (workers come and go all run long)."""
        mine = self._workers[worker_id]
        if not mine.unvouched and mine.forced is None:
            self._set_latest(mine, None)
            del self._workers[worker_id]

    def _close_forced(self, case: Case) -> None:
        for worker_id, mine in list(self._workers.items()):
            if mine.forced is case:
                mine.forced = None
                self._forget_if_settled(worker_id)

    def _give_up_on(self, worker_id: str) -> None:
        """Vouch a worker's results unverified and drop the checks only it could be compared on."""
        mine = self._workers.pop(worker_id, None)
        if mine is not None:
            self._set_latest(mine, None)
        for check_id, case in list(self.cases.items()):
            if case.exclude == {worker_id}:
                self._cancel(check_id, case)


def _majority(opinions: list[Opinion]) -> JobResult | None:
    """The result to believe: a trusted worker's, else one that two workers agree on."""
    for opinion in opinions:
        if opinion.trusted:
            return opinion.result
    for opinion in opinions:
        if sum(same_result(opinion.result, other.result) for other in opinions) >= 2:
            return opinion.result
    return None
