"""An in-process stand-in for the rollout service: POET's loop runs on it without Zenoh or Box2D.

It answers every round trip at once with a function of each job and the parameters the job
names, and keeps every job and parameter vector it was given, so a test can see exactly what
the loop asked for (which agents, which environments, which sigma) and in which round trip.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from coordinator.service import ResultsRevoked
from poet_zenoh.testing import fake_rewards
from protocol.messages import Job, JobResult, params_hash

# A job's episode rewards from the job and the parameter vector it names.
Rewards = Callable[[Job, np.ndarray], np.ndarray]


def job_rewards(job: Job, theta: np.ndarray) -> np.ndarray:
    """``fake_rewards``: rewards that depend on the job only, never on the agent."""
    return fake_rewards(job)


class InstantService:
    """What the loop asks of the rollout service, answered at once with ``rewards``."""

    worker_count = 1
    remote_workers = 0
    result_mark = 0
    verify_fraction = 0.0

    def __init__(self, rewards: Rewards = job_rewards) -> None:
        self.rewards = rewards
        self.params: dict[str, np.ndarray] = {}
        self.batches: list[list[Job]] = []  # one per round trip (JobPlan.run)

    def add_params(self, theta: np.ndarray) -> str:
        name = params_hash(theta)
        self.params[name] = np.array(theta, dtype=np.float64)
        return name

    def release_params(self, name: str) -> None:
        pass

    def run(self, jobs: Sequence[Job]) -> list[JobResult]:
        self.batches.append(list(jobs))
        results = []
        for job in jobs:
            rewards = np.asarray(self.rewards(job, self.params[job.params]), dtype=np.float64)
            count = len(rewards)
            results.append(JobResult(job.job_id, rewards, np.ones(count, "<i4"), np.zeros(count, bool), 0.0))
        return results

    def vouched_through(self, mark: int) -> bool:
        return True

    def request_vouch(self, mark: int) -> None:
        pass

    def wait_vouched(self, mark: int) -> None:
        pass

    def rewound(self, workers: frozenset[str]) -> None:
        pass

    def take_contributors(self) -> frozenset[str]:
        return frozenset()

    @property
    def jobs(self) -> list[Job]:
        return [job for batch in self.batches for job in batch]


class RevokingOnceService(InstantService):
    """The first time the caller asks whether its results are vouched for, they are revoked (a
    banned worker's results were in use): the loop must go back to its last commit."""

    revoked = False

    def vouched_through(self, mark: int) -> bool:
        if not self.revoked:
            self.revoked = True
            raise ResultsRevoked(frozenset({"liar"}))
        return True


class CaughtLateService(InstantService):
    """A remote worker, "liar", answers every round trip from the ``lies_from``-th on with rewards a
    little off; its results are vouched for (so committed) until the ``caught_at``-th round trip,
    where it is banned (ResultsRevoked naming it); from then on every result is honest."""

    def __init__(self, rewards: Rewards, lies_from: int, caught_at: int) -> None:
        super().__init__(rewards)
        self.lies_from, self.caught_at = lies_from, caught_at
        self.trips = 0
        self.banned = False
        self.lied_in: set[int] = set()  # the round trips it lied in
        self._contributors: set[str] = set()

    def run(self, jobs: Sequence[Job]) -> list[JobResult]:
        self.trips += 1
        if not self.banned and self.trips == self.caught_at:
            self.banned = True
            raise ResultsRevoked(frozenset({"liar"}))
        results = super().run(jobs)
        if not self.banned and self.trips >= self.lies_from:
            self._contributors.add("liar")
            self.lied_in.add(self.trips)
            for result in results:
                result.rewards[:] += 0.25
        return results

    def take_contributors(self) -> frozenset[str]:
        taken, self._contributors = frozenset(self._contributors), set()
        return taken
