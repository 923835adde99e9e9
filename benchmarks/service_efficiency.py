"""Efficiency of the distributed service: 2 workers against 2x one process alone.

Prints one JSON line.  The same mirrored jobs (Hardcore-like course, fresh controllers,
4 pairs per job) run (a) in this process through ``worker.rollouts.jobs.run_jobs`` with no
network, and (b) through a coordinator (``RolloutService``) with one ``poet-worker``
program of 2 processes, connected in each of these ways, one after the other:

- ``local``: the coordinator's own local workers (unix socket, trusted: no checks);
- ``auth``: remote workers over loopback TCP with the run's secret, verification off;
- ``tls``: the same over mutual TLS;
- ``auth_verify``: remote workers with the secret and verification at its default
  fraction (the checks' rollouts are extra work, so this shows their cost).

``efficiency`` = service episodes/s divided by 2x the single-process episodes/s; the
target is >= 0.95 with local workers.  The single-process figure is measured right
before and right after the service runs and averaged, because this machine's speed
drifts; each service run is timed after its workers have connected and loaded the
noise table.  ``efficiency_vs_parallel`` divides by what 2 processes deliver side by
side (each running half the jobs alone, their rates added) instead: the bound when the
machine's two cores do not run two processes at full speed each.  ``--rounds N`` repeats
the whole measurement (bound, side by side, service, bound) N times and reports the
medians of each round's ratios, and the local ratios of every round: on a shared machine
one round can fall into a slow spell of its host.  ``checks_*``: the checks verification
ran beside each way's jobs (only ``auth_verify`` has remote workers and verification on).

    python -m benchmarks.service_efficiency [--jobs 96] [--max-steps 400] [--rounds 1]
        [--ways local auth tls auth_verify] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from benchmarks import smoke
from benchmarks.env_speed import HARDCORE_LIKE
from coordinator.algorithm.job_plan import JobPlan
from coordinator.service import DEFAULT_VERIFY_FRACTION, RolloutService
from coordinator.service.local_workers import LocalWorkers
from poet_zenoh.testing import free_endpoint, make_certificates
from protocol.controller import initial_parameters
from protocol.credentials import SECRET_ENV_VAR, new_secret
from protocol.messages import EnvSpec, Job, params_hash
from protocol.noise_table import NoiseTable, draw_offsets
from protocol.stable_random import StableRandom
from protocol.transport import SessionOptions, TlsFiles
from worker.rollouts.jobs import ParamsCache, run_jobs
from worker.rollouts.rollout import rollout_fingerprint

PAIRS_PER_JOB = 4
WORKERS = 2
WAYS = ("local", "auth", "tls", "auth_verify")
# The JSON line's (benchmarks.smoke): ``{ways}`` stands for each of the ways measured (``ways``);
# the last three only with local workers among them (as by default and in --smoke).
KEYS = (
    "benchmark",
    "ways",
    "jobs",
    "episodes",
    "max_steps",
    "rounds",
    "single_process_episodes_per_s",
    "single_process_before_after",
    "parallel_episodes_per_s",
    "workers",
    "service_episodes_per_s_{ways}",
    "efficiency_{ways}",
    "efficiency_vs_parallel_{ways}",
    "checks_{ways}",
    "efficiency",
    "efficiency_local_rounds",
    "efficiency_vs_parallel_local_rounds",
)
# The local workers and a poet-worker program over TLS: between them every line of the ways'
# code (auth and auth_verify differ from tls only in their settings); each way costs seconds.
SMOKE = {"jobs": 2, "max_steps": 10, "ways": ["local", "tls"]}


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


def _half(args: tuple) -> float:
    theta, offsets, cache_dir, size, max_steps = args
    return single_process(theta, offsets, NoiseTable.open(seed=0, size=size, cache_dir=cache_dir), max_steps)


def parallel_capacity(
    theta: np.ndarray, offsets: np.ndarray, table: NoiseTable, cache_dir: str, max_steps: int
):
    """Episodes/s that 2 processes deliver side by side, each running half the jobs alone (no
    service): the sum of their rates, what this machine's cores give 2 busy processes now."""
    halves = [offsets[: len(offsets) // 2], offsets[len(offsets) // 2 :]]
    with multiprocessing.get_context("spawn").Pool(WORKERS) as pool:
        rates = pool.map(_half, [(theta, half, cache_dir, table.size, max_steps) for half in halves])
    return sum(rates)


@contextmanager
def _remote_workers(service: RolloutService, cache_dir: Path, worker: SessionOptions):
    """One ``poet-worker`` program of 2 processes, connecting as a remote machine's would."""
    command = [sys.executable, "-m", "worker", "--connect", service.listen, "--processes", str(WORKERS)]
    command += ["--namespace", service.namespace, "--cache-dir", str(cache_dir)]
    tls = worker.tls
    if tls:
        command += ["--tls-ca", tls.ca, "--tls-cert", tls.certificate, "--tls-key", tls.key]
    proc = subprocess.Popen(
        command, env={**os.environ, SECRET_ENV_VAR: worker.secret}, stderr=subprocess.DEVNULL
    )
    try:
        yield
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _workers(way: str, service: RolloutService, cache_dir: Path, worker: SessionOptions):
    if way == "local":
        args = ["--cache-dir", str(cache_dir)]
        return LocalWorkers(
            service.local_endpoint, service.namespace, WORKERS, worker.secret, service.local_key, args
        )
    return _remote_workers(service, cache_dir, worker)


def through_service(
    theta: np.ndarray, offsets: np.ndarray, table: NoiseTable, max_steps: int, cache_dir: Path, way: tuple
) -> tuple[float, int]:
    """Episodes/s of the same jobs through a coordinator and 2 worker processes connected one way,
    and how many checks verification ran beside them."""
    name, listen, coordinator, worker, verify = way
    namespace = f"poet/bench-{os.getpid()}"
    reference = None if name == "local" else rollout_fingerprint()  # local workers settle it themselves
    with RolloutService(
        listen, table, coordinator, namespace, verify_fraction=verify, fingerprint=reference
    ) as service:
        with _workers(name, service, cache_dir, worker):
            service.wait_for_workers(WORKERS, timeout=60)
            warmup = _plan(service, theta, offsets[: WORKERS * PAIRS_PER_JOB], 20)
            warmup.run()  # both workers connected, table loaded
            plan = _plan(service, theta, offsets, max_steps)
            start = time.perf_counter()
            plan.run()
            seconds = time.perf_counter() - start
            return plan.episodes / seconds, service.scheduler.counters["checks_submitted"]


def _ways(directory: Path) -> list[tuple]:
    secret = new_secret()
    pki = make_certificates(directory / "tls")
    tls_listen = free_endpoint().replace("tcp/", "tls/")
    server, client = TlsFiles(*pki.coordinator, pki.ca), TlsFiles(*pki.worker(), pki.ca)
    plain = SessionOptions(secret)
    return [
        ("local", free_endpoint(), plain, plain, DEFAULT_VERIFY_FRACTION),
        ("auth", free_endpoint(), plain, plain, 0.0),
        ("tls", tls_listen, SessionOptions(secret, server), SessionOptions(secret, client), 0.0),
        ("auth_verify", free_endpoint(), plain, plain, DEFAULT_VERIFY_FRACTION),
    ]


def one_round(args: argparse.Namespace, table: NoiseTable, cache_dir: str) -> dict[str, float]:
    """One round: the single-process bound, 2 side by side, each way through the service, the bound again."""
    theta = initial_parameters(0)
    offsets = draw_offsets(StableRandom(1), args.jobs * PAIRS_PER_JOB, table.size)
    before = single_process(theta, offsets, table, args.max_steps)
    figures = {"parallel": parallel_capacity(theta, offsets, table, cache_dir, args.max_steps)}
    for way in [way for way in _ways(Path(cache_dir)) if way[0] in args.ways]:
        figures[way[0]], figures[f"checks_{way[0]}"] = through_service(
            theta, offsets, table, args.max_steps, Path(cache_dir), way
        )
    after = single_process(theta, offsets, table, args.max_steps)
    figures.update(before=before, after=after, alone=(before + after) / 2)
    return figures


def _median(rounds: list[dict[str, float]], key: str) -> float:
    return float(np.median([figures[key] for figures in rounds]))


def summary(args: argparse.Namespace, rounds: list[dict[str, float]]) -> dict:
    """Medians over the rounds, and each round's local ratios: the machine's speed drifts between
    rounds, so each round's service rate is divided by the bounds measured in that round."""
    ways = [way for way in WAYS if way in args.ways]
    out = {
        "benchmark": "service_efficiency",
        "ways": ways,
        "jobs": args.jobs,
        "episodes": args.jobs * PAIRS_PER_JOB * 2,
        "max_steps": args.max_steps,
        "rounds": len(rounds),
        "single_process_episodes_per_s": round(_median(rounds, "alone"), 1),
        "single_process_before_after": [[round(r["before"], 1), round(r["after"], 1)] for r in rounds],
        "parallel_episodes_per_s": round(_median(rounds, "parallel"), 1),
        "workers": WORKERS,
    }
    for way in ways:
        efficiency = [r[way] / (WORKERS * r["alone"]) for r in rounds]
        vs_parallel = [r[way] / r["parallel"] for r in rounds]
        out[f"service_episodes_per_s_{way}"] = round(_median(rounds, way), 1)
        out[f"efficiency_{way}"] = round(float(np.median(efficiency)), 3)
        out[f"efficiency_vs_parallel_{way}"] = round(float(np.median(vs_parallel)), 3)
        out[f"checks_{way}"] = int(_median(rounds, f"checks_{way}"))
        if way == "local":
            out["efficiency"] = out["efficiency_local"]
            out["efficiency_local_rounds"] = [round(e, 3) for e in efficiency]
            out["efficiency_vs_parallel_local_rounds"] = [round(e, 3) for e in vs_parallel]
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=96, help="mirrored jobs of 4 pairs each")
    parser.add_argument("--max-steps", type=int, default=400, help="episode step limit")
    parser.add_argument("--ways", nargs="+", default=list(WAYS), choices=WAYS, help="ways of connecting")
    parser.add_argument("--rounds", type=int, default=1, help="rounds of bound, service, bound (medians)")
    args = smoke.parse_args(parser, SMOKE, argv)
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    with tempfile.TemporaryDirectory() as cache_dir:
        table = NoiseTable.open(seed=0, size=2**22, cache_dir=cache_dir)
        rounds = [one_round(args, table, cache_dir) for _ in range(args.rounds)]
    print(json.dumps(summary(args, rounds)))


if __name__ == "__main__":
    main()
