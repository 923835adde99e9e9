"""The job queue: leases, re-queues, duplicates and ordered results."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.scheduler import Scheduler
from protocol.encoding import FLAT
from protocol.messages import EnvSpec, Job, JobResult

ENV = EnvSpec(FLAT, 0)


def _jobs(count: int, pairs: int = 1) -> list[Job]:
    return [Job(-1, "mirrored", "h", ENV, 10, 0.1, np.arange(pairs, dtype="<i8") + i) for i in range(count)]


def _result(job_id: int, rollouts: int = 2, reward: float = 1.0) -> JobResult:
    return JobResult(
        job_id, np.full(rollouts, reward), np.ones(rollouts, np.int32), np.zeros(rollouts, bool), 0.1
    )


def test_jobs_are_handed_out_oldest_first_and_results_come_back_in_job_order() -> None:
    scheduler = Scheduler(lease_s=10)
    ticket = scheduler.submit(_jobs(5))
    first = scheduler.take("a", 2, now=0)
    second = scheduler.take("b", 10, now=0)
    assert [j.job_id for j in first] == [0, 1] and [j.job_id for j in second] == [2, 3, 4]
    for job_id, reward in [(3, 3.0), (0, 0.0), (4, 4.0), (1, 1.0), (2, 2.0)]:
        assert scheduler.complete(_result(job_id, reward=reward)) == "accepted"
    assert ticket.done
    assert [r.rewards[0] for r in ticket.ordered_results()] == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_expired_leases_are_reissued_and_the_first_result_wins() -> None:
    scheduler = Scheduler(lease_s=5)
    ticket = scheduler.submit(_jobs(2))
    scheduler.take("slow", 2, now=0)
    assert scheduler.expire(now=4.9) == []
    assert scheduler.expire(now=5.0) == [0, 1]
    again = scheduler.take("fast", 2, now=5)
    assert [j.job_id for j in again] == [0, 1]
    assert scheduler.complete(_result(0, reward=7.0)) == "accepted"
    assert scheduler.complete(_result(0, reward=8.0)) == "duplicate"
    assert scheduler.complete(_result(1)) == "accepted"
    assert ticket.ordered_results()[0].rewards[0] == 7.0
    assert scheduler.counters["results_duplicate"] == 1


def test_a_late_result_for_a_requeued_job_is_accepted_and_the_job_leaves_the_queue() -> None:
    scheduler = Scheduler(lease_s=1)
    ticket = scheduler.submit(_jobs(1))
    scheduler.take("a", 1, now=0)
    scheduler.expire(now=2)
    assert scheduler.pending == 1
    assert scheduler.complete(_result(0)) == "accepted"
    assert scheduler.pending == 0 and ticket.done
    assert scheduler.take("b", 1, now=3) == []


def test_lost_worker_jobs_are_requeued() -> None:
    scheduler = Scheduler(lease_s=100)
    scheduler.submit(_jobs(4))
    scheduler.take("a", 2, now=0)
    scheduler.take("b", 2, now=0)
    assert sorted(scheduler.worker_lost("a")) == [0, 1]
    assert scheduler.pending == 2 and scheduler.leased == 2
    assert [j.job_id for j in scheduler.take("c", 5, now=1)] == [0, 1]


def test_unknown_and_invalid_results() -> None:
    scheduler = Scheduler(lease_s=100)
    ticket = scheduler.submit(_jobs(1, pairs=3))
    scheduler.take("a", 1, now=0)
    assert scheduler.complete(_result(99, rollouts=6)) == "unknown"
    assert scheduler.complete(_result(0, rollouts=2)) == "invalid"  # the job has 6 rollouts
    assert scheduler.pending == 1 and not ticket.done  # re-queued for another try
    scheduler.take("b", 1, now=1)
    assert scheduler.complete(_result(0, rollouts=6)) == "accepted"
    assert ticket.done
    assert scheduler.counters["results_unknown"] == scheduler.counters["results_invalid"] == 1


def test_bad_lease() -> None:
    with pytest.raises(ValueError, match="lease_s"):
        Scheduler(lease_s=0)


def test_reported_failures_requeue_at_once_but_only_from_the_lease_holder() -> None:
    scheduler = Scheduler(lease_s=100)
    scheduler.submit(_jobs(2))
    scheduler.take("a", 2, now=0)
    assert not scheduler.fail(0, "b")  # b does not hold job 0
    assert scheduler.fail(0, "a")
    assert not scheduler.fail(0, "a")  # already back in the queue
    assert [j.job_id for j in scheduler.take("b", 5, now=1)] == [0]
    assert scheduler.counters["jobs_failed"] == 1 and scheduler.counters["failures_ignored"] == 2
