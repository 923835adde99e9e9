"""The coordinator at the paper's scale: its CPU time, commits and database growth per iteration.

Prints one JSON line.  The paper preset's POET loop runs for real (service, commits to a
SQLite file; verification off unless ``--verify-fraction``, so that each iteration's
commit is its own) with 20 active pairs (``--pairs``) from the first iteration
(capacity 20, population 512, 512 children per reproduction) on instant stand-in
workers in other processes (``poet_zenoh.testing``), so everything the
coordinator process spends is the coordinator's.  Per iteration it reports, by kind
(``plain``: ES steps only; ``transfer``: also a transfer round and the parameter
snapshots; ``reproduction``: also MUTATE_ENVS), the main thread's CPU time in each phase
(planning the jobs, ES updates and proposals, novelty, commit, the rest of the loop),
the CPU time of the process's other threads (the dispatcher handing out jobs and taking
results, Zenoh's threads), how long the main thread waited for rollouts, and the
database's growth (``loop``); and the service's jobs per iteration and the share of its
rollouts that were verification's checks (``service``).  The phases are timed through the loop's own hooks
(``coordinator.algorithm.phases.PhaseTimes``, passed to ``Poet`` as ``phases``), each
second in one phase only.  The schedule is shortened (transfers every ``--transfer-interval``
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
        [--cores 16 64 256 1024] [--pairs 20] [--lockstep 64] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

import coordinator.algorithm.environments as environments
from benchmarks import smoke
from coordinator.algorithm.es import fresh_state
from coordinator.algorithm.phases import PHASES, PhaseTimes
from coordinator.algorithm.poet import SEED_RANGE, Poet
from coordinator.algorithm.state import Pair, RunState
from coordinator.config import build_config
from coordinator.service import RolloutService
from coordinator.storage import RunStore
from poet_zenoh.testing import STANDIN_FINGERPRINT, free_endpoint, run_sessions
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
# The JSON line's keys (benchmarks.smoke): ``loop.*`` is each kind of iteration's mean,
# ``paper_run.by_cores.*`` each ``--cores`` count's projection.
KEYS = (
    "benchmark",
    "pairs",
    "rollout.steps_per_s",
    "rollout.episode_core_s",
    "rollout.lockstep_k",
    "loop.plain",
    "loop.transfer",
    "loop.reproduction",
    "loop.*.iterations",
    "loop.*.rollouts_per_iteration",
    "loop.*.process_cpu_s",
    "loop.*.main_cpu_s",
    "loop.*.other_threads_cpu_s",
    "loop.*.rest_of_loop_cpu_s",
    "loop.*.wall_s",
    "loop.*.serial_s",
    "loop.*.db_growth_bytes",
    "loop.*.planning_cpu_s",
    "loop.*.planning_wall_s",
    "loop.*.es_updates_cpu_s",
    "loop.*.es_updates_wall_s",
    "loop.*.novelty_cpu_s",
    "loop.*.novelty_wall_s",
    "loop.*.commit_cpu_s",
    "loop.*.commit_wall_s",
    "loop.*.waiting_for_rollouts_cpu_s",
    "loop.*.waiting_for_rollouts_wall_s",
    "service.jobs_per_iteration",
    "service.check_share",
    "paper_run.weights.plain",
    "paper_run.weights.transfer",
    "paper_run.weights.reproduction",
    "paper_run.mean_rollouts_per_iteration",
    "paper_run.mean_coordinator_cpu_s",
    "paper_run.mean_serial_s",
    "paper_run.mean_commit_s",
    "paper_run.db_bytes_per_iteration",
    "paper_run.db_gib_for_25200",
    "paper_run.by_cores.*.rollout_s_per_iteration",
    "paper_run.by_cores.*.iteration_s",
    "paper_run.by_cores.*.serial_overhead",
    "paper_run.by_cores.*.coordinator_cpu_share",
    "paper_run.by_cores.*.hours_to_1000",
    "paper_run.by_cores.*.days_to_25200",
)
# Seconds: 3 pairs, one iteration of each kind measured (2 a transfer, 3 plain, 4 a reproduction;
# the first, 1, is never measured).
SMOKE = {
    "pairs": 3,
    "plain": 1,
    "transfer_interval": 2,
    "standins": 1,
    "sessions": 1,
    "rollout_seconds": 0.0,
    "lockstep": 1,
    "cores": [256],
}


def active_pairs(config, iteration: int, count: int = PAIRS) -> RunState:
    """``count`` active pairs (mutants of the flat course, fresh agents), as a run holds them at capacity."""
    rng = StableRandom(config.seed)
    allowed = environments.parse_obstacles(config.obstacles)
    encoding, pairs = FLAT, []
    for env_id in range(count):
        theta = initial_parameters(rng.integers(0, SEED_RANGE))
        pair = Pair(env_id, encoding, rng.integers(0, SEED_RANGE), None, 0, theta, fresh_state(config.es))
        pairs.append(replace(pair, parent_id=env_id - 1 if env_id else None))
        encoding = environments.mutate(encoding, rng, allowed, config.mutated_types)
    return RunState(iteration, rng.get_state(), count, pairs)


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

    def __init__(self, clock: PhaseTimes, db: Path, transfer_interval: int, mutate_interval: int) -> None:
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
            result[kind] = {"iterations": int(n), **{key: round(value, 6) for key, value in mean.items()}}
        return result


def measure_loop(args, directory: Path) -> tuple[dict, dict]:
    """Per kind of iteration: mean seconds per phase, other threads' CPU, commit and growth; and the
    service's jobs per iteration and the share of rollouts that were verification's checks."""
    mutate = 2 * args.transfer_interval
    schedule = {"transfer_interval": args.transfer_interval, "mutate_interval": mutate}
    config = build_config("paper", {}, {**SETTINGS, **schedule, "snapshot_interval": args.transfer_interval})
    options = SessionOptions(new_secret())
    table = NoiseTable.open(config.noise_seed, config.noise_size, directory)
    db = directory / "paper.sqlite"
    store = RunStore.create(db, config)
    namespace = f"poet/paper-scale-{os.getpid()}"
    context = multiprocessing.get_context("spawn")
    clock = PhaseTimes()
    meter = Meter(clock, db, args.transfer_interval, mutate)
    service = RolloutService(
        free_endpoint(),
        table,
        options,
        namespace,
        verify_fraction=args.verify_fraction,
        max_workers=4096,
        fingerprint=STANDIN_FINGERPRINT,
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
            poet = Poet(config, store, service, table, meter, phases=clock)
            start = 1  # iteration 0 would be every kind at once
            poet.state = active_pairs(config, start, args.pairs)
            poet.rng.set_state(poet.state.rng_state)
            iterations = args.plain + args.plain // 4 + 3
            meter.restart()
            poet.run(start + iterations)
            counters = service.counters
        finally:
            stop.set()
            service.close()  # first: a stand-in's held poll then ends now, not in POLL_HOLD_S
            for proc in procs:
                proc.join(timeout=20)
                if proc.is_alive():
                    proc.kill()
            store.close()
    return meter.means(), {
        "jobs_per_iteration": round(counters["jobs_submitted"] / iterations),
        "check_share": round(counters["check_rollouts_submitted"] / counters["rollouts_submitted"], 4),
    }


def rollout_core_seconds(seconds: float, width: int = LOCKSTEP_WIDTH) -> dict[str, float]:
    """One core, ``width`` walkers in lockstep on a paper-like course (at least one batch): steps/s
    and a 2,000-step episode's cost."""
    steps, spent, batch = 0, 0.0, 0
    while batch == 0 or spent < seconds:
        params = np.stack([initial_parameters(batch * width + k) for k in range(width)])
        start = time.perf_counter()
        results = rollout_batch(params, [(PAPER_LIKE, batch)], EPISODE_STEPS)
        spent += time.perf_counter() - start
        steps += sum(result.steps for result in results)
        batch += 1
    rate = steps / spent
    return {"steps_per_s": round(rate), "episode_core_s": round(EPISODE_STEPS / rate, 4), "lockstep_k": width}


