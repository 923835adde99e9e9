"""The coordinator at the paper's scale: its CPU time, commits and database growth per iteration.

Prints one JSON line.  The paper preset's POET loop runs for real (service, commits to a
SQLite file; verification off unless ``--verify-fraction``, so that each iteration's
commit is its own) with 20 active pairs from the first iteration
(capacity 20, population 512, 512 children per reproduction) on instant stand-in
workers in other processes (``benchmarks.standin_worker``), so everything the
coordinator process spends is the coordinator's.  Per iteration it reports, by kind
(``plain``: ES steps only; ``transfer``: also a transfer round and the parameter
snapshots; ``reproduction``: also MUTATE_ENVS), the main thread's CPU time in each phase
(planning the jobs, ES updates and proposals, novelty, commit, the rest of the loop),
the CPU time of the process's other threads (the dispatcher handing out jobs and taking
results, Zenoh's threads), how long the main thread waited for rollouts, and the
database's growth.  The schedule is shortened (transfers every ``--transfer-interval``
iterations, reproduction every 2x that, snapshots with the transfers as in the paper's
25/25); the projection weights each kind by the paper's schedule: 25,200 iterations,
transfers every 25, reproduction every 200.

The rollout side comes from a real measurement in the same run: environment steps per
second of one core stepping 64 walkers in lockstep on a paper-like course, and so the
core-seconds of a 2,000-step episode (the longest: a walker that never falls).  From it,
the iteration's rollout time at 256 worker cores (``--cores``), and the coordinator's
share of it: its serial part (the main thread's work between rollout rounds, when
workers wait) and all of its CPU (the dispatcher's work overlaps the rollouts).

    python -m benchmarks.paper_scale [--plain 8] [--transfer-interval 5] [--standins 2] [--sessions 2]
        [--cores 16 64 256 1024]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

import coordinator.algorithm.environments as environments
import coordinator.algorithm.poet as poet_module
from benchmarks.loopback import free_endpoint
from benchmarks.standin_worker import run_sessions
from coordinator.algorithm.es import fresh_state
from coordinator.algorithm.job_plan import JobPlan
from coordinator.algorithm.poet import SEED_RANGE, Poet
from coordinator.config import build_config
from coordinator.service import RolloutService
from coordinator.storage import Pair, RunState, RunStore
from protocol.controller import initial_parameters
from protocol.credentials import new_secret
from protocol.encoding import FLAT, EnvEncoding
from protocol.noise_table import NoiseTable
from protocol.stable_random import StableRandom
from protocol.transport import SessionOptions
from worker.rollouts.rollout import LOCKSTEP_WIDTH, rollout_batch

PAIRS = 20
PAPER_ITERATIONS = 25_200
PAPER_TRANSFER_INTERVAL = 25
PAPER_MUTATE_INTERVAL = 200
EPISODE_STEPS = 2000
# Thresholds the stand-ins' rewards reach, so that every pair is a parent and children pass.
SETTINGS = {"repro_threshold": -1000.0, "mc_lower": 60.0, "mc_upper": 110.0, "noise_size": 2**22}
PAPER_LIKE = EnvEncoding.from_dict({"roughness": 2.0, "stump_height": [0.4, 1.0], "gap_width": [0.8, 2.0]})
PHASES = ("planning", "es_updates", "novelty", "commit", "waiting_for_rollouts")


class PhaseClock:
    """Main-thread CPU and wall seconds spent in named phases, for the iteration in progress."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = defaultdict(float)
        self.wall: dict[str, float] = defaultdict(float)
        self._depth = 0

    def timed(self, phase: str, function: Callable) -> Callable:
        def wrapper(*args, **kwargs):
            if self._depth:  # a phase inside another (planning inside a proposal) counts once
                return function(*args, **kwargs)
            self._depth += 1
            cpu, wall = time.thread_time(), time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.cpu[phase] += time.thread_time() - cpu
                self.wall[phase] += time.perf_counter() - wall
                self._depth -= 1

        return wrapper

    def reset(self) -> None:
        self.cpu.clear()
        self.wall.clear()


@contextmanager
def instrumented(clock: PhaseClock, store: RunStore):
    """Time the loop's phases by wrapping the functions it calls (restored afterwards)."""
    patches = [
        (poet_module, "es_update", "es_updates"),
        (poet_module, "propose_plain", "es_updates"),
        (poet_module, "draw_offsets", "planning"),
        (environments, "novelties", "novelty"),
        (JobPlan, "mirrored", "planning"),
        (JobPlan, "evaluate", "planning"),
        (JobPlan, "run", "waiting_for_rollouts"),
        (store, "commit_iteration", "commit"),
    ]
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in patches]
    defaults = Poet._evaluate_candidates.__defaults__  # main-loop proposals: the bound default
    try:
        for owner, name, phase in patches:
            setattr(owner, name, clock.timed(phase, getattr(owner, name)))
        Poet._evaluate_candidates.__defaults__ = (clock.timed("es_updates", defaults[0]),)
        yield
    finally:
        for owner, name, original in originals:
            setattr(owner, name, original)
        Poet._evaluate_candidates.__defaults__ = defaults


