"""The coordinator with many workers: jobs/s, its CPU time per result and its memory.

Prints one JSON line (and each worker count's figures on stderr as they come).  For each
worker count it starts that many instant stand-in workers (``poet_zenoh.testing``:
Zenoh sessions speaking the real protocol with the run's secret), ``--per-process`` of
them per process, waits until all are admitted (or ``ADMISSION_TIMEOUT_S``: both counts
are reported), and then runs plans of ``--plan-jobs`` tiny eval jobs back to back for
``--seconds``: jobs/s, the coordinator process's CPU microseconds per result (all its
threads: the dispatcher, Zenoh's), and its resident memory.  Each worker asks for
``--want`` jobs at a time, so that every count sends results in requests of about the
same size.  Goal: >= 2,000 jobs/s, and a per-result cost that stays flat as the workers
grow.  Verification is off unless ``--verify-fraction`` (checks are jobs too, and not
counted).

    python -m benchmarks.worker_scaling [--workers 10 100 500] [--per-process 50] [--seconds 10]
        [--verify-fraction F] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Sequence

import numpy as np

from benchmarks import smoke
from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import RolloutService
from poet_zenoh.testing import STANDIN_FINGERPRINT, free_endpoint, run_sessions
from protocol.credentials import new_secret
from protocol.encoding import FLAT
from protocol.messages import EnvSpec
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions

ADMISSION_TIMEOUT_S = 120
KEYS = (  # the JSON line's (benchmarks.smoke): ``*`` is each worker count's run
    "benchmark",
    "want",
    "plan_jobs",
    "verify_fraction",
    "runs.*.workers",
    "runs.*.admitted",
    "runs.*.admission_s",
    "runs.*.processes",
    "runs.*.jobs_per_s",
    "runs.*.cpu_us_per_result",
    "runs.*.coordinator_rss_mib",
)
SMOKE = {"workers": [2], "per_process": 2, "seconds": 0.0, "plan_jobs": 50}


def resident_mib() -> float:
    """This process's resident memory."""
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _plan(service: RolloutService, jobs: int) -> JobPlan:
    plan = JobPlan(service)
    theta = np.zeros(2804)
    for i in range(jobs):
        plan.evaluate(theta, EnvSpec(FLAT, i), 10)
    return plan


def measure(table: NoiseTable, workers: int, args) -> dict[str, float]:
    """Jobs/s, CPU per result and memory of one coordinator with ``workers`` stand-ins."""
    context = multiprocessing.get_context("spawn")
    options = SessionOptions(new_secret())
    namespace = f"poet/scaling-{os.getpid()}-{workers}"
    listen = free_endpoint()
    service = RolloutService(
        listen,
        table,
        options,
        namespace,
        verify_fraction=args.verify_fraction,
        max_workers=4096,
        fingerprint=STANDIN_FINGERPRINT,
    )
    with service:
        stop = context.Event()
        counts = [min(args.per_process, workers - start) for start in range(0, workers, args.per_process)]
        procs = [
            context.Process(target=run_sessions, args=(listen, namespace, options, n, args.want, stop))
            for n in counts
        ]
        for proc in procs:
            proc.start()
        try:
            started = time.monotonic()
            service.wait_for_workers(workers, timeout=ADMISSION_TIMEOUT_S)
            admitted, admission_s = service.worker_count, time.monotonic() - started
            _plan(service, args.plan_jobs).run()  # every worker has asked once
            results, cpu, start = 0, time.process_time(), time.perf_counter()
            while results == 0 or time.perf_counter() - start < args.seconds:  # one plan at least
                _plan(service, args.plan_jobs).run()
                results += args.plan_jobs
            seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
            return {
                "workers": workers,
                "admitted": admitted,
                "admission_s": round(admission_s, 1),
                "processes": len(procs),
                "jobs_per_s": round(results / seconds),
                "cpu_us_per_result": round(1e6 * cpu / results, 1),
                "coordinator_rss_mib": round(resident_mib(), 1),
            }
        finally:
            stop.set()
            service.close()  # first: a stand-in's held poll then ends now, not in POLL_HOLD_S
            for proc in procs:
                proc.join(timeout=30)
                if proc.is_alive():
                    proc.kill()


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[10, 100, 500])
    parser.add_argument("--per-process", type=int, default=50, help="stand-in sessions per process")
    parser.add_argument("--seconds", type=float, default=10.0, help="per worker count")
    parser.add_argument("--plan-jobs", type=int, default=2000, help="jobs per plan")
    parser.add_argument("--want", type=int, default=4, help="jobs a stand-in asks for at a time")
    parser.add_argument(
        "--verify-fraction", type=float, default=0.0, help="verification (default off: the transport's cost)"
    )
    args = smoke.parse_args(parser, SMOKE, argv)
    with tempfile.TemporaryDirectory() as cache:
        table = NoiseTable.open(seed=0, size=2**16, cache_dir=cache)
        runs = []
        for count in args.workers:
            runs.append(measure(table, count, args))
            print(json.dumps(runs[-1]), file=sys.stderr, flush=True)  # each as it comes: the run is long
    settings = {"want": args.want, "plan_jobs": args.plan_jobs, "verify_fraction": args.verify_fraction}
    print(json.dumps({"benchmark": "worker_scaling", **settings, "runs": runs}))


if __name__ == "__main__":
    main()
