"""A POET run in this process, stepped iteration by iteration: what ``poet-coordinator`` does, as a library.

``Run.open`` makes or resumes the run's database, starts a rollout service that only this
machine's worker processes can reach (over a unix socket in a private folder, with a
secret made for the occasion: no port, no secret to choose) and the worker processes, and
hands back the loop. Each ``step`` computes one iteration and returns its records; with
only this machine's workers every iteration is committed as soon as it is computed, so a
killed process resumes exactly where its last step left off. ``close`` (or leaving the
``with`` block) stops the workers and closes the database.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from coordinator.algorithm.poet import Poet
from coordinator.algorithm.state import IterationRecord, RunState
from coordinator.config import ConfigError, PoetConfig, build_config
from coordinator.launch import keep_service_records
from coordinator.service import Ban, RolloutService
from coordinator.service.local_workers import LocalWorkers
from coordinator.storage import RunStore
from coordinator.storage.files import WriterLock
from protocol.credentials import new_secret
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions

__all__ = ["Run"]


class Run:
    """One run: its database, its rollout service and workers, and POET's loop over them."""

    def __init__(self, store: RunStore, service: RolloutService, workers: LocalWorkers, poet: Poet) -> None:
        self.store, self.service, self.workers, self.poet = store, service, workers, poet

    @classmethod
    def open(
        cls,
        db: str | Path,
        config: PoetConfig | None = None,
        workers: int | None = None,
        cache_dir: str | Path | None = None,
    ) -> Run:
        """The run at ``db``: made with ``config`` (the default preset if None) if the file does not
        exist, else resumed (``config``, if given, must be the one it was made with). ``workers``
        rollout processes on this machine (default: its core count); ``cache_dir``: the noise
        table's (default: ``$POET_CACHE_DIR`` or ``~/.cache/poet``)."""
        db = Path(db)
        count = (os.cpu_count() or 1) if workers is None else workers
        if count < 1:
            raise ConfigError(f"workers: must be at least 1, got {count}")
        store = _store(db, config)
        try:
            config = store.config
            cache = None if cache_dir is None else str(cache_dir)
            table = NoiseTable.open(config.noise_seed, config.noise_size, cache_dir=cache)
            secret = new_secret()
            service = RolloutService(
                None,
                table,
                SessionOptions(secret),
                f"poet/run-{secrets.token_hex(4)}",
                bans=tuple(Ban(**row) for row in store.bans()),
                fingerprint=store.rollout_fingerprint(),
            ).start()
        except BaseException:
            store.close()
            raise
        extra = [] if cache is None else ["--cache-dir", cache]
        local = LocalWorkers(
            service.local_endpoint, service.namespace, count, secret, service.local_key, extra
        )
        run = cls(store, service, local.start(), Poet(config, store, service, table))
        run.poet.driver.resume()
        return run

    @property
    def config(self) -> PoetConfig:
        return self.poet.config

    @property
    def state(self) -> RunState:
        """POET's state now: the next iteration, every pair (active and archived) with its agent."""
        return self.poet.state

    def step(self) -> IterationRecord:
        """Compute the next iteration and commit it; its records (scores, children, transfers)."""
        record = None
        while record is None:  # None: a ban sent the run back (never with only this machine's workers)
            record = self.poet.driver.step()
        self.poet.commits.flush()
        keep_service_records(self.store, self.service)
        return record

    def run(self, iterations: int) -> None:
        """Step until ``iterations`` iterations exist in total."""
        self.poet.iterations = iterations
        self.poet.driver.run()
        keep_service_records(self.store, self.service)

    def close(self) -> None:
        """Stop the workers and the service, and close the database (what is committed stays)."""
        self.workers.stop()
        self.service.close()
        self.store.close()

    def __enter__(self) -> Run:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _store(db: Path, config: PoetConfig | None) -> RunStore:
    """The run's database for writing: created with ``config``, or opened if it exists."""
    if not db.exists():
        return RunStore.create(db, config or build_config("default", {}, {}))
    store = RunStore.open(db, lock=WriterLock.acquire(db))
    if config is not None and config != store.config:
        differences = "; ".join(store.config.differences(config))
        store.close()
        raise ConfigError(f"{db} was made with another config: {differences}")
    return store