def paper_weights() -> dict[str, int]:
    """How many iterations of each kind a paper run has."""
    transfers = PAPER_ITERATIONS // PAPER_TRANSFER_INTERVAL
    reproductions = PAPER_ITERATIONS // PAPER_MUTATE_INTERVAL
    return {
        "plain": PAPER_ITERATIONS - transfers,
        "transfer": transfers - reproductions,
        "reproduction": reproductions,
    }


def projection(loop: dict, check_share: float, rollout: dict, cores: list[int]) -> dict:
    """The paper's run from the measured figures: rollout time, overhead, database, wall time."""
    weights = paper_weights()
    mean = {
        key: sum(weights[kind] * loop[kind][key] for kind in weights) / PAPER_ITERATIONS
        for key in ("process_cpu_s", "serial_s", "db_growth_bytes", "commit_wall_s")
    }
    rollouts = {kind: loop[kind]["rollouts_per_iteration"] for kind in weights}
    checked = 1 + check_share  # verification's checks are rollouts too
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


def main(argv: Sequence[str] | None = None) -> None:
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
    parser.add_argument("--pairs", type=int, default=PAIRS, help="active pairs (the paper's capacity: 20)")
    parser.add_argument(
        "--lockstep", type=int, default=LOCKSTEP_WIDTH, help="walkers in the rollout measurement (a worker's)"
    )
    parser.add_argument(
        "--verify-fraction",
        type=float,
        default=0.0,
        help="verification (default off: each iteration's commit is then its own; its cost in rollouts is "
        "benchmarks.verification_cost's)",
    )
    args = smoke.parse_args(parser, SMOKE, argv)
    rollout = rollout_core_seconds(args.rollout_seconds, args.lockstep)
    with tempfile.TemporaryDirectory() as directory:
        loop, service = measure_loop(args, Path(directory))
    print(
        json.dumps(
            {
                "benchmark": "paper_scale",
                "pairs": args.pairs,
                "rollout": rollout,
                "loop": loop,
                "service": service,
                "paper_run": projection(loop, service["check_share"], rollout, args.cores),
            }
        )
    )


if __name__ == "__main__":
    main()
