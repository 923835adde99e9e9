"""A run under a flood: its iteration rate against the quiet run, and how soon a new worker gets in.

Prints one JSON line.  One service runs plans of eval jobs back to back on stand-in
workers in other processes that take ``--rollout-ms`` per rollout (a sleep: the
coordinator's cores stay free, as with real workers on other machines).  First quiet
for ``--seconds``, then once for each ``--rates`` value while ``--flooders`` processes,
holding the run's secret, send that many queries a second in all, of ``--kinds`` in
turn: hellos of made-up workers without a liveliness token, info queries, work queries
of workers never admitted.  ``sent_per_s`` is what they managed.  During each flood a
genuine worker (token first, as a real one) says hello, retrying as a worker does; its
time to admission is ``admit_s``.  The coordinator's resident memory is read after each
phase.  Goal (issue 26): at least 90% of the quiet rate, admission within 5 s.

    python -m benchmarks.flood [--rates 1000 10000] [--seconds 10] [--kinds hello,info,work]
        [--flooders 1] [--processes 2] [--sessions 4] [--rollout-ms 20]
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import os
import queue
import tempfile
import time

import numpy as np

from benchmarks import smoke
from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import RolloutService
from poet_zenoh.testing import (
    FLOOD_KINDS,
    STANDIN_FINGERPRINT,
    flood,
    free_endpoint,
    run_sessions,
    slow_rewards,
    time_to_admission,
)
from protocol.credentials import new_secret
from protocol.encoding import FLAT
from protocol.messages import EnvSpec
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions

KEYS = (
    "benchmark",
    "quiet_iterations_per_s",
    "floods.*.rate",
    "floods.*.sent_per_s",
    "floods.*.iterations_per_s",
    "floods.*.ratio",
    "floods.*.admit_s",
    "floods.*.coordinator_rss_mb",
    "quiet_rss_mb",
    "kinds",
    "standin_workers",
    "rollout_ms",
    "plan_jobs",
    "seconds_each",
    "refused.*",
)
SMOKE = {"rates": [300], "seconds": 1.0, "processes": 1, "sessions": 2, "rollout_ms": 2.0}
PLAN_JOBS = 64
# The service's counts of what a flood meets (``refused`` in the line: each of them, 0 if none).
REFUSALS = (
    "hello_refused_busy",
    "hello_refused_hellos_waiting",
    "hello_refused_no_token",
    "hellos_superseded",
    "work_refused_unknown_worker",
)


def rss_mb() -> float:
    with open("/proc/self/statm") as file:
        return int(file.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def iterations_per_s(service: RolloutService, seconds: float) -> float:
    """Plans of ``PLAN_JOBS`` eval jobs back to back for ``seconds`` (at least one)."""
    theta, done, start = np.zeros(2804), 0, time.perf_counter()
    while done == 0 or time.perf_counter() - start < seconds:
        plan = JobPlan(service)
        for i in range(PLAN_JOBS):
            plan.evaluate(theta, EnvSpec(FLAT, i), 10)
        plan.run()
        done += 1
    return done / (time.perf_counter() - start)


def flooded(service: RolloutService, args: argparse.Namespace, rate: int, quiet: float) -> dict:
    """One flood phase: the flooders and the genuine worker in processes of their own."""
    context = multiprocessing.get_context("spawn")
    stop, sent, admitted = context.Event(), context.Queue(), context.Queue()
    listen, namespace, options = service.listen, service.namespace, service.options
    share = rate / args.flooders
    flooders = [
        context.Process(target=flood, args=(listen, namespace, options, share, args.kinds, stop, sent))
        for _ in range(args.flooders)
    ]
    genuine = context.Process(target=time_to_admission, args=(listen, namespace, options, admitted))
    for proc in flooders:
        proc.start()
    started = time.monotonic()
    try:
        time.sleep(1.0)  # the flood is under way before the measurement starts
        genuine.start()
        measured = iterations_per_s(service, args.seconds)
        admit = _get(admitted, 1.0)
        memory = rss_mb()
    finally:
        stop.set()
        elapsed = time.monotonic() - started
        counts = [_get(sent, 15.0) for _ in flooders]
        for proc in (*flooders, genuine):
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
    return {
        "rate": rate,
        "sent_per_s": round(sum(n or 0 for n in counts) / elapsed),
        "iterations_per_s": round(measured, 3),
        "ratio": round(measured / quiet, 3),
        "admit_s": None if admit is None else round(admit, 3),
        "coordinator_rss_mb": round(memory, 1),
    }


def _get(answers, timeout: float):
    try:
        return answers.get(timeout=timeout)
    except queue.Empty:
        return None


def _kinds(text: str) -> tuple[str, ...]:
    kinds = tuple(text.split(","))
    if not kinds or not set(kinds) <= set(FLOOD_KINDS):
        raise argparse.ArgumentTypeError(f"comma-separated, of {', '.join(FLOOD_KINDS)}; got {text!r}")
    return kinds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", type=int, nargs="+", default=[1000, 10000], help="queries/s of each flood")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    parser.add_argument("--kinds", type=_kinds, default=("hello",), help=f"of {', '.join(FLOOD_KINDS)}")
    parser.add_argument("--flooders", type=int, default=1, help="flooding processes (a session each)")
    parser.add_argument("--processes", type=int, default=2, help="stand-in worker processes")
    parser.add_argument("--sessions", type=int, default=4, help="stand-in workers per process")
    parser.add_argument("--rollout-ms", type=float, default=20.0, help="stand-in compute per rollout")
    args = smoke.parse_args(parser, SMOKE, argv)
    context = multiprocessing.get_context("spawn")
    options = SessionOptions(new_secret())
    listen, namespace = free_endpoint(), f"poet/flood-{os.getpid()}"
    with tempfile.TemporaryDirectory() as cache:
        table = NoiseTable.open(seed=0, size=2**16, cache_dir=cache)
        service = RolloutService(
            listen, table, options, namespace, verify_fraction=0.0, fingerprint=STANDIN_FINGERPRINT
        )
        with service:
            stop = context.Event()
            rewards = functools.partial(slow_rewards, args.rollout_ms / 1000)
            workers = [
                context.Process(
                    target=run_sessions, args=(listen, namespace, options, args.sessions, 8, stop, rewards)
                )
                for _ in range(args.processes)
            ]
            for proc in workers:
                proc.start()
            try:
                service.wait_for_workers(args.processes * args.sessions, timeout=60)
                iterations_per_s(service, 1.0)  # warm-up
                quiet, quiet_memory = iterations_per_s(service, args.seconds), rss_mb()
                floods = [flooded(service, args, rate, quiet) for rate in args.rates]
                counters = service.counters
            finally:
                service.close()  # a stand-in's held poll ends at once
                stop.set()
                for proc in workers:
                    proc.join(timeout=15)
                    if proc.is_alive():
                        proc.kill()
    refused = {reason: counters[reason] for reason in REFUSALS}
    print(
        json.dumps(
            {
                "benchmark": "flood",
                "quiet_iterations_per_s": round(quiet, 3),
                "quiet_rss_mb": round(quiet_memory, 1),
                "floods": floods,
                "kinds": list(args.kinds),
                "standin_workers": args.processes * args.sessions,
                "rollout_ms": args.rollout_ms,
                "plan_jobs": PLAN_JOBS,
                "seconds_each": args.seconds,
                "refused": refused,
            }
        )
    )


if __name__ == "__main__":
    main()