def twenty_pairs(config, iteration: int) -> RunState:
    """20 active pairs (mutants of the flat course, fresh agents), as a run holds them at capacity."""
    rng = StableRandom(config.seed)
    allowed = environments.parse_obstacles(config.obstacles)
    encoding, pairs = FLAT, []
    for env_id in range(PAIRS):
        theta = initial_parameters(rng.integers(0, SEED_RANGE))
        pair = Pair(
            env_id, encoding, rng.integers(0, SEED_RANGE), None, 0, theta, fresh_state(config.es_config())
        )
        pairs.append(replace(pair, parent_id=env_id - 1 if env_id else None))
        encoding = environments.mutate(encoding, rng, allowed, config.mutated_types)
    return RunState(iteration, rng.get_state(), PAIRS, pairs)


def kind_of(t: int, transfer_interval: int, mutate_interval: int) -> str:
    if t % mutate_interval == 0:
        return "reproduction"
    return "transfer" if t % transfer_interval == 0 else "plain"


class Meter:
    """The loop's ``on_iteration`` callback: what each iteration cost, added up by kind of iteration.

    With verification off every iteration is committed inside its own ``iterate``, so
    its commit and its growth of the file are its own.  The first iteration (workers
    connecting, first contact with every parameter vector) is left out.
    """

    def __init__(self, clock: PhaseClock, db: Path, transfer_interval: int, mutate_interval: int) -> None:
        self.clock, self.db = clock, db
        self.intervals = (transfer_interval, mutate_interval)
        self.totals: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.first = True
        self.restart()

    def restart(self) -> None:
        self.clock.reset()
        self.size = self.db.stat().st_size
        self.cpu, self.main, self.wall = time.process_time(), time.thread_time(), time.perf_counter()

    def __call__(self, summary) -> None:
        if self.first:
            self.first = False
        else:
            row = self.totals[kind_of(summary.iteration, *self.intervals)]
            row["iterations"] += 1
            row["process_cpu_s"] += time.process_time() - self.cpu
            row["main_cpu_s"] += time.thread_time() - self.main
            row["wall_s"] += time.perf_counter() - self.wall
            row["db_growth_bytes"] += self.db.stat().st_size - self.size
            row["rollouts_per_iteration"] += summary.episodes
            for phase in PHASES:
                row[f"{phase}_cpu_s"] += self.clock.cpu[phase]
                row[f"{phase}_wall_s"] += self.clock.wall[phase]
        self.restart()

    def means(self) -> dict[str, dict[str, float]]:
        result = {}
        for kind, row in self.totals.items():
            n = row["iterations"]
            mean = {key: value / n for key, value in row.items() if key != "iterations"}
            mean["other_threads_cpu_s"] = mean["process_cpu_s"] - mean["main_cpu_s"]
            mean["rest_of_loop_cpu_s"] = mean["main_cpu_s"] - sum(mean[f"{phase}_cpu_s"] for phase in PHASES)
            # The main thread's time outside rollout rounds: workers wait for it.
            mean["serial_s"] = mean["wall_s"] - mean["waiting_for_rollouts_wall_s"]
            result[kind] = {"iterations": int(n), **{key: round(value, 4) for key, value in mean.items()}}
        return result


def measure_loop(args, directory: Path) -> dict:
    """Per kind of iteration: mean seconds per phase, other threads' CPU, commit and growth."""
    mutate = 2 * args.transfer_interval
    schedule = {"transfer_interval": args.transfer_interval, "mutate_interval": mutate}
    config = build_config("paper", {}, {**SETTINGS, **schedule, "snapshot_interval": args.transfer_interval})
    options = SessionOptions(new_secret())
    table = NoiseTable.open(config.noise_seed, config.noise_size, directory)
    db = directory / "paper.sqlite"
    store = RunStore.create(db, config)
    namespace = f"poet/paper-scale-{os.getpid()}"
    context = multiprocessing.get_context("spawn")
    clock = PhaseClock()
    meter = Meter(clock, db, args.transfer_interval, mutate)
    service = RolloutService(
        free_endpoint(), table, options, namespace, verify_fraction=args.verify_fraction, max_workers=4096
    )
    with service:
        stop = context.Event()
        procs = [
            context.Process(
                target=run_sessions, args=(service.listen, namespace, options, args.sessions, 64, stop)
            )
            for _ in range(args.standins)
        ]
        for proc in procs:
            proc.start()
        try:
            poet = Poet(config, store, service, table, meter)
            start = 1  # iteration 0 would be every kind at once
            poet.state = twenty_pairs(config, start)
            poet.rng.set_state(poet.state.rng_state)
            iterations = args.plain + args.plain // 4 + 3
            with instrumented(clock, store):
                meter.restart()
                poet.run(start + iterations)
            counters = service.counters
        finally:
            stop.set()
            for proc in procs:
                proc.join(timeout=20)
                if proc.is_alive():
                    proc.kill()
            store.close()
    return {
        **meter.means(),
        "jobs_per_iteration": round(counters["jobs_submitted"] / iterations),
        "check_share": round(counters["check_rollouts_submitted"] / counters["rollouts_submitted"], 4),
    }


