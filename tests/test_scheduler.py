"""The job queue: leases, re-queues, duplicates and ordered results."""

from __future__ import annotations

import random
from dataclasses import replace

import numpy as np
import pytest

from coordinator.service.scheduler import MAX_FAILURES, Scheduler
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
        assert scheduler.complete(_result(job_id, reward=reward), "a" if job_id < 2 else "b") == "accepted"
    assert ticket.done
    assert [r.rewards[0] for r in ticket.ordered_results()] == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_a_request_gets_at_most_an_even_share_of_the_outstanding_rollouts() -> None:
    scheduler = Scheduler(lease_s=10)
    scheduler.submit(_jobs(12, pairs=4) + [replace(_jobs(1)[0], kind="eval", offsets=np.zeros(0, "<i8"))])
    assert scheduler.rollout_share(workers=2) == 49  # 12 jobs of 8 rollouts and one of 1
    first = scheduler.take("a", 64, now=0, rollout_budget=scheduler.rollout_share(2))
    # The leased jobs still count: the second worker gets as wide a batch, not half the rest.
    second = scheduler.take("b", 64, now=0, rollout_budget=scheduler.rollout_share(2))
    assert [sum(job.rollouts for job in jobs) for jobs in (first, second)] == [48, 49]
    assert scheduler.rollout_share(workers=0) == 97, "no worker known yet: all of them"


def test_the_tail_of_a_large_iteration_goes_out_in_smaller_and_smaller_batches() -> None:
    """Factoring: a quarter of what is left per request (2 workers), never under a lockstep batch."""
    scheduler = Scheduler(lease_s=10)
    ticket = scheduler.submit(_jobs(96, pairs=4))  # 768 rollouts
    batches, held = [], {}
    for worker in ["a", "b"] + ["a", "b"] * 48:  # each worker asks again once its batch is done
        for job in held.pop(worker, []):
            assert scheduler.complete(_result(job.job_id, rollouts=8), worker) == "accepted"
        taken = scheduler.take(worker, 64, now=0, rollout_budget=scheduler.rollout_share(2))
        if taken:
            batches.append(sum(job.rollouts for job in taken))
            held[worker] = taken
    assert batches[:4] == [192, 144, 104, 80]  # ceil(left / 4) in whole jobs of 8
    assert all(size >= 64 for size in batches[:-1]) and sum(batches) == 768
    assert batches == sorted(batches, reverse=True)
    for worker, jobs in held.items():
        for job in jobs:
            scheduler.complete(_result(job.job_id, rollouts=8), worker)
    assert ticket.done


def test_shares_follow_every_change_of_the_queue() -> None:
    """The rollout counts behind the shares stay equal to the jobs in each state, whatever happens."""
    scheduler, rng = Scheduler(lease_s=1), random.Random(7)
    tickets = []

    def counted() -> tuple[int, int]:
        pending = [*scheduler._pending, *scheduler._pending_restricted]
        return (
            sum(scheduler.job(i).rollouts for i in pending),
            sum(scheduler.job(i).rollouts for i in scheduler._leases),
        )

    for step in range(400):
        worker = rng.choice("abc")
        action = rng.randrange(8)
        if action == 0:
            tickets.append(scheduler.submit(_jobs(rng.randint(1, 6), pairs=rng.randint(1, 4))))
        elif action == 1 and scheduler.pending:
            scheduler.take(worker, rng.randint(1, 5), now=step, rollout_budget=scheduler.rollout_share(3))
        elif action == 2 and scheduler._leases:
            job_id = rng.choice(sorted(scheduler._leases))
            holder = scheduler._leases[job_id].worker_id
            scheduler.complete(_result(job_id, rollouts=scheduler.job(job_id).rollouts), holder)
        elif action == 3 and scheduler._leases:
            job_id = rng.choice(sorted(scheduler._leases))
            scheduler.fail(job_id, scheduler._leases[job_id].worker_id, "crashed", lambda failers: True)
        elif action == 4:
            scheduler.worker_lost(worker)
        elif action == 5:
            scheduler.expire(now=step)
        elif action == 6 and tickets:
            scheduler.cancel(tickets.pop(rng.randrange(len(tickets))))
        elif action == 7 and scheduler._leases:
            job_id = rng.choice(sorted(scheduler._leases))
            check = scheduler.submit_check(scheduler.job(job_id), frozenset({worker}))
            if rng.random() < 0.5:
                scheduler.cancel_check(check)
        assert (scheduler._pending_rollouts, scheduler._leased_rollouts) == counted(), step


