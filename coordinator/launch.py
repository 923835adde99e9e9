"""What every ``poet-coordinator`` command does around its work: checks, lock, secret, service, workers.

A POET run (``coordinator.cli``) and each of the paper's control experiments
(``coordinator.experiments.cli``) is a ``Launch``: it reads its existing database (read
only and checked), then, once the arguments, the database's folder and files and the
run's lock are known to be fine, gives its config; ``start`` then opens the secret, the
noise table, settles the run's rollout fingerprint and the listening endpoint, and hands
the started service to the launch's ``run``.  Every wrong input before that is one line
and exit code 2; a failure to start the service, 1.
"""

from __future__ import annotations

import argparse
import logging
import re
import signal
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Protocol

from coordinator.config import ConfigError, PoetConfig
from coordinator.metrics import check_options as check_metrics_options
from coordinator.security import SecretSource, worker_command
from coordinator.service import MIN_LEASE_S, Ban, RolloutService
from coordinator.service.local_workers import LocalWorkers, host_fingerprint
from coordinator.service.router import router_config
from coordinator.storage import WriterLock, check_writable
from coordinator.storage.database import Database
from protocol.errors import PoetError
from protocol.keys import check_namespace
from protocol.noise_table import NoiseTable
from protocol.transport import SessionOptions, TlsFiles, check_endpoint

log = logging.getLogger("poet.coordinator")

MAX_LOCAL_WORKERS = 4096  # poet-worker's own limit
_FINGERPRINT = re.compile(r"^[0-9a-f]{32}$")  # what poet-worker --print-fingerprint prints


class Launch(Protocol):
    """One kind of coordinator command: its database, its config and its work."""

    bans: tuple[Ban, ...]  # workers its database says are banned (read by ``read``)
    fingerprint: str | None  # the rollout fingerprint its database holds (read by ``read``)

    def read(self, args: argparse.Namespace) -> None:
        """Read the existing database, if any, without writing anything."""

    def configure(self, args: argparse.Namespace) -> PoetConfig:
        """The config to run under (the lock is held); ConfigError or StoreError if refused."""

    def run(
        self,
        args: argparse.Namespace,
        config: PoetConfig,
        service: RolloutService,
        secret: SecretSource,
        lock: WriterLock,
    ) -> int:
        """Do the work with the started service; returns the exit code."""


def check_args(args: argparse.Namespace) -> None:
    check_endpoint(args.listen)
    check_namespace(args.namespace)
    if not 0 <= args.local_workers <= MAX_LOCAL_WORKERS:
        raise ConfigError(f"--local-workers: must be in [0, {MAX_LOCAL_WORKERS}], got {args.local_workers}")
    if args.iterations is not None and args.iterations < 0:
        raise ConfigError(f"--iterations: must be >= 0, got {args.iterations}")
    if not args.lease_s >= MIN_LEASE_S:
        raise ConfigError(
            f"--lease-s: must be at least {MIN_LEASE_S:g} (a worker takes about 5 s of jobs at a time, "
            f"and a result counts only within its job's lease), got {args.lease_s:g}"
        )
    if not 0 <= args.verify_fraction <= 1:
        raise ConfigError(f"--verify-fraction: must be in [0, 1], got {args.verify_fraction}")
    if not 1 <= args.max_workers <= 100_000:
        raise ConfigError(f"--max-workers: must be in [1, 100000], got {args.max_workers}")
    if args.local_workers > args.max_workers:
        raise ConfigError(
            f"--local-workers {args.local_workers} is more than --max-workers {args.max_workers}"
        )
    if args.insecure and args.secret_file:
        raise ConfigError("--insecure and --secret-file: choose one")
    if args.fingerprint is not None and not _FINGERPRINT.match(args.fingerprint):
        raise ConfigError(
            f"--fingerprint: {args.fingerprint!r} is not 32 lowercase hex digits (poet-worker "
            "--print-fingerprint prints a host's)"
        )
    check_metrics_options(args.metrics_dir, args.tensorboard)


def stop_on_sigterm() -> None:
    """SIGTERM ends the run like Ctrl-C: local workers stopped, database closed."""

    def interrupt(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one is enough: let the shutdown finish
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)


