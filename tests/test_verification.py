"""Verification's rules on staged results: sampling, vouching, disputes, verdicts, single workers."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from coordinator.service.scheduler import Scheduler
from coordinator.service.verification import Verifier, same_result
from protocol.encoding import FLAT
from protocol.messages import EnvSpec, Job, JobResult


def _job(job_id: int) -> Job:
    return Job(job_id, "eval", f"{job_id:032x}", EnvSpec(FLAT, job_id), 10)


def _result(job_id: int, reward: float) -> JobResult:
    return JobResult(job_id, np.array([reward]), np.array([5], np.int32), np.array([False]), 0.1)


class Checks:
    """The service's side of checks: a real scheduler, and the parameters held, counted."""

    def __init__(self) -> None:
        self.scheduler = Scheduler(lease_s=100)
        self.held: Counter[str] = Counter()
        self.arbiter = False  # whether a trusted worker is connected

    def submit(self, job: Job, exclude: frozenset[str], trusted_only: bool) -> int:
        return self.scheduler.submit_check(job, exclude, trusted_only)

    def trusted_available(self) -> bool:
        return self.arbiter

    def cancel(self, check_id: int) -> None:
        self.scheduler.cancel_check(check_id)

    def hold(self, job: Job) -> None:
        self.held[job.params] += 1

    def release(self, job: Job) -> None:
        self.held[job.params] -= 1
        assert self.held[job.params] >= 0, "released more often than held"


class Staged:
    """A verifier over a real scheduler, with a chance that samples exactly what a test says."""

    def __init__(self, fraction: float = 0.5, draws: list[float] | None = None) -> None:
        self.checks = Checks()
        self.scheduler = self.checks.scheduler
        self.draws = list(draws or [])
        self.verifier = Verifier(fraction, self.checks, self._chance)
        self.seq = 0

    @property
    def held(self) -> int:
        """Parameters still held (for a worker's latest result or an open case)."""
        return sum(self.checks.held.values())

    def _chance(self) -> float:
        return self.draws.pop(0) if self.draws else 1.0  # 1.0: never sampled

    def record(self, job_id: int, worker: str, reward: float, trusted: bool = False) -> int:
        self.seq += 1
        self.verifier.recorded(self.seq, _job(job_id), _result(job_id, reward), worker, trusted)
        return self.seq

    def run_check(self, worker: str, reward: float, trusted: bool = False):
        """The next check, run by ``worker`` (which must be allowed to take it)."""
        (check,) = self.scheduler.take(worker, 1, now=0, trusted=trusted)
        self.seq += 1
        return check, self.verifier.checked(
            check.job_id, self.seq, _result(check.job_id, reward), worker, trusted
        )


def test_results_are_vouched_only_when_a_check_at_or_after_them_agrees() -> None:
    staged = Staged(draws=[1.0, 0.1])  # the second result is sampled
    first = staged.record(0, "a", 1.0)
    second = staged.record(1, "a", 2.0)
    assert staged.verifier.vouched_mark(second) == first - 1
    assert staged.scheduler.take("a", 5, now=0) == []  # a check never goes to the result's author
    assert staged.held == 2  # a's latest result and the open case keep their job's parameters
    check, verdict = staged.run_check("b", 2.0)
    assert verdict is None and check.env == _job(1).env and check.job_id != 1  # a copy with its own id
    assert staged.verifier.vouched_mark(staged.seq) == staged.seq  # both of a's results, and b's check
    assert staged.held == 0  # settled: nothing kept


def test_trusted_results_need_no_check_and_sampling_follows_the_fraction() -> None:
    staged = Staged(fraction=0.25, draws=[0.3, 0.2])
    staged.record(0, "local", 1.0, trusted=True)  # not even drawn for
    staged.record(1, "a", 1.0)  # drawn 0.3: not sampled at 0.25
    staged.record(2, "a", 1.0)  # drawn 0.2: sampled
    assert staged.draws == [] and len(staged.verifier.cases) == 1
    assert staged.verifier.vouched_mark(staged.seq) == 1


def test_a_disagreement_goes_to_a_third_worker_who_decides() -> None:
    staged = Staged(draws=[0.0])
    staged.record(0, "liar", 9.0)
    _, verdict = staged.run_check("honest", 1.0)
    assert verdict is None and len(staged.verifier.cases) == 1  # no two agree yet
    assert staged.scheduler.take("liar", 1, now=0) == [] and staged.scheduler.take("honest", 1, now=0) == []
    _, verdict = staged.run_check("third", 1.0)
    assert [liar.worker_id for liar in verdict.liars] == ["liar"] and verdict.agreeing == ("honest", "third")
    staged.verifier.discard("liar")
    assert staged.held == 0


def test_a_trusted_checker_decides_at_once_and_is_never_banned() -> None:
    staged = Staged(draws=[0.0, 0.0])
    staged.record(0, "liar", 9.0)
    _, verdict = staged.run_check("local", 1.0, trusted=True)
    assert [liar.worker_id for liar in verdict.liars] == ["liar"]
    staged.record(1, "honest", 1.0)
    _, verdict = staged.run_check("local", 2.0, trusted=True)  # even a wrong trusted result decides
    assert [liar.worker_id for liar in verdict.liars] == ["honest"]


def test_a_liar_checking_others_is_caught_too() -> None:
    staged = Staged(draws=[0.0])
    staged.record(0, "honest", 1.0)
    _, verdict = staged.run_check("liar", 5.0)
    assert verdict is None
    _, verdict = staged.run_check("third", 1.0)
    assert [liar.worker_id for liar in verdict.liars] == ["liar"]


