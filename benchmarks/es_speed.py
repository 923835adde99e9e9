"""Coordinator ES-update time, noise-table build/load time, and per-worker table memory.

Prints one JSON line:

* ``update_ms_median`` / ``update_ms_min``: one ``es_update`` at population 512 over
  2,804 parameters (ranks, gathering 256 slices from the memory-mapped table, the
  weighted sum, Adam), each repeat with fresh offsets; target under 10 ms;
* ``table_build_s``: building the default-size table into an empty cache directory
  (generation, sha256, write, then the verified load);
* ``table_load_s``: opening it again from the cache (header check, memmap, sha256 over
  the table; the page cache is warm, as on a host whose first worker just built it);
* ``second_worker_private_mib``: private memory (Private_Clean + Private_Dirty from
  ``/proc/<pid>/smaps_rollup``) of a second process that opened the table and read
  all of it while a first such process is alive, minus that of a process that only
  imported the code; target under 20 MiB.  ``second_worker_rss_mib`` is the same
  difference in RSS, which counts the shared table pages in every process that maps
  them, so it shows the table's size rather than what the process adds.

Linux only (reads ``/proc``).  The cache lives in a temporary directory, removed at exit.

    python -m benchmarks.es_speed [--repeats 50] [--table-values 33554432] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks import smoke
from coordinator.algorithm.es import ESConfig, es_update, fresh_state
from protocol.controller import initial_parameters
from protocol.noise_table import DEFAULT_SIZE, NoiseTable, draw_offsets
from protocol.stable_random import StableRandom

SEED = 2019
_MIB = 1024 * 1024
KEYS = (  # the JSON line's (benchmarks.smoke)
    "benchmark",
    "population",
    "parameters",
    "update_ms_median",
    "update_ms_min",
    "table_values",
    "table_mib",
    "table_build_s",
    "table_load_s",
    "second_worker_private_mib",
    "second_worker_rss_mib",
    "baseline_private_mib",
)
SMOKE = {"repeats": 1, "table_values": 2**16}

_CHILD = """
import sys
from protocol.noise_table import NoiseTable
if sys.argv[1] == "load":
    table = NoiseTable.open(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    table.values.sum(dtype="float64")
print("ready", flush=True)
sys.stdin.readline()
"""


def time_table(cache_dir: Path, size: int = DEFAULT_SIZE) -> tuple[NoiseTable, float, float]:
    """Build the table into the empty ``cache_dir``, then load it; (table, build s, load s)."""
    start = time.perf_counter()
    NoiseTable.open(SEED, size, cache_dir)
    built = time.perf_counter()
    table = NoiseTable.open(SEED, size, cache_dir)
    return table, built - start, time.perf_counter() - built


def time_updates(table: NoiseTable, repeats: int) -> list[float]:
    """Seconds per ``es_update`` at the default population, fresh offsets each time."""
    config = ESConfig()
    theta, state = initial_parameters(0), fresh_state(config)
    offsets_rng, returns_rng = StableRandom(1), np.random.default_rng(1)
    times = []
    for _ in range(repeats):
        offsets = draw_offsets(offsets_rng, config.pairs, table.size)
        returns = returns_rng.standard_normal((config.pairs, 2))
        start = time.perf_counter()
        es_update(theta, state, offsets, returns, table, config)
        times.append(time.perf_counter() - start)
    return times


def _start(mode: str, cache_dir: Path, size: int) -> subprocess.Popen[str]:
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, mode, str(SEED), str(size), str(cache_dir)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    if child.stdout.readline().strip() != "ready":
        child.kill()
        raise RuntimeError(f"benchmark child ({mode}) failed to start")
    return child


def _memory_mib(pid: int) -> dict[str, float]:
    """Rss and private (clean + dirty) memory of a process, from smaps_rollup."""
    fields = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        name, value, *_ = line.split()
        fields[name.rstrip(":")] = int(value) * 1024 / _MIB
    return {"rss": fields["Rss"], "private": fields["Private_Clean"] + fields["Private_Dirty"]}


def measure_sharing(cache_dir: Path, size: int = DEFAULT_SIZE) -> dict[str, float]:
    """Memory a second table-holding worker adds beyond a process that only imported the code."""
    children = []
    try:
        for mode in ("load", "load", "baseline"):
            children.append(_start(mode, cache_dir, size))
        _, second, baseline = (_memory_mib(child.pid) for child in children)
    finally:
        for child in children:
            child.communicate(input="\n", timeout=60)
    return {
        "second_worker_private_mib": round(second["private"] - baseline["private"], 2),
        "second_worker_rss_mib": round(second["rss"] - baseline["rss"], 2),
        "baseline_private_mib": round(baseline["private"], 2),
    }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50, help="timed updates (default 50)")
    parser.add_argument("--table-values", type=int, default=DEFAULT_SIZE, help="the noise table's size")
    args = smoke.parse_args(parser, SMOKE, argv)
    size = args.table_values
    with tempfile.TemporaryDirectory(prefix="poet-es-speed-") as directory:
        cache_dir = Path(directory)
        table, build_s, load_s = time_table(cache_dir, size)
        times = time_updates(table, args.repeats)
        sharing = measure_sharing(cache_dir, size)
        del table
    result = {
        "benchmark": "es_speed",
        "population": ESConfig().population,
        "parameters": len(initial_parameters(0)),
        "update_ms_median": round(statistics.median(times) * 1e3, 3),
        "update_ms_min": round(min(times) * 1e3, 3),
        "table_values": size,
        "table_mib": size * 4 / _MIB,
        "table_build_s": round(build_s, 3),
        "table_load_s": round(load_s, 3),
        **sharing,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
