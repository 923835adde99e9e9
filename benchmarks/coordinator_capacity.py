"""Coordinator capacity: jobs/s it hands out and takes back from instant stand-in workers.

Prints one JSON line.  Stand-in workers (``benchmarks.standin_worker``, the real
protocol with answers computed instantly) run in separate processes, several client
sessions each, asking for ``--want`` jobs per request; the coordinator runs plans of
tiny eval jobs back to back.  Target: >= 2,000 jobs/s (about 1,000 workers at
half-second jobs).

    python -m benchmarks.coordinator_capacity [--seconds 10] [--processes 2] [--sessions 2] [--want 8]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import threading
import time

import numpy as np

from benchmarks.loopback import free_endpoint
from benchmarks.standin_worker import run_standin
from coordinator.job_plan import JobPlan
from coordinator.service import RolloutService
from protocol.encoding import FLAT
from protocol.messages import EnvSpec
from protocol.noise_table import NoiseTable

PLAN_JOBS = 2000


def _standin_process(connect: str, namespace: str, sessions: int, want: int, stop) -> None:
    local_stop = threading.Event()
    threads = [
        threading.Thread(target=run_standin, args=(connect, namespace, local_stop, want))
        for _ in range(sessions)
    ]
    for thread in threads:
        thread.start()
    stop.wait()
    local_stop.set()
    for thread in threads:
        thread.join()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--processes", type=int, default=2, help="stand-in worker processes")
    parser.add_argument("--sessions", type=int, default=2, help="stand-in workers (sessions) per process")
    parser.add_argument("--want", type=int, default=8, help="jobs asked for per request")
    args = parser.parse_args()
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as cache:
        table = NoiseTable.open(seed=0, size=2**16, cache_dir=cache)
        with RolloutService(free_endpoint(), table, namespace=f"poet/capacity-{os.getpid()}") as service:
            stop = context.Event()
            procs = [
                context.Process(
                    target=_standin_process,
                    args=(service.listen, service.namespace, args.sessions, args.want, stop),
                )
                for _ in range(args.processes)
            ]
            for proc in procs:
                proc.start()
            try:
                theta = np.zeros(2804)
                warmup = JobPlan(service)
                for i in range(100):
                    warmup.evaluate(theta, EnvSpec(FLAT, i), 10)
                warmup.run()
                jobs, start = 0, time.perf_counter()
                while time.perf_counter() - start < args.seconds:
                    plan = JobPlan(service)
                    for i in range(PLAN_JOBS):
                        plan.evaluate(theta, EnvSpec(FLAT, i), 10)
                    plan.run()
                    jobs += PLAN_JOBS
                seconds = time.perf_counter() - start
                workers = service.worker_count
            finally:
                stop.set()
                for proc in procs:
                    proc.join(timeout=15)
                    if proc.is_alive():
                        proc.kill()
    print(
        json.dumps(
            {
                "benchmark": "coordinator_capacity",
                "jobs_per_s": round(jobs / seconds),
                "standin_workers": workers,
                "want": args.want,
                "seconds": round(seconds, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