def _session_options(args: argparse.Namespace, secret: SecretSource) -> SessionOptions:
    """The router's session options, its whole configuration built once as a check (exit 2 if wrong)."""
    tls = TlsFiles(args.tls_cert, args.tls_key, args.tls_ca).check()
    options = SessionOptions(secret.secret, tls, args.zenoh_config)
    router_config([args.listen], options, args.namespace, Path("users.txt"), args.max_workers)
    return options


def given_fingerprint(args: argparse.Namespace, stored: str | None) -> str | None:
    """The fingerprint the run is told or holds (ConfigError if they differ); None: none yet."""
    if args.fingerprint is not None and stored is not None and args.fingerprint != stored:
        raise ConfigError(
            f"--fingerprint {args.fingerprint}: {args.db} adopted {stored} when it started, and a run's "
            "episodes must all be computed alike; resume it without --fingerprint"
        )
    return args.fingerprint or stored


def settle_fingerprint(args: argparse.Namespace, service: RolloutService) -> None:
    """Without one given and without local workers to settle it (a remote worker never does), the run's
    fingerprint is this machine's: computed once the service listens (a taken endpoint fails first),
    remote hellos waiting until then."""
    if service.fingerprint is None and args.local_workers == 0:
        fingerprint = host_fingerprint()
        service.settle_fingerprint(fingerprint)
        log.info(
            "rollout fingerprint %s: this machine's (no local workers); workers must show it", fingerprint
        )


def start(args: argparse.Namespace, launch: Launch) -> int:
    """Check everything, open the table and the endpoint, then run; see the module docstring."""
    lock: WriterLock | None = None
    try:
        try:
            check_args(args)
            launch.read(args)
            check_writable(args.db)
            lock = WriterLock.acquire(args.db)
            config = launch.configure(args)
            secret = SecretSource.choose(args.db, args.secret_file, args.insecure)
            options = _session_options(args, secret)
            given = given_fingerprint(args, launch.fingerprint)
        except PoetError as error:
            print(f"poet-coordinator: {error}", file=sys.stderr)
            return 2
        try:
            table = NoiseTable.open(config.noise_seed, config.noise_size, cache_dir=args.cache_dir)
            service = RolloutService(
                args.listen,
                table,
                options,
                args.namespace,
                lease_s=args.lease_s,
                verify_fraction=args.verify_fraction,
                max_workers=args.max_workers,
                bans=launch.bans,
                fingerprint=given,
            ).start()
        except (PoetError, OSError) as error:
            print(f"poet-coordinator: {error}", file=sys.stderr)
            return 1
        try:
            settle_fingerprint(args, service)
            secret.keep()
            return launch.run(args, config, service, secret, lock)
        except (PoetError, OSError) as error:
            print(f"poet-coordinator: {error}", file=sys.stderr)
            return 1
        finally:
            service.close()
    finally:
        if lock is not None:
            lock.release()


def keep_service_records(store: Database, service: RolloutService) -> None:
    """Write the bans the service made since the last call (its queue is filled by its own thread)
    and the rollout fingerprint once settled: a restarted coordinator, of a run or of an
    experiment, refuses those workers still, and admits only workers computing as before."""
    bans = []
    while not service.new_bans.empty():
        bans.append(asdict(service.new_bans.get()))
    store.record_bans(bans)
    if service.fingerprint is not None:
        store.record_fingerprint(service.fingerprint)


def announce(args: argparse.Namespace, service: RolloutService, secret: SecretSource) -> None:
    """Say how the run is protected and what other machines run to join it."""
    if secret.secret is None:
        log.warning(
            "--insecure: no authentication; anyone who can reach %s can join this run and send results",
            args.listen,
        )
    elif secret.created:
        log.info("a new secret for this run is in %s (readable by its owner only)", secret.path)
    command = worker_command(args.listen, args.namespace, secret, service.options.tls)
    print(f"poet-coordinator: workers on other machines join with: {command}", file=sys.stderr, flush=True)


def local_workers(args: argparse.Namespace, service: RolloutService, secret: SecretSource) -> LocalWorkers:
    """The ``--local-workers`` worker processes on this machine, started."""
    extra = ["--cache-dir", str(args.cache_dir)] if args.cache_dir else []
    return LocalWorkers(
        service.local_endpoint, args.namespace, args.local_workers, secret.secret, service.local_key, extra
    ).start()
