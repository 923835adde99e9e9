"""Turns the algorithm's requests (ES steps, evaluations) into jobs, run all at once.

POET needs, in one iteration, an ES step for every active pair plus evaluations; a
``JobPlan`` collects all of them, submits them to the rollout service as one batch (so
workers never idle while any of it is left) and hands each request its own results,
assembled in job order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coordinator.service import Rollouts
from protocol.encoding import is_solved
from protocol.messages import EnvSpec, Job, JobResult

DEFAULT_PAIRS_PER_JOB = 4


@dataclass(frozen=True)
class Evaluation:
    """One deterministic episode's outcome."""

    reward: float
    steps: int
    reached_end: bool

    @property
    def solved(self) -> bool:
        return is_solved(self.reward, self.reached_end)


@dataclass(frozen=True)
class _Request:
    first_job: int
    job_count: int


class JobPlan:
    """Requests collected for one round trip through the service."""

    def __init__(self, service: Rollouts, pairs_per_job: int = DEFAULT_PAIRS_PER_JOB) -> None:
        if pairs_per_job < 1:
            raise ValueError(f"pairs_per_job must be >= 1, got {pairs_per_job}")
        self.service = service
        self.pairs_per_job = pairs_per_job
        self._jobs: list[Job] = []
        self._requests: list[_Request] = []
        self._params: list[str] = []
        self._results: list[JobResult] | None = None

    def _add(self, jobs: list[Job]) -> int:
        self._requests.append(_Request(len(self._jobs), len(jobs)))
        self._jobs.extend(jobs)
        return len(self._requests) - 1

    def mirrored(
        self, theta: np.ndarray, sigma: float, offsets: np.ndarray, env: EnvSpec, max_steps: int
    ) -> int:
        """Request theta +- sigma*eps_i rollouts for every offset; returns the request's handle."""
        name = self.service.add_params(theta)
        self._params.append(name)
        chunks = [offsets[i : i + self.pairs_per_job] for i in range(0, len(offsets), self.pairs_per_job)]
        return self._add(
            [
                Job(-1, "mirrored", name, env, max_steps, float(sigma), np.asarray(c, dtype="<i8"))
                for c in chunks
            ]
        )

    def evaluate(self, theta: np.ndarray, env: EnvSpec, max_steps: int) -> int:
        """Request one episode of theta; returns the request's handle."""
        name = self.service.add_params(theta)
        self._params.append(name)
        return self._add([Job(-1, "eval", name, env, max_steps)])

    def run(self) -> None:
        """Run every requested job through the service (blocking)."""
        try:
            self._results = self.service.run(self._jobs)
        finally:
            for name in self._params:
                self.service.release_params(name)
            self._params = []

    def _results_of(self, handle: int) -> list[JobResult]:
        if self._results is None:
            raise RuntimeError("JobPlan.run() has not completed")
        request = self._requests[handle]
        return self._results[request.first_job : request.first_job + request.job_count]

    def returns(self, handle: int) -> np.ndarray:
        """A mirrored request's returns, shape (pairs, 2) as [plus, minus], in offset order."""
        rewards = np.concatenate([result.rewards for result in self._results_of(handle)])
        return rewards.reshape(-1, 2)

    @property
    def job_count(self) -> int:
        """Jobs the plan holds."""
        return len(self._jobs)

    @property
    def episodes(self) -> int:
        """Episodes the plan ran (after ``run``)."""
        return sum(len(result.rewards) for result in self._results or ())

    @property
    def env_steps(self) -> int:
        """Environment steps the plan's episodes took (after ``run``)."""
        return sum(int(result.steps.sum()) for result in self._results or ())

    def evaluation(self, handle: int) -> Evaluation:
        """An evaluation request's episode."""
        (result,) = self._results_of(handle)
        return Evaluation(float(result.rewards[0]), int(result.steps[0]), bool(result.reached_end[0]))