def test_a_job_bigger_than_the_budget_is_still_handed_out_alone() -> None:
    scheduler = Scheduler(lease_s=10)
    scheduler.submit(_jobs(3, pairs=4))
    assert [j.job_id for j in scheduler.take("a", 10, now=0, rollout_budget=5)] == [0]
    assert len(scheduler.take("b", 2, now=0, rollout_budget=100)) == 2, "the worker's want still caps"


def test_expired_leases_are_reissued_and_the_first_result_wins() -> None:
    scheduler = Scheduler(lease_s=5)
    ticket = scheduler.submit(_jobs(2))
    scheduler.take("slow", 2, now=0)
    assert scheduler.expire(now=4.9) == []
    assert scheduler.expire(now=5.0) == [0, 1]
    again = scheduler.take("fast", 2, now=5)
    assert [j.job_id for j in again] == [0, 1]
    assert scheduler.complete(_result(0, reward=7.0), "fast") == "accepted"
    assert scheduler.complete(_result(0, reward=8.0), "slow") == "duplicate"
    assert scheduler.complete(_result(1), "fast") == "accepted"
    assert ticket.ordered_results()[0].rewards[0] == 7.0
    assert scheduler.counters["results_duplicate"] == 1


def test_only_the_lease_holder_can_complete_a_job() -> None:
    scheduler = Scheduler(lease_s=100)
    ticket = scheduler.submit(_jobs(1))
    scheduler.take("a", 1, now=0)
    assert scheduler.complete(_result(0), "intruder") == "not_lease_holder"
    assert scheduler.pending == 0 and not ticket.done
    assert scheduler.complete(_result(0), "a") == "accepted" and ticket.done
    assert scheduler.counters["results_not_lease_holder"] == 1


def test_a_late_result_counts_until_the_job_is_finished() -> None:
    """A worker whose lease ran out (slow, or its reply delayed) still finishes the job, and its
    later request ends that: nothing of the leases it held can come after it."""
    scheduler = Scheduler(lease_s=1)
    ticket = scheduler.submit(_jobs(3))
    scheduler.take("a", 3, now=0)
    scheduler.expire(now=2)
    assert scheduler.pending == 3 and scheduler.held_by("a")[0] == 3  # its late results are allowed
    assert scheduler.complete(_result(0), "a") == "accepted"  # pending: taken out of the queue
    assert scheduler.pending == 2
    assert [job.job_id for job in scheduler.take("b", 1, now=3)] == [1]
    assert scheduler.complete(_result(1), "a") == "accepted"  # leased to b meanwhile: first wins
    assert scheduler.leased == 0 and scheduler.held_by("b") == (0, 0)
    assert scheduler.complete(_result(1), "b") == "duplicate"
    assert scheduler.complete(_result(2), "intruder") == "not_lease_holder"
    scheduler.abandoned("a", {0, 1})  # a asked again: job 2's result can no longer come from it
    assert scheduler.complete(_result(2), "a") == "not_lease_holder"
    assert scheduler.held_by("a") == (0, 0) and not ticket.done
    assert [job.job_id for job in scheduler.take("c", 1, now=4)] == [2]
    assert scheduler.complete(_result(2), "c") == "accepted" and ticket.done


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
    assert scheduler.complete(_result(99, rollouts=6), "a") == "unknown"
    assert scheduler.complete(_result(1, rollouts=6), "a") == "unknown"  # the next id: not issued yet
    assert scheduler.complete(_result(0, rollouts=2), "intruder") == "not_lease_holder"
    assert scheduler.leased == 1  # a non-holder's result does not cancel a's lease
    assert scheduler.complete(_result(0, rollouts=2), "a") == "invalid"
    assert scheduler.pending == 1 and not ticket.done  # re-queued for another try
    scheduler.take("b", 1, now=1)
    assert scheduler.complete(_result(0, rollouts=6), "b") == "accepted"
    assert ticket.done
    assert scheduler.counters["results_unknown"] == 2 and scheduler.counters["results_invalid"] == 1


