"""``poet-coordinator``: runs (or resumes) a POET experiment stored in one SQLite file.

    poet-coordinator --db run.sqlite [--local-workers N] [--iterations N] [--preset paper]

On one machine it starts local workers itself; remote ``poet-worker`` processes may
join at any time, with the run's secret (``<db>.secret``, made for a new run).
Started again with the same ``--db`` it continues from the last committed iteration.
Order of start-up: arguments, the existing database (read only and checked), whether
its folder and files can be written (and the run's lock), the secret, the noise table,
the listening endpoint, then the secret file and the database are written
(``coordinator.launch``, which the paper's control experiments share: with
``--experiment`` the command runs one of them instead, ``coordinator.experiments.cli``).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from coordinator import arguments
from coordinator.algorithm.poet import Poet
from coordinator.config import (
    FIELD_NAMES,
    PRESETS,
    SETTINGS,
    ConfigError,
    PoetConfig,
    build_config,
    load_toml,
    predates_message,
    settings_added_since,
)
from coordinator.experiments.cli import ExperimentLaunch
from coordinator.experiments.cli import add_arguments as add_experiment_arguments
from coordinator.launch import announce, keep_service_records, local_workers, start, stop_on_sigterm
from coordinator.metrics import LiveMetrics, MetricsError
from coordinator.progress import Progress
from coordinator.security import SecretSource, security_summary
from coordinator.service import (
    DEFAULT_LEASE_S,
    DEFAULT_MAX_WORKERS,
    DEFAULT_VERIFY_FRACTION,
    Ban,
    RolloutService,
    ServiceError,
)
from coordinator.storage import RunStore, StoreError, WriterLock
from coordinator.storage.files import FileState, file_state
from protocol.credentials import NoSecretFlag
from protocol.keys import DEFAULT_NAMESPACE

log = logging.getLogger("poet.coordinator")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
EXPERIMENT_ONLY = (
    "target",
    "target_env",
    "target_encoding",
    "target_seed",
    "runs",
    "es_steps",
    "budget",
    "unsolved_target",
)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="poet-coordinator", description=__doc__.splitlines()[0], allow_abbrev=False
    )
    p.add_argument(
        "--db", required=True, type=arguments.path, help="the run's SQLite file (created or resumed)"
    )
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        help="Zenoh endpoint remote workers connect to, tcp/HOST:PORT or tls/HOST:PORT (default: loopback "
        "only; tcp/0.0.0.0:7447 for every interface)",
    )
    p.add_argument(
        "--local-workers",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes started on this machine (default: its core count; 0: none)",
    )
    p.add_argument("--namespace", default=DEFAULT_NAMESPACE, help="Zenoh key prefix of this run")
    p.add_argument(
        "--iterations", type=int, help="stop once this many iterations exist (default: run forever)"
    )
    p.add_argument(
        "--preset", choices=sorted(PRESETS), help="'paper' = the paper's settings; default: 'default'"
    )
    p.add_argument("--config", type=arguments.path, help="TOML file with settings (same names as the flags)")
    p.add_argument(
        "--override-config",
        action="store_true",
        help="resume an existing run with a different config (recorded in the database)",
    )
    p.add_argument(
        "--lease-s", type=float, default=DEFAULT_LEASE_S, help="seconds before an unanswered job is re-issued"
    )
    p.add_argument(
        "--cache-dir",
        type=arguments.path,
        help="noise table cache (default: $POET_CACHE_DIR or ~/.cache/poet)",
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    security = p.add_argument_group("security (see README, Security)")
    security.add_argument(
        "--secret-file",
        type=arguments.path,
        help="the run's secret (default: DB.secret, made for a new run, readable by its owner only)",
    )
    security.add_argument("--secret", action=NoSecretFlag)
    security.add_argument(
        "--insecure", action="store_true", help="no authentication: anyone who reaches --listen may join"
    )
    security.add_argument("--tls-cert", metavar="PEM", help="the coordinator's certificate (tls/ endpoints)")
    security.add_argument("--tls-key", metavar="PEM", help="the key of --tls-cert")
    security.add_argument(
        "--tls-ca", metavar="PEM", help="mutual TLS: workers must show a certificate signed by this CA"
    )
    security.add_argument(
        "--zenoh-config", metavar="FILE", help="a Zenoh configuration file (JSON5) for any other setting"
    )
    security.add_argument(
        "--verify-fraction",
        type=float,
        default=DEFAULT_VERIFY_FRACTION,
        help="fraction of remote workers' jobs re-run on another worker and compared (0: off)",
    )
    security.add_argument(
        "--max-workers", type=int, default=DEFAULT_MAX_WORKERS, help="most worker processes the run admits"
    )
    security.add_argument(
        "--fingerprint",
        metavar="HEX",
        help="the rollout fingerprint every worker must show, for workers that compute episodes unlike "
        "this machine (poet-worker --print-fingerprint prints a host's); default: the one the run "
        "adopted, else this machine's",
    )
    tracking = p.add_argument_group("tracking (see README, Looking at a run)")
    tracking.add_argument(
        "--metrics-dir",
        type=arguments.path,
        metavar="DIR",
        help="write per-iteration metrics (metrics.csv, scores.csv) there as iterations are committed",
    )
    tracking.add_argument(
        "--tensorboard",
        action="store_true",
        help="TensorBoard event files in --metrics-dir too (needs the tensorboard extra)",
    )
    add_experiment_arguments(p)
    group = p.add_argument_group("POET and ES settings (defaults: the preset's)")
    for setting in SETTINGS:
        kind = str if setting.kind is bool else setting.kind  # a switch is given as on or off
        group.add_argument(setting.flag, dest=setting.name, type=kind, help=setting.help)
    return p


@dataclass(frozen=True)
class StoredRun:
    """What a coordinator reads of an existing run before it starts anything (the file only read)."""

    config: PoetConfig
    predates: list[str]  # settings the stored config lacks (ADDED_SETTINGS)
    bans: tuple[Ban, ...]
    fingerprint: str | None
    checked_as: FileState  # the file's state when it was checked whole


def _stored_run(path: Path) -> StoredRun | None:
    """An existing run, checked whole; None for a new run."""
    if not path.exists():
        return None
    state = file_state(path)
    store = RunStore.open(path, readonly=True, before_resume=True)
    try:
        bans = tuple(Ban(**row) for row in store.bans())
        predates = settings_added_since(store.config_json)
        return StoredRun(store.config, predates, bans, store.rollout_fingerprint(), state)
    finally:
        store.close()


def _config(args: argparse.Namespace, stored: PoetConfig | None, predates: list[str]) -> PoetConfig:
    flags = {name: getattr(args, name) for name in FIELD_NAMES}
    toml = load_toml(args.config) if args.config else {}
    explicit = args.preset is not None or bool(toml) or any(v is not None for v in flags.values())
    if predates:
        if not args.override_config:
            raise ConfigError(predates_message(args.db, predates))
        log.warning("--override-config: %s goes on under this version's rules", args.db)
    if stored is not None and not explicit:
        return stored
    config = build_config(args.preset, toml, flags, base=stored)
    if stored is not None and config != stored:
        if not args.override_config:
            raise ConfigError(
                f"{args.db} was started with a different config: "
                + "; ".join(stored.differences(config))
                + ". Resume without settings to continue it, or add --override-config"
            )
        log.warning("config changed by --override-config: %s", "; ".join(stored.differences(config)))
    return config


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    stop_on_sigterm()
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return start(args, PoetLaunch() if args.experiment is None else ExperimentLaunch())
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM before the run loop (or while shutting down)
        return 130


class PoetLaunch:
    """A POET run: its database, the config it was started with (or a new one), its main loop."""

    def __init__(self) -> None:
        self.stored: StoredRun | None = None

    @property
    def bans(self) -> tuple[Ban, ...]:
        return self.stored.bans if self.stored else ()

    @property
    def fingerprint(self) -> str | None:
        return self.stored.fingerprint if self.stored else None

    def read(self, args: argparse.Namespace) -> None:
        for name in EXPERIMENT_ONLY:
            value = getattr(args, name)
            if value is not None and value is not False:  # not given (False: a switch left off; 0 is given)
                raise ConfigError(f"--{name.replace('_', '-')} is for --experiment runs")
        self.stored = _stored_run(args.db)

    def configure(self, args: argparse.Namespace) -> PoetConfig:
        if self.stored is None:
            return _config(args, None, [])
        return _config(args, self.stored.config, self.stored.predates)

    def run(
        self,
        args: argparse.Namespace,
        config: PoetConfig,
        service: RolloutService,
        secret: SecretSource,
        lock: WriterLock,
    ) -> int:
        return _run(args, config, self.stored, service, secret, lock)


def _open_store(
    args: argparse.Namespace, config: PoetConfig, stored: StoredRun | None, lock: WriterLock
) -> RunStore:
    """The run's database for writing: created, or opened with the config it now runs under."""
    if stored is None:
        return RunStore.create(args.db, config, lock)
    store = RunStore.open(args.db, lock=lock, checked_as=stored.checked_as)
    if config != stored.config or stored.predates:
        store.replace_config(config)
    return store


