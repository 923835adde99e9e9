"""Running one job batch: protocol ``Job``s in, ``JobResult``s out, without any network.

Parameters arrive by content hash; ``ParamsCache`` fetches each hash once (the fetch
function is injected, so this module is testable offline) and keeps a bounded LRU.
A job that fails (unknown parameters, a bad offset, a non-finite reward) is skipped
and reported as a ``JobFailure``: the coordinator re-queues it at once, so one
bad job never costs the batch's other results or the worker itself.

All rollouts of a batch's jobs with the same step limit (mirrored and eval, on any
environments) run together in lockstep groups, which is much faster than one job at a
time; since each rollout's result is independent of its group, grouping never changes
them.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from protocol.messages import Job, JobFailure, JobResult
from protocol.noise_table import NoiseTable
from worker.rollouts.perturbed import mirrored_params
from worker.rollouts.rollout import rollout_rows

PARAMS_CACHE_SIZE = 64
Fetch = Callable[[str], np.ndarray]


class ParamsCache:
    """Parameter vectors by content hash, fetched on a miss, least recently used evicted.

    ``fetch(hash)`` returns the float64 vector (already verified against its hash) or
    raises with a reason; a failed fetch is not cached, so a later job may retry it.
    """

    def __init__(self, fetch: Fetch, capacity: int = PARAMS_CACHE_SIZE) -> None:
        if capacity < 1:
            raise ValueError(f"params cache capacity must be at least 1, got {capacity}")
        self._fetch = fetch
        self._capacity = capacity
        self._entries: OrderedDict[str, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, name: str) -> np.ndarray:
        """The vector with content hash ``name``, fetching it if it is not cached."""
        if name in self._entries:
            self._entries.move_to_end(name)
            return self._entries[name]
        values = self._fetch(name)
        self._entries[name] = values
        if len(self._entries) > self._capacity:
            self._entries.popitem(last=False)
        return values


@dataclass(frozen=True)
class BatchOutcome:
    """The results of a batch's successful jobs in job order, and its failed jobs."""

    results: tuple[JobResult, ...]
    failures: tuple[JobFailure, ...]


Outcomes = dict[int, JobResult | JobFailure]  # by the job's index in its batch


def run_jobs(jobs: Sequence[Job], table: NoiseTable, params: ParamsCache) -> BatchOutcome:
    """Run every job of a batch; failed jobs are left out of the results and listed."""
    thetas, outcomes = _resolve_params(jobs, params)
    ready = [(index, job) for index, job in enumerate(jobs) if index in thetas]
    for group in _groups(ready):
        outcomes.update(_run_group(group, thetas, table))
    ordered = [outcomes[index] for index in sorted(outcomes)]
    return BatchOutcome(
        tuple(o for o in ordered if isinstance(o, JobResult)),
        tuple(o for o in ordered if isinstance(o, JobFailure)),
    )


def _resolve_params(jobs: Sequence[Job], params: ParamsCache) -> tuple[dict[int, np.ndarray], Outcomes]:
    """Each job's parameters by job index; a hash that cannot be fetched fails its jobs (tried once)."""
    thetas: dict[int, np.ndarray] = {}
    failures: Outcomes = {}
    unavailable: dict[str, str] = {}
    for index, job in enumerate(jobs):
        if job.params not in unavailable:
            try:
                thetas[index] = params.get(job.params)
                continue
            except Exception as error:  # any fetch problem fails the job, never the worker
                unavailable[job.params] = f"parameters {job.params} unavailable: {_describe(error)}"
        failures[index] = JobFailure(job.job_id, unavailable[job.params])
    return thetas, failures


def _groups(ready: list[tuple[int, Job]]) -> Iterable[list[tuple[int, Job]]]:
    """Jobs with the same step limit, run together: all their rollouts share lockstep batches."""
    by_limit: dict[int, list[tuple[int, Job]]] = {}
    for entry in ready:
        by_limit.setdefault(entry[1].max_steps, []).append(entry)
    return by_limit.values()


def _rows(job: Job, theta: np.ndarray, table: NoiseTable) -> np.ndarray:
    """A job's controllers, one row per rollout, in its result's order."""
    if job.kind == "mirrored":
        return mirrored_params(theta, job.sigma, job.offsets, table)
    return theta[None]


