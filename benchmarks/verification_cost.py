"""Verification's cost: the extra rollouts its checks add to a POET run with remote workers.

Prints one JSON line.  The default preset's POET loop runs for real (service, commits,
verification) on instant stand-in workers (``poet_zenoh.testing``), which are
remote, untrusted workers to the coordinator; their answers are a deterministic
function of each job, so the jobs' mix (ES steps, evaluations, reproductions and
transfers) and the commit rule's forced checks are those of a real run, only
faster.  For each worker count it reports the checks' rollouts as a share of the
run's own rollouts, at ``--verify-fraction`` (default: the coordinator's default).

    python -m benchmarks.verification_cost [--preset default] [--iterations 60] [--workers 2 8]
        [--verify-fraction F] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

from benchmarks import smoke
from coordinator.algorithm.poet import Poet
from coordinator.config import build_config
from coordinator.service import DEFAULT_VERIFY_FRACTION, RolloutService
from coordinator.storage import RunStore
from poet_zenoh.testing import STANDIN_FINGERPRINT, free_endpoint, run_standin
from protocol.credentials import new_secret
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions

# The preset with thresholds that fake rewards reach, so reproductions and transfers
# (and their jobs) happen from the start.
SETTINGS = {"repro_threshold": -1000.0, "mc_lower": 60.0, "mc_upper": 110.0, "noise_size": 2**20}
KEYS = (  # the JSON line's (benchmarks.smoke): ``*`` is each worker count's run
    "benchmark",
    "preset",
    "verify_fraction",
    "iterations",
    "runs.*.workers",
    "runs.*.jobs",
    "runs.*.checks",
    "runs.*.extra_rollouts",
    "runs.*.bans",
)
SMOKE = {"iterations": 3, "workers": [2]}


def measure(preset: str, workers: int, iterations: int, fraction: float, directory: Path) -> dict[str, float]:
    config = build_config(preset, {}, SETTINGS)
    options = SessionOptions(new_secret())
    table = NoiseTable.open(config.noise_seed, config.noise_size, directory)
    store = RunStore.create(directory / f"run-{preset}-{workers}.sqlite", config)
    namespace = f"poet/verification-cost-{os.getpid()}-{workers}"
    with RolloutService(
        free_endpoint(), table, options, namespace, verify_fraction=fraction, fingerprint=STANDIN_FINGERPRINT
    ) as service:
        stop = threading.Event()
        threads = [
            threading.Thread(target=run_standin, args=(service.listen, namespace, stop, options, 64))
            for _ in range(workers)
        ]
        for thread in threads:
            thread.start()
        try:
            Poet(config, store, service, table).run(iterations)
            counters = service.counters
        finally:
            stop.set()
            service.close()  # first: a stand-in's held poll then ends now, not in POLL_HOLD_S
            for thread in threads:
                thread.join(timeout=15)
            store.close()
    run_rollouts, check_rollouts = counters["rollouts_submitted"], counters["check_rollouts_submitted"]
    return {
        "workers": workers,
        "jobs": counters["jobs_submitted"],
        "checks": counters["checks_submitted"],
        "extra_rollouts": round(check_rollouts / run_rollouts, 4),
        "bans": len(service.registry.banned),
    }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default", help="the run's preset (default or paper)")
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--workers", type=int, nargs="+", default=[2, 8])
    parser.add_argument("--verify-fraction", type=float, default=DEFAULT_VERIFY_FRACTION)
    args = smoke.parse_args(parser, SMOKE, argv)
    with tempfile.TemporaryDirectory() as directory:
        runs = [
            measure(args.preset, count, args.iterations, args.verify_fraction, Path(directory))
            for count in args.workers
        ]
    print(
        json.dumps(
            {
                "benchmark": "verification_cost",
                "preset": args.preset,
                "verify_fraction": args.verify_fraction,
                "iterations": args.iterations,
                "runs": runs,
            }
        )
    )


if __name__ == "__main__":
    main()
