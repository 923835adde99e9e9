"""An in-process stand-in for the rollout service: POET's loop runs on it without Zenoh or Box2D.

It answers every round trip at once with a function of each job and the parameters the job
names, and keeps every job and parameter vector it was given, so a test can see exactly what
the loop asked for (which agents, which environments, which sigma) and in which round trip.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from types import SimpleNamespace

import numpy as np

from benchmarks.standin_worker import fake_rewards
from coordinator.service import ResultsRevoked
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
    verifier = SimpleNamespace(fraction=0.0)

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

    def rewound(self) -> None:
        pass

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
            raise ResultsRevoked("a banned worker's results were in use")
        return True
