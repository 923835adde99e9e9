"""Coordinator capacity: jobs/s it hands out and takes back from instant stand-in workers.

Prints one JSON line.  Stand-in workers (``poet_zenoh.testing``, the real
protocol with answers computed instantly) run in separate processes, several client
sessions each, asking for ``--want`` jobs per request; the coordinator runs plans of
tiny eval jobs back to back.  Target: >= 2,000 jobs/s (about 1,000 workers at
half-second jobs).  Measured for each way of running, one after the other in the
same run: ``insecure`` (no authentication, as before authentication existed),
``auth`` (the run's secret, the default), ``tls`` (secret and mutual TLS), each with
verification off, and ``auth_verify`` (secret, verification at its default
fraction: the checks are jobs too, not counted in jobs/s); ``--ways`` picks some.

    python -m benchmarks.coordinator_capacity [--seconds 10] [--processes 2] [--sessions 2] [--want 8]
        [--plan-jobs 2000] [--ways insecure auth tls auth_verify] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks import smoke
from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import DEFAULT_VERIFY_FRACTION, RolloutService
from poet_zenoh.testing import STANDIN_FINGERPRINT, free_endpoint, make_certificates, run_sessions
from protocol.credentials import new_secret
from protocol.encoding import FLAT
from protocol.messages import EnvSpec
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions, TlsFiles

WAYS = ("insecure", "auth", "tls", "auth_verify")
# The JSON line's (benchmarks.smoke): ``{ways}`` stands for each of the ways measured (``ways``);
# ``jobs_per_s`` (auth's, the default way) only with auth among them (as by default and in --smoke).
KEYS = ("benchmark", "ways", "jobs_per_s_{ways}", "jobs_per_s", "standin_workers", "want", "seconds_each")
# The secret alone and with TLS: the others differ from these only in their settings.
SMOKE = {"seconds": 0.0, "processes": 1, "sessions": 1, "plan_jobs": 50, "ways": ["auth", "tls"]}


def measure(
    table: NoiseTable, listen: str, coordinator: SessionOptions, worker: SessionOptions, verify: float, args
) -> tuple[float, int]:
    """Jobs/s of plans of tiny eval jobs through one service, and how many stand-ins served them."""
    context = multiprocessing.get_context("spawn")
    namespace = f"poet/capacity-{os.getpid()}"
    with RolloutService(
        listen, table, coordinator, namespace, verify_fraction=verify, fingerprint=STANDIN_FINGERPRINT
    ) as service:
        stop = context.Event()
        procs = [
            context.Process(
                target=run_sessions, args=(listen, namespace, worker, args.sessions, args.want, stop)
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
            while jobs == 0 or time.perf_counter() - start < args.seconds:  # one plan at least
                plan = JobPlan(service)
                for i in range(args.plan_jobs):
                    plan.evaluate(theta, EnvSpec(FLAT, i), 10)
                plan.run()
                jobs += args.plan_jobs
            return jobs / (time.perf_counter() - start), service.worker_count
        finally:
            stop.set()
            service.close()  # first: a stand-in's held poll then ends now, not in POLL_HOLD_S
            for proc in procs:
                proc.join(timeout=15)
                if proc.is_alive():
                    proc.kill()


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="per way of running")
    parser.add_argument("--processes", type=int, default=2, help="stand-in worker processes")
    parser.add_argument("--sessions", type=int, default=2, help="stand-in workers (sessions) per process")
    parser.add_argument("--want", type=int, default=8, help="jobs asked for per request")
    parser.add_argument("--plan-jobs", type=int, default=2000, help="tiny eval jobs per plan")
    parser.add_argument("--ways", nargs="+", default=list(WAYS), choices=WAYS, help="ways of running")
    args = smoke.parse_args(parser, SMOKE, argv)
    secret = new_secret()
    figures: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as cache:
        table = NoiseTable.open(seed=0, size=2**16, cache_dir=cache)
        pki = make_certificates(Path(cache) / "tls")
        tls_endpoint = free_endpoint().replace("tcp/", "tls/")
        server = TlsFiles(*pki.coordinator, pki.ca)
        client = TlsFiles(*pki.worker(), pki.ca)
        ways = {
            "insecure": (free_endpoint(), SessionOptions(None), SessionOptions(None), 0.0),
            "auth": (free_endpoint(), SessionOptions(secret), SessionOptions(secret), 0.0),
            "tls": (tls_endpoint, SessionOptions(secret, server), SessionOptions(secret, client), 0.0),
            "auth_verify": (
                free_endpoint(),
                SessionOptions(secret),
                SessionOptions(secret),
                DEFAULT_VERIFY_FRACTION,
            ),
        }
        chosen = [name for name in WAYS if name in args.ways]
        for name in chosen:
            rate, workers = measure(table, *ways[name], args)
            figures[f"jobs_per_s_{name}"] = round(rate)
    if "jobs_per_s_auth" in figures:
        figures["jobs_per_s"] = figures["jobs_per_s_auth"]
    print(
        json.dumps(
            {
                "benchmark": "coordinator_capacity",
                "ways": chosen,
                **figures,
                "standin_workers": workers,
                "want": args.want,
                "seconds_each": args.seconds,
            }
        )
    )


if __name__ == "__main__":
    main()
