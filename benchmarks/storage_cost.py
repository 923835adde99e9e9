"""What the database's durability costs: the WAL checkpoint per commit, and checks on open.

Prints one JSON line.

- ``commit``: an iteration of the chosen preset as the coordinator commits it (every
  active pair's parameters and optimizer state, their scores, a snapshot every
  ``snapshot_interval`` iterations), committed ``--commits`` times with and without the
  checkpoint that folds the WAL into the main file after each commit; the checkpoint's
  median cost, also as a share of ``--iteration-s`` (an iteration's wall time at that
  preset; default: README's 2-core measurement of the default preset).
- ``open``: a database grown to ``--size-gib`` of snapshots, then the checks a reader's
  open makes (file length and ``PRAGMA quick_check``), the checksum of every blob that a
  coordinator's open adds, and ``poet backup`` of it, each timed once.

    python -m benchmarks.storage_cost [--preset default] [--commits 40] [--size-gib 1.0] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks import smoke
from coordinator.algorithm.es import PARAMETER_COUNT
from coordinator.algorithm.poet import initial_state
from coordinator.algorithm.state import IterationRecord, Score
from coordinator.config import build_config
from coordinator.storage import RunStore
from coordinator.storage.backup import backup
from coordinator.storage.integrity import checksum, quick_check, verify_checksums

DEFAULT_ITERATION_S = 5.4  # README: the default preset on 2 cores, 554 iterations in 50 minutes
KEYS = (  # the JSON line's (benchmarks.smoke); the last six only with --size-gib above 0
    "benchmark",
    "preset",
    "commit_s",
    "commit_with_checkpoint_s",
    "checkpoint_s",
    "checkpoint_share_of_iteration",
    "iteration_s",
    "db_gib",
    "blobs",
    "quick_check_s",
    "verify_checksums_s",
    "backup_s",
)
SMOKE = {"commits": 2, "size_gib": 0.0002}


def _record(state, iteration: int, snapshot: bool) -> IterationRecord:
    for pair in state.pairs:
        pair.theta = pair.theta + 1e-3  # an ES step changes every active pair
    state.iteration = iteration + 1
    scores = [Score(iteration, p.env_id, 1.0, 2000, False) for p in state.pairs]
    snapshots = list(state.pairs) if snapshot else []
    return IterationRecord(iteration, state, list(state.pairs), scores=scores, snapshots=snapshots)


def commit_cost(preset: str, commits: int, directory: Path) -> dict[str, float]:
    """Median seconds per commit with and without the checkpoint."""
    config = build_config(preset, {}, {})
    medians = {}
    for checkpointed in (False, True):
        store = RunStore.create(directory / f"commit-{checkpointed}.sqlite", config)
        if not checkpointed:
            store._checkpoint = lambda mode: None  # what the store did before: SQLite's own every 1000 pages
        state = initial_state(config)
        state.pairs = [replace(state.pairs[0], env_id=i) for i in range(config.capacity)]  # a full house
        times = []
        for iteration in range(commits):
            record = _record(state, iteration, iteration % config.snapshot_interval == 0)
            start = time.perf_counter()
            store.commit_iteration(record)
            times.append(time.perf_counter() - start)
        store.close()
        medians[checkpointed] = statistics.median(times)
    return {"commit_s": medians[False], "commit_with_checkpoint_s": medians[True]}


def open_cost(size_gib: float, directory: Path) -> dict[str, float]:
    """Seconds for the open checks and a backup of a database of ``size_gib``."""
    path = directory / "big.sqlite"
    config = build_config("default", {}, {})
    store = RunStore.create(path, config)
    theta = np.random.default_rng(0).normal(size=PARAMETER_COUNT).astype("<f8").tobytes()
    rows_needed = int(size_gib * 2**30 / len(theta))
    batch = 500
    for start in range(0, rows_needed, batch):
        rows = [
            {"env_id": i % 20, "iteration": i, "theta": theta, "theta_crc": checksum(theta)}
            for i in range(start, min(start + batch, rows_needed))
        ]
        with store.db.atomic():
            store.db["snapshots"].insert_all(rows, pk=("env_id", "iteration"))
    store.close()
    size = path.stat().st_size
    reader = RunStore.open(path, readonly=True)
    timings = {}
    start = time.perf_counter()
    quick_check(reader.db.conn, path)
    timings["quick_check_s"] = time.perf_counter() - start
    start = time.perf_counter()
    blobs = verify_checksums(reader.db.conn, path)
    timings["verify_checksums_s"] = time.perf_counter() - start
    reader.close()
    start = time.perf_counter()
    backup(path, directory / "copy.sqlite")
    timings["backup_s"] = time.perf_counter() - start
    return {"db_gib": size / 2**30, "blobs": blobs, **timings}


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--commits", type=int, default=40)
    p.add_argument("--iteration-s", type=float, default=DEFAULT_ITERATION_S)
    p.add_argument("--size-gib", type=float, default=1.0)
    args = smoke.parse_args(p, SMOKE, argv)
    with tempfile.TemporaryDirectory(dir=".") as directory:  # on the disk a run would use, not tmpfs
        commit = commit_cost(args.preset, args.commits, Path(directory))
        checkpoint = commit["commit_with_checkpoint_s"] - commit["commit_s"]
        result = {
            "benchmark": "storage_cost",
            "preset": args.preset,
            **{k: round(v, 5) for k, v in commit.items()},
            "checkpoint_s": round(checkpoint, 5),
            "checkpoint_share_of_iteration": round(checkpoint / args.iteration_s, 5),
            "iteration_s": args.iteration_s,
        }
        if args.size_gib > 0:
            result.update({k: round(v, 3) for k, v in open_cost(args.size_gib, Path(directory)).items()})
    print(json.dumps(result))


if __name__ == "__main__":
    main()