def test_bad_lease() -> None:
    with pytest.raises(ValueError, match="lease_s"):
        Scheduler(lease_s=0)


def test_reported_failures_requeue_at_once_but_only_from_the_lease_holder() -> None:
    scheduler = Scheduler(lease_s=100)
    scheduler.submit(_jobs(2))
    scheduler.take("a", 2, now=0)
    assert not scheduler.fail(0, "b", "no")  # b does not hold job 0
    assert scheduler.fail(0, "a", "boom")
    assert not scheduler.fail(0, "a", "boom")  # already back in the queue
    assert [j.job_id for j in scheduler.take("b", 5, now=1)] == [0]
    assert scheduler.counters["jobs_failed"] == 1 and scheduler.counters["failures_ignored"] == 2


def test_a_job_failing_again_and_again_fails_its_ticket_and_cancels_the_rest() -> None:
    scheduler = Scheduler(lease_s=100)
    ticket = scheduler.submit(_jobs(3))
    for attempt in range(MAX_FAILURES):
        (job,) = scheduler.take(f"w{attempt}", 1, now=attempt)
        assert job.job_id == 0 and not ticket.done
        scheduler.fail(0, f"w{attempt}", "Box2D exploded")
    assert ticket.done and "job 0" in ticket.error and "failed 3 times" in ticket.error
    assert "w2: Box2D exploded" in ticket.error
    assert scheduler.pending == 0 and scheduler.leased == 0
    assert scheduler.complete(_result(1), "w9") == "duplicate"


def test_jobs_a_worker_no_longer_holds_are_requeued_when_it_asks_again() -> None:
    scheduler = Scheduler(lease_s=100)
    scheduler.submit(_jobs(4))
    scheduler.take("a", 3, now=0)
    scheduler.take("b", 1, now=0)
    assert scheduler.abandoned("a", keep={1}) == [0, 2]
    assert scheduler.leased == 2 and scheduler.pending == 2
    assert scheduler.counters["jobs_requeued_reply_lost"] == 2


def test_one_worker_cannot_fail_a_job_for_good_while_others_could_run_it() -> None:
    scheduler = Scheduler(lease_s=100)
    ticket = scheduler.submit(_jobs(2))
    for _ in range(MAX_FAILURES + 2):  # the same worker fails job 0 again and again
        assert [job.job_id for job in scheduler.take("evil", 1, now=0)] in ([0], [1], [])
        scheduler.fail(0, "evil", "no", others_connected=lambda failers: True)
    assert not ticket.done and not ticket.error
    assert [job.job_id for job in scheduler.take("evil", 5, now=1)] == []  # it never gets job 0 back
    assert [job.job_id for job in scheduler.take("honest", 5, now=1)] == [0]


def test_failures_from_different_workers_fail_the_ticket() -> None:
    scheduler = Scheduler(lease_s=100)
    ticket = scheduler.submit(_jobs(1))
    for name in ("a", "b", "c"):
        (job,) = scheduler.take(name, 1, now=0)
        scheduler.fail(job.job_id, name, "Box2D exploded", others_connected=lambda failers: True)
    assert ticket.done and "failed 3 times" in ticket.error