def _run_group(group: list[tuple[int, Job]], thetas: dict[int, np.ndarray], table: NoiseTable) -> Outcomes:
    """The group's rollouts in lockstep; if that raises, each job alone, so only the bad one fails."""
    if len(group) == 1:
        index, job = group[0]
        return {index: _attempt(job, lambda: _group_results(group, thetas, table)[0])}
    try:
        grouped = _group_results(group, thetas, table)
    except Exception:  # find the culprit by running the jobs one by one
        outcomes: Outcomes = {}
        for entry in group:
            outcomes.update(_run_group([entry], thetas, table))
        return outcomes
    return {index: _checked(job, result) for (index, job), result in zip(group, grouped)}


def _group_results(
    group: list[tuple[int, Job]], thetas: dict[int, np.ndarray], table: NoiseTable
) -> list[JobResult]:
    """Every rollout of the group's jobs in one lockstep run, split back per job.

    Each rollout's result is independent of the rows beside it, so grouping never
    changes a result; elapsed time is shared out by rollouts.
    """
    start = time.perf_counter()
    rows = [_rows(job, thetas[index], table) for index, job in group]
    envs = [(job.env.encoding, job.env.seed) for (_, job), r in zip(group, rows) for _ in range(len(r))]
    rollouts = rollout_rows(np.concatenate(rows), envs, group[0][1].max_steps)
    per_rollout = (time.perf_counter() - start) / len(rollouts)
    results, first = [], 0
    for (_, job), job_rows in zip(group, rows):
        mine = rollouts[first : first + len(job_rows)]
        first += len(job_rows)
        results.append(
            _result(
                job,
                np.array([r.reward for r in mine]),
                np.array([r.steps for r in mine]),
                np.array([r.reached_end for r in mine]),
                per_rollout * len(mine),
            )
        )
    return results


def _attempt(job: Job, run: Callable[[], JobResult]) -> JobResult | JobFailure:
    """``run()``'s checked result, or the job's failure if it raises."""
    try:
        return _checked(job, run())
    except Exception as error:  # a bad job is skipped; the coordinator re-issues it
        return JobFailure(job.job_id, _describe(error))


def _checked(job: Job, result: JobResult) -> JobResult | JobFailure:
    """The coordinator rejects a whole message holding a non-finite reward, so fail the job here."""
    if not np.isfinite(result.rewards).all():
        return JobFailure(job.job_id, "rollout produced a non-finite reward")
    return result


def _result(
    job: Job, rewards: np.ndarray, steps: np.ndarray, reached: np.ndarray, elapsed: float
) -> JobResult:
    """A JobResult in the wire dtypes, after checking it holds one entry per rollout."""
    if len(rewards) != job.rollouts:
        raise RuntimeError(f"expected {job.rollouts} rollouts, got {len(rewards)}")
    return JobResult(
        job.job_id, rewards.astype(np.float64), steps.astype(np.int32), reached.astype(bool), elapsed
    )


def _describe(error: Exception) -> str:
    return f"{type(error).__name__}: {error}"


class BatchSizer:
    """How many jobs to ask for so that one batch keeps the process busy for ``target_s``.

    Tracks an exponential average of seconds per job; starts with one job, since
    nothing is known yet about this host's speed or the run's episodes.  Batches are
    long enough to hold many rollouts, which the worker steps in lockstep: 8 walkers
    (one job of 4 mirrored pairs) step ~30% slower each than 64 (measured); the
    coordinator keeps batches to at most an even share of an iteration's rollouts, and
    smaller in its tail, so they stay shorter than this where an iteration is small.
    """

    def __init__(self, target_s: float = 5.0, cap: int = 64, smoothing: float = 0.3) -> None:
        self.target_s = target_s
        self.cap = cap
        self.smoothing = smoothing
        self.mean_s: float | None = None

    def record(self, elapsed: Iterable[float]) -> None:
        """Fold the seconds each finished job took into the average."""
        for seconds in elapsed:
            seconds = max(float(seconds), 0.0)
            self.mean_s = (
                seconds if self.mean_s is None else self.mean_s + self.smoothing * (seconds - self.mean_s)
            )

    def want(self) -> int:
        """The batch size to ask for next, in [1, cap]."""
        if self.mean_s is None:
            return 1
        if self.mean_s <= 0:
            return self.cap
        return max(1, min(self.cap, round(self.target_s / self.mean_s)))
