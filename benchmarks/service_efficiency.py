"""Efficiency of the distributed service: 2 local workers against 2x one process alone.

Prints one JSON line.  The same mirrored jobs (Hardcore-like course, fresh controllers,
4 pairs per job) run (a) in this process through ``worker.jobs.run_jobs`` with no
network, and (b) through a coordinator (``RolloutService``) with one ``poet-worker``
program of 2 processes on loopback.  ``efficiency`` = service episodes/s divided by 2x
the single-process episodes/s; the target is >= 0.9.  The single-process figure is
measured right before and right after the service run and averaged, because this
machine's speed drifts; the service is timed after its workers have connected and
loaded the noise table.

    python -m benchmarks.service_efficiency [--jobs 96] [--max-steps 400]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.env_speed import HARDCORE_LIKE
from benchmarks.loopback import free_endpoint
from coordinator.job_plan import JobPlan
from coordinator.local_workers import LocalWorkers
from coordinator.service import RolloutService
from protocol.controller import initial_parameters
from protocol.messages import EnvSpec, Job, params_hash
from protocol.noise_table import NoiseTable, draw_offsets
from protocol.stable_random import StableRandom
from worker.jobs import ParamsCache, run_jobs

PAIRS_PER_JOB = 4
WORKERS = 2


def _plan(service: RolloutService, theta: np.ndarray, offsets: np.ndarray, max_steps: int) -> JobPlan:
    plan = JobPlan(service, PAIRS_PER_JOB)
    plan.mirrored(theta, 0.1, offsets, EnvSpec(HARDCORE_LIKE, 0), max_steps)
    return plan


def single_process(theta: np.ndarray, offsets: np.ndarray, table: NoiseTable, max_steps: int) -> float:
    """Episodes/s of the jobs run in this process as one batch (the widest lockstep)."""
    name = params_hash(theta)
    jobs = [
        Job(i, "mirrored", name, EnvSpec(HARDCORE_LIKE, 0), max_steps, 0.1, offsets[s : s + PAIRS_PER_JOB])
        for i, s in enumerate(range(0, len(offsets), PAIRS_PER_JOB))
    ]
    cache = ParamsCache(lambda _: theta)
    start = time.perf_counter()
    episodes = sum(len(r.rewards) for r in run_jobs(jobs, table, cache).results)  # all in lockstep
    return episodes / (time.perf_counter() - start)


def through_service(
    theta: np.ndarray, offsets: np.ndarray, table: NoiseTable, max_steps: int, cache_dir: Path
) -> tuple[float, int]:
    """Episodes/s of the same jobs through a coordinator and 2 local worker processes."""
    with RolloutService(free_endpoint(), table, namespace=f"poet/bench-{os.getpid()}") as service:
        with LocalWorkers(service.listen, service.namespace, WORKERS, ["--cache-dir", str(cache_dir)]):
            deadline = time.monotonic() + 60
            while service.worker_count < WORKERS and time.monotonic() < deadline:
                time.sleep(0.05)  # a benchmark waiting for its workers to start, not a test
            warmup = _plan(service, theta, offsets[: WORKERS * PAIRS_PER_JOB], 20)
            warmup.run()  # both workers connected, table loaded
            plan = _plan(service, theta, offsets, max_steps)
            start = time.perf_counter()
            plan.run()
            seconds = time.perf_counter() - start
            return plan.episodes / seconds, service.worker_count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=96, help="mirrored jobs of 4 pairs each")
    parser.add_argument("--max-steps", type=int, default=400, help="episode step limit")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as cache_dir:
        table = NoiseTable.open(seed=0, size=2**22, cache_dir=cache_dir)
        theta = initial_parameters(0)
        offsets = draw_offsets(StableRandom(1), args.jobs * PAIRS_PER_JOB, table.size)
        before = single_process(theta, offsets, table, args.max_steps)
        distributed, workers = through_service(theta, offsets, table, args.max_steps, Path(cache_dir))
        after = single_process(theta, offsets, table, args.max_steps)
    alone = (before + after) / 2
    print(
        json.dumps(
            {
                "benchmark": "service_efficiency",
                "jobs": args.jobs,
                "episodes": args.jobs * PAIRS_PER_JOB * 2,
                "max_steps": args.max_steps,
                "single_process_episodes_per_s": round(alone, 1),
                "single_process_before_after": [round(before, 1), round(after, 1)],
                "service_episodes_per_s": round(distributed, 1),
                "workers": workers,
                "efficiency": round(distributed / (WORKERS * alone), 3),
            }
        )
    )


if __name__ == "__main__":
    main()