def rollout_core_seconds(seconds: float) -> dict[str, float]:
    """One core, 64 walkers in lockstep on a paper-like course: steps/s and a 2,000-step episode's cost."""
    steps, spent, batch = 0, 0.0, 0
    while spent < seconds:
        params = np.stack([initial_parameters(batch * LOCKSTEP_WIDTH + k) for k in range(LOCKSTEP_WIDTH)])
        start = time.perf_counter()
        results = rollout_batch(params, [(PAPER_LIKE, batch)], EPISODE_STEPS)
        spent += time.perf_counter() - start
        steps += sum(result.steps for result in results)
        batch += 1
    rate = steps / spent
    return {"steps_per_s": round(rate), "episode_core_s": round(EPISODE_STEPS / rate, 4)}


def paper_weights() -> dict[str, int]:
    """How many iterations of each kind a paper run has."""
    transfers = PAPER_ITERATIONS // PAPER_TRANSFER_INTERVAL
    reproductions = PAPER_ITERATIONS // PAPER_MUTATE_INTERVAL
    return {
        "plain": PAPER_ITERATIONS - transfers,
        "transfer": transfers - reproductions,
        "reproduction": reproductions,
    }


def projection(loop: dict, rollout: dict, cores: list[int]) -> dict:
    """The paper's run from the measured figures: rollout time, overhead, database, wall time."""
    weights = paper_weights()
    mean = {
        key: sum(weights[kind] * loop[kind][key] for kind in weights) / PAPER_ITERATIONS
        for key in ("process_cpu_s", "serial_s", "db_growth_bytes", "commit_wall_s")
    }
    rollouts = {kind: loop[kind]["rollouts_per_iteration"] for kind in weights}
    checked = 1 + loop["check_share"]  # verification's checks are rollouts too
    mean_rollouts = checked * sum(weights[kind] * rollouts[kind] for kind in weights) / PAPER_ITERATIONS
    by_cores = {}
    for count in cores:
        rollout_s = mean_rollouts * rollout["episode_core_s"] / count
        iteration_s = rollout_s + mean["serial_s"]
        by_cores[str(count)] = {
            "rollout_s_per_iteration": round(rollout_s, 2),
            "iteration_s": round(iteration_s, 2),
            "serial_overhead": round(mean["serial_s"] / rollout_s, 4),
            "coordinator_cpu_share": round(mean["process_cpu_s"] / rollout_s, 4),
            "hours_to_1000": round(1000 * iteration_s / 3600, 2),
            "days_to_25200": round(PAPER_ITERATIONS * iteration_s / 86400, 2),
        }
    return {
        "weights": weights,
        "mean_rollouts_per_iteration": round(mean_rollouts),
        "mean_coordinator_cpu_s": round(mean["process_cpu_s"], 4),
        "mean_serial_s": round(mean["serial_s"], 4),
        "mean_commit_s": round(mean["commit_wall_s"], 4),
        "db_bytes_per_iteration": round(mean["db_growth_bytes"]),
        "db_gib_for_25200": round(mean["db_growth_bytes"] * PAPER_ITERATIONS / 2**30, 3),
        "by_cores": by_cores,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plain", type=int, default=8, help="about this many plain iterations are measured")
    parser.add_argument(
        "--transfer-interval", type=int, default=5, help="shortened N_transfer (N_mutate: 2x)"
    )
    parser.add_argument("--standins", type=int, default=2, help="stand-in worker processes")
    parser.add_argument("--sessions", type=int, default=2, help="stand-in workers (sessions) per process")
    parser.add_argument(
        "--rollout-seconds", type=float, default=5.0, help="length of the rollout measurement"
    )
    parser.add_argument("--cores", type=int, nargs="+", default=[16, 64, 256, 1024])
    parser.add_argument(
        "--verify-fraction",
        type=float,
        default=0.0,
        help="verification (default off: each iteration's commit is then its own; its cost in rollouts is "
        "benchmarks.verification_cost's)",
    )
    args = parser.parse_args()
    rollout = rollout_core_seconds(args.rollout_seconds)
    with tempfile.TemporaryDirectory() as directory:
        loop = measure_loop(args, Path(directory))
    print(
        json.dumps(
            {
                "benchmark": "paper_scale",
                "pairs": PAIRS,
                "rollout": rollout,
                "loop": loop,
                "paper_run": projection(loop, rollout, args.cores),
            }
        )
    )


if __name__ == "__main__":
    main()