def _run(
    args,
    config: PoetConfig,
    stored: StoredRun | None,
    service: RolloutService,
    secret: SecretSource,
    lock: WriterLock,
) -> int:
    store = _open_store(args, config, stored, lock)
    keep_service_records(store, service)  # a fingerprint settled at start is the run's from now on
    try:
        metrics = LiveMetrics(args.metrics_dir, args.tensorboard, store) if args.metrics_dir else None
    except MetricsError:
        store.close()
        raise
    announce(args, service, secret)
    workers = local_workers(args, service, secret)
    progress = Progress(service, args.iterations)
    security = security_summary(service.options, args.verify_fraction)

    def live() -> None:
        store.set_live(service.worker_count, args.listen, security, dict(service.counters))

    def on_iteration(summary) -> None:
        keep_service_records(store, service)
        live()
        if metrics is not None:
            metrics.update()
        progress(summary)

    service.while_waiting = live  # an iteration that takes long still shows its workers in poet status

    poet: Poet | None = None
    try:
        poet = Poet(config, store, service, service.table, on_iteration)
        log.info(
            "run %s: iteration %d, listening on %s (namespace %s)",
            args.db,
            poet.state.iteration,
            args.listen,
            args.namespace,
        )
        with progress.below_log(logging.getLogger()):
            poet.run(args.iterations)
        log.info("reached --iterations %d; the run is complete in %s", args.iterations, args.db)
        return 0
    except KeyboardInterrupt:
        waiting = (
            f" ({len(poet.commits)} computed iterations were not yet committed)"
            if poet and poet.commits
            else ""
        )
        log.info("interrupted; %s%s", _kept(store, args.db), waiting)
        return 130
    except (ServiceError, StoreError) as error:
        print(f"poet-coordinator: {error}; {_kept(store, args.db)}", file=sys.stderr)
        return 1
    finally:
        workers.stop()
        if metrics is not None:
            metrics.close()
        _close_store(store, service)


def _kept(store: RunStore, db: Path) -> str:
    """What the database holds now, for the last line of a stopped run."""
    last = store.last_iteration()
    return f"no iteration was committed to {db}" if last is None else f"{db} keeps iterations up to {last}"


def _close_store(store: RunStore, service: RolloutService) -> None:
    """Last writes of a stopping run, each given up at once on a full disk (the run is kept)."""
    store.wait_for_space = False
    for write in (lambda: keep_service_records(store, service), store.clear_live):
        try:
            write()
        except StoreError as error:
            log.warning("%s", error)
    store.close()


if __name__ == "__main__":
    sys.exit(main())
