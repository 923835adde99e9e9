"""What the algorithm and the experiments see of the rollouts: one small interface, whoever runs them.

``RolloutService`` (Zenoh, local and remote workers) implements it; so can anything that
runs jobs and returns their results in job order.  Where remote workers take part, their
results count only once vouched for, and a ban revokes them (``ResultsRevoked``); an
implementation without untrusted workers vouches for everything at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from protocol.errors import PoetError
from protocol.messages import Job, JobResult

_REVOKED = "a banned worker's results were in use"


class ResultsRevoked(PoetError, RuntimeError):
    """Workers were banned (``workers``): none of their results may stay in the run.

    The caller must drop what it computed since its last commit, and every commit that
    used their results, and go on from there (then call ``rewound``); the recomputation
    gets honest results.
    """

    def __init__(self, workers: frozenset[str] = frozenset()) -> None:
        super().__init__(_REVOKED + (f": {', '.join(sorted(workers))}" if workers else ""))
        self.workers = workers


class Rollouts(Protocol):
    """Jobs out, results back in job order, and which results may be committed."""

    @property
    def worker_count(self) -> int:
        """Workers taking jobs now."""

    @property
    def remote_workers(self) -> int:
        """Those of them whose results need vouching for."""

    @property
    def verify_fraction(self) -> float:
        """The share of remote workers' jobs checked on another worker (0: none)."""

    @property
    def result_mark(self) -> int:
        """The sequence number of the latest result: what the caller has received so far."""

    def add_params(self, params: np.ndarray) -> str:
        """Make a parameter vector fetchable by the jobs that name it; returns its content hash."""

    def release_params(self, name: str) -> None:
        """No job of the caller needs this parameter vector any more."""

    def run(self, jobs: Sequence[Job]) -> list[JobResult]:
        """Run jobs; their results in job order (ResultsRevoked: see above)."""

    def vouched_through(self, mark: int) -> bool:
        """Whether every result up to ``mark`` may be committed."""

    def request_vouch(self, mark: int) -> None:
        """Have the results up to ``mark`` vouched for soon, without waiting."""

    def wait_vouched(self, mark: int) -> None:
        """Block until the results up to ``mark`` are vouched for."""

    def take_contributors(self) -> frozenset[str]:
        """The remote workers whose results came since the last call (what a ban must undo)."""

    def rewound(self, workers: frozenset[str]) -> None:
        """The caller undid everything ``workers``' results reached: new results count again."""