def test_a_discarded_workers_results_no_longer_hold_commits_back() -> None:
    staged = Staged()
    staged.record(0, "a", 1.0)
    assert staged.verifier.vouched_mark(staged.seq) == 0
    staged.verifier.discard("a")
    staged.verifier.discard("a")  # again: nothing left to forget
    assert staged.verifier.vouched_mark(staged.seq) == staged.seq


def test_force_checks_each_blocking_workers_latest_result() -> None:
    staged = Staged()
    staged.record(0, "a", 1.0)
    staged.record(1, "a", 2.0)
    mark = staged.record(2, "b", 3.0)
    assert staged.verifier.force(mark, can_run=lambda exclude: True) == []
    checks = staged.scheduler.take("c", 5, now=0)
    assert sorted(check.env.seed for check in checks) == [1, 2]  # a's latest and b's latest
    assert staged.verifier.force(mark, can_run=lambda exclude: True) == []  # already out: none added
    assert staged.scheduler.pending == 0
    for check in checks:
        staged.seq += 1
        reward = 2.0 if check.env.seed == 1 else 3.0
        staged.verifier.checked(check.job_id, staged.seq, _result(check.job_id, reward), "c", False)
    assert staged.verifier.vouched_mark(staged.seq) == staged.seq and staged.held == 0


def test_a_lone_worker_is_vouched_as_unverifiable_but_a_dispute_waits() -> None:
    staged = Staged(draws=[1.0, 0.0])
    mark = staged.record(0, "alone", 1.0)
    assert staged.verifier.force(mark, can_run=lambda exclude: False) == ["alone"]
    assert staged.verifier.vouched_mark(staged.seq) == staged.seq and staged.scheduler.pending == 0
    assert staged.held == 0
    mark = staged.record(1, "liar", 9.0)
    staged.run_check("honest", 1.0)  # a dispute: nobody left to decide it
    assert staged.verifier.force(mark, can_run=lambda exclude: False) == []
    assert staged.verifier.vouched_mark(staged.seq) < mark
    assert [case.exclude for case in staged.verifier.waiting(lambda exclude: False)] == [{"liar", "honest"}]


def test_equality_is_bit_for_bit() -> None:
    a = _result(0, 0.1 + 0.2)
    assert same_result(a, _result(0, 0.1 + 0.2)) and not same_result(a, _result(0, 0.3))
    assert not same_result(a, JobResult(0, a.rewards, np.array([6], np.int32), a.reached_end, 0.0))
    assert not same_result(a, JobResult(0, a.rewards, a.steps, np.array([True]), 0.0))
    assert same_result(a, JobResult(0, a.rewards, a.steps, a.reached_end, 99.0))  # time is not a result


def test_a_fraction_outside_zero_to_one_is_refused() -> None:
    with pytest.raises(ValueError, match="verify fraction"):
        Verifier(1.5, Checks())


def test_a_result_under_an_open_check_is_not_vouched_by_its_authors_later_checks() -> None:
    """A liar that answers others' checks honestly must not get its own open case vouched."""
    staged = Staged(draws=[0.0, 0.0])
    lie = staged.record(0, "liar", 9.0)  # sampled: its check is open
    staged.record(1, "other", 1.0)  # sampled too, checked by the liar below
    staged.scheduler.take("x", 1, now=0)  # someone holds the check of the lie, not run yet
    _, verdict = staged.run_check("liar", 1.0)  # the liar checks the other's result, honestly
    assert verdict is None
    assert staged.verifier.vouched_mark(staged.seq) < lie  # the lie's own case is still open


def test_a_dispute_goes_to_a_trusted_worker_when_one_is_connected() -> None:
    staged = Staged(draws=[0.0])
    staged.checks.arbiter = True
    staged.record(0, "liar", 9.0)
    staged.run_check("honest", 1.0)
    assert staged.scheduler.take("third", 1, now=0) == []  # an untrusted third may not decide it
    staged.checks.arbiter = False  # the local worker left: the dispute goes to anyone
    staged.verifier.force(0, can_run=lambda exclude: True)
    _, verdict = staged.run_check("third", 1.0)
    assert [liar.worker_id for liar in verdict.liars] == ["liar"]


def test_a_banned_workers_open_checks_are_dropped() -> None:
    staged = Staged(draws=[0.0])
    staged.record(0, "liar", 9.0)
    staged.verifier.discard("liar")
    assert staged.scheduler.pending == 0 and not staged.verifier.cases and staged.held == 0


def test_a_lone_workers_open_check_does_not_block_commits_once_nobody_can_run_it() -> None:
    staged = Staged(draws=[0.0, 0.0])
    own = staged.record(0, "a", 1.0)  # sampled: a check of a's result is open
    staged.record(1, "b", 2.0)  # sampled too
    staged.scheduler.take("x", 1, now=0)  # the check of a's result is out, not answered
    _, verdict = staged.run_check("a", 2.0)  # a checks b's result: a's own results are vouched...
    assert verdict is None and staged.verifier.vouched_mark(staged.seq) < own  # ...but not the open one
    assert staged.verifier.force(staged.seq, can_run=lambda exclude: False) == ["a"]  # b and x left
    assert staged.verifier.vouched_mark(staged.seq) == staged.seq and staged.held == 0