def test_checks_go_only_to_the_workers_they_allow() -> None:
    scheduler = Scheduler(lease_s=100)
    (job,) = [j for j in _jobs(1)]
    check = scheduler.submit_check(job, frozenset({"author"}))
    arbiter = scheduler.submit_check(job, frozenset({"author", "other"}), trusted_only=True)
    assert scheduler.take("author", 5, now=0) == []
    assert [j.job_id for j in scheduler.take("other", 5, now=0)] == [check]
    assert scheduler.take("third", 5, now=0) == []  # untrusted: not the arbiter's
    assert [j.job_id for j in scheduler.take("local", 5, now=0, trusted=True)] == [arbiter]
    assert scheduler.complete(_result(arbiter), "local") == "check" and not scheduler.is_check(arbiter)


def test_ids_pending_counts_and_counters_follow_every_event_exactly() -> None:
    scheduler = Scheduler(lease_s=5)
    scheduler.submit(_jobs(3, pairs=2))  # jobs 0-2, 4 rollouts each
    check = scheduler.submit_check(scheduler.job(0), exclude=frozenset({"a"}))
    assert check == 3 and scheduler.pending == 4 and scheduler.is_check(check)
    # "a" may not run the check: it gets the oldest jobs, up to its budget of 8 rollouts.
    assert [job.job_id for job in scheduler.take("a", 10, now=0, rollout_budget=8)] == [0, 1]
    assert scheduler.worker_lost("a") == [0, 1]
    assert [job.job_id for job in scheduler.take("b", 10, now=1)] == [3, 0, 1, 2]  # the check first
    assert scheduler.expire(now=6) == [3, 0, 1, 2]
    scheduler.cancel_check(check)  # pending again: it leaves the queue
    assert not scheduler.is_check(check) and scheduler.job(check) is None and scheduler.pending == 3
    assert scheduler.submit(_jobs(1)).job_ids == (4,)
    assert scheduler.counters == {
        "jobs_submitted": 4,
        "rollouts_submitted": 14,
        "checks_submitted": 1,
        "check_rollouts_submitted": 4,
        "jobs_leased": 6,
        "jobs_requeued_worker_lost": 2,
        "leases_expired": 4,
    }


def test_a_check_one_worker_keeps_failing_is_dropped_after_max_failures() -> None:
    scheduler = Scheduler(lease_s=5)
    scheduler.submit(_jobs(1))
    check = scheduler.submit_check(scheduler.job(0), exclude=frozenset())
    for attempt in range(MAX_FAILURES):
        # No other worker is connected (the default): the failer may take it again.
        assert [job.job_id for job in scheduler.take("w", 1, now=attempt)] == [check]
        assert scheduler.fail(check, "w", "broken") is True
        assert scheduler.is_check(check) is (attempt < MAX_FAILURES - 1)
    assert scheduler.job(check) is None and scheduler.pending == 1 and scheduler.leased == 0


def test_requeued_plain_jobs_go_back_in_id_order() -> None:
    scheduler = Scheduler(lease_s=5)
    scheduler.submit(_jobs(3))
    scheduler.take("a", 1, now=0)
    scheduler.take("b", 1, now=0)
    assert scheduler.worker_lost("b") == [1] and scheduler.worker_lost("a") == [0]
    assert [job.job_id for job in scheduler.take("c", 3, now=1)] == [0, 1, 2]


def test_checks_count_against_a_requests_rollout_budget() -> None:
    scheduler = Scheduler(lease_s=5)
    scheduler.submit(_jobs(1, pairs=2))  # job 0, 4 rollouts
    checks = [scheduler.submit_check(scheduler.job(0), exclude=frozenset()) for _ in range(2)]
    assert [job.job_id for job in scheduler.take("w", 10, now=0, rollout_budget=8)] == checks


def test_failing_a_ticket_for_good_is_reported_as_handled() -> None:
    scheduler = Scheduler(lease_s=5)
    ticket = scheduler.submit(_jobs(1))
    results = []
    for attempt in range(MAX_FAILURES):
        scheduler.take("w", 1, now=attempt)
        results.append(scheduler.fail(0, "w", "broken"))
    assert results == [True] * MAX_FAILURES
    assert ticket.error is not None and scheduler.job(0) is None
