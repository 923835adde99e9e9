"""``poet-coordinator --experiment KIND``: one of the paper's control experiments, as one command.

    poet-coordinator --db es.sqlite --experiment es-alone --target run.sqlite --target-env 3
    poet-coordinator --db dp.sqlite --experiment direct-path --target run.sqlite --target-env 3
    (or --target-encoding '{"gap_width": [2.4, 3.2]}' --target-seed 17 instead of --target ...)

It starts like a POET run (``coordinator.launch``: local workers, ``--listen``, the
secret, verification) and stores everything in ``--db``.  Started again with the same
``--db`` (the same command, or just ``--db`` and ``--experiment``) it goes on from the
last committed round; a command asking for another experiment on that file is refused
with one line naming what differs.  The config is the target run's (its ES settings),
changed only by flags or a TOML file given here; with ``--target-encoding`` it is the
preset's, as for a new POET run.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace

from coordinator.config import FIELD_NAMES, MAX_COUNT, ConfigError, PoetConfig, build_config, load_toml
from coordinator.experiments import direct_path, es_alone
from coordinator.experiments.lineage import LineageBudget
from coordinator.experiments.progress import RoundLines
from coordinator.experiments.runner import ControlExperiment, RoundSummary, Rule, new_runs
from coordinator.experiments.status import outcome
from coordinator.experiments.store import KINDS, Definition, ExperimentStore
from coordinator.experiments.target import parse_target, read_run_target
from coordinator.launch import announce, keep_service_records, local_workers
from coordinator.progress import Progress
from coordinator.security import SecretSource
from coordinator.service import Ban, RolloutService, ServiceError
from coordinator.storage import StoreError, WriterLock, is_run_database
from protocol.messages import EnvSpec

log = logging.getLogger("poet.experiment")

DEFAULT_RUNS = 5  # the paper's five runs per target
MAX_RUNS = 1000  # every run's agent is in memory and in every round


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The experiment flags of ``poet-coordinator`` (README, "The paper's experiments")."""
    group = p.add_argument_group("the paper's control experiments (see README, The paper's experiments)")
    group.add_argument(
        "--experiment", metavar="KIND", help="run a control experiment: es-alone or direct-path"
    )
    group.add_argument("--target", metavar="RUN_DB", help="the POET run database the target comes from")
    group.add_argument("--target-env", type=int, metavar="ID", help="the target's env id in --target")
    group.add_argument("--target-encoding", metavar="JSON", help="the target's encoding, instead of --target")
    group.add_argument(
        "--target-seed", type=int, metavar="S", help="the target's course seed (with the above)"
    )
    group.add_argument("--runs", type=int, help=f"runs with different seeds (default {DEFAULT_RUNS})")
    group.add_argument(
        "--es-steps", type=int, help=f"es-alone: ES steps per run (default {es_alone.DEFAULT_ES_STEPS:,})"
    )
    group.add_argument(
        "--budget", type=int, help="direct-path: ES steps per run (default: the target's lineage in --target)"
    )
    group.add_argument(
        "--unsolved-target",
        action="store_true",
        help="allow a --target-env that POET never solved (the paper's targets all were)",
    )


def _check_flags(args: argparse.Namespace) -> None:
    """The experiment flags that are wrong whatever the databases say."""
    if args.experiment not in KINDS:
        raise ConfigError(f"--experiment: must be one of {', '.join(KINDS)}, got {args.experiment!r}")
    for name in ("iterations", "metrics_dir", "override_config"):
        if getattr(args, name):
            raise ConfigError(f"--{name.replace('_', '-')} is for POET runs, not for --experiment")
    if args.target is not None and args.target_encoding is not None:
        raise ConfigError("--target and --target-encoding: choose one")
    if (args.target is None) != (args.target_env is None):
        raise ConfigError("--target and --target-env go together (the run database and the env id in it)")
    if args.unsolved_target and args.target is None:
        raise ConfigError("--unsolved-target goes with --target (a given encoding is never checked)")
    if args.target_seed is not None and args.target_encoding is None:
        raise ConfigError("--target-seed goes with --target-encoding (a run's env has its own seed)")
    wrong_budget = "budget" if args.experiment == es_alone.KIND else "es_steps"
    if getattr(args, wrong_budget) is not None:
        right = "--es-steps" if wrong_budget == "budget" else "--budget"
        raise ConfigError(f"--{wrong_budget.replace('_', '-')} is not for {args.experiment}: use {right}")
    limits = (("--runs", args.runs, MAX_RUNS), ("--es-steps", args.es_steps, MAX_COUNT))
    for name, value, most in (*limits, ("--budget", args.budget, MAX_COUNT)):
        if value is not None and not 0 < value <= most:
            raise ConfigError(f"{name}: must be in [1, {most:,}], got {value:,}")


def rule_for(definition: Definition) -> Rule:
    if definition.kind == es_alone.KIND:
        return es_alone.EsAlone(definition.target)
    config = definition.config
    return direct_path.DirectPath(definition.target, config.repro_threshold, config.es)


class ExperimentLaunch:
    """A control experiment: its database, its definition (new or stored) and its rounds."""

    def __init__(self) -> None:
        self.stored: Definition | None = None
        self.definition: Definition | None = None
        self.bans: tuple[Ban, ...] = ()
        self.fingerprint: str | None = None

    def read(self, args: argparse.Namespace) -> None:
        _check_flags(args)
        if is_run_database(args.db):
            raise ConfigError(f"{args.db}: is a POET run database: give a new --db for the experiment")
        if args.db.exists():
            store = ExperimentStore.open(args.db, readonly=True)
            try:
                self.stored = store.definition()
                self.bans = tuple(Ban(**row) for row in store.bans())
                self.fingerprint = store.rollout_fingerprint()
            finally:
                store.close()
        self.definition = self._requested(args)

    def _requested(self, args: argparse.Namespace) -> Definition:
        """The experiment the command asks for (what it does not say: as stored, else the defaults)."""
        stored = self.stored
        flags = {name: getattr(args, name) for name in FIELD_NAMES}
        toml = load_toml(args.config) if args.config else {}
        budget = args.es_steps if args.experiment == es_alone.KIND else args.budget
        if args.target is None and args.target_encoding is None:
            if stored is None:
                raise ConfigError(
                    "--experiment needs a target: --target RUN_DB --target-env ID, "
                    "or --target-encoding JSON --target-seed S"
                )
            return replace(
                stored,
                kind=args.experiment,
                runs=args.runs or stored.runs,
                budget_es_steps=budget or stored.budget_es_steps,
                config=build_config(args.preset, toml, flags, base=stored.config),
            )
        lineage_needed = args.experiment == direct_path.KIND and budget is None and stored is None
        target, base, poet_score, lineage = _target(args, lineage_needed)
        default_budget = es_alone.DEFAULT_ES_STEPS if args.experiment == es_alone.KIND else lineage
        return Definition(
            kind=args.experiment,
            target=target,
            target_db=None if args.target is None else str(args.target),
            target_env_id=args.target_env,
            poet_score=stored.poet_score if stored else poet_score,
            budget_es_steps=budget or (stored.budget_es_steps if stored else default_budget),
            runs=args.runs or (stored.runs if stored else DEFAULT_RUNS),
            config=build_config(args.preset, toml, flags, base=base),
        )

    def configure(self, args: argparse.Namespace) -> PoetConfig:
        if self.stored is not None:
            differences = self.stored.differences(self.definition)
            if differences:
                raise ConfigError(
                    f"{args.db} holds another experiment: "
                    + "; ".join(differences)
                    + ". Resume it with the command that started it, or give a new --db"
                )
            self.definition = self.stored
        return self.definition.config

    def run(
        self,
        args: argparse.Namespace,
        config: PoetConfig,
        service: RolloutService,
        secret: SecretSource,
        lock: WriterLock,
    ) -> int:
        definition = self.definition
        rule = rule_for(definition)
        if self.stored is None:
            store = ExperimentStore.create(args.db, definition, new_runs(definition, rule), lock)
        else:
            store = ExperimentStore.open(args.db, lock=lock)
        keep_service_records(store, service)  # a fingerprint settled at start is the run's from now on
        announce(args, service, secret)
        workers = local_workers(args, service, secret)
        progress = Progress(service, None)
        lines = RoundLines(definition)

        def on_round(summary: RoundSummary) -> None:
            keep_service_records(store, service)
            progress.show(lines(summary, service.worker_count))

        try:
            experiment = ControlExperiment(
                definition,
                rule,
                store,
                service,
                service.table,
                on_round,
            )
            log.info(
                "%s %s: %d runs of %d ES steps on %s (seed %d), listening on %s",
                definition.kind,
                args.db,
                definition.runs,
                definition.budget_es_steps,
                definition.target.encoding.to_dict(),
                definition.target.seed,
                args.listen,
            )
            with progress.below_log(logging.getLogger()):
                experiment.run()
            for run in experiment.runs:
                log.info("%s", outcome(run))
            log.info("every run is finished; the experiment is complete in %s", args.db)
            return 0
        except KeyboardInterrupt:
            log.info("interrupted; %s keeps every committed round", args.db)
            return 130
        except (ServiceError, StoreError) as error:
            print(f"poet-coordinator: {error}; {args.db} keeps every committed round", file=sys.stderr)
            return 1
        finally:
            workers.stop()
            store.wait_for_space = False
            try:
                keep_service_records(store, service)
            except StoreError as error:  # a full disk at the end: the rounds are kept, the bans not
                log.warning("%s", error)
            store.close()


def _target(
    args: argparse.Namespace, lineage_needed: bool
) -> tuple[EnvSpec, PoetConfig | None, float | None, int | None]:
    """The target, the config to start from, the POET agent's score on it, and (if needed) the
    lineage budget."""
    if args.target is None:
        if lineage_needed:
            raise ConfigError("direct-path with --target-encoding needs --budget (no run to count it from)")
        return parse_target(args.target_encoding, args.target_seed), None, None, None
    found = read_run_target(args.target, args.target_env, with_budget=lineage_needed)
    if not found.solved and not args.unsolved_target:
        raise ConfigError(
            f"--target-env {args.target_env}: POET never solved env {args.target_env} of {args.target} "
            "(the paper's targets are environments POET created and solved; poet status lists the "
            "solved ones): choose one of them, or add --unsolved-target"
        )
    if found.budget is None:
        return found.env, found.config, found.poet_score, None
    _log_budget(args, found.budget)
    if found.budget.es_steps <= 0:
        raise ConfigError(f"--target-env {args.target_env}: its lineage took no ES step; give --budget")
    return found.env, found.config, found.poet_score, found.budget.es_steps


def _log_budget(args: argparse.Namespace, budget: LineageBudget) -> None:
    if not budget.solved:
        log.warning(
            "env %d was never solved in %s: the budget counts the ES steps up to its latest iteration %d",
            budget.env_id,
            args.target,
            budget.iteration,
        )
    chain = "; ".join(
        f"env {link.env_id} {link.own_steps} steps at iterations {link.first_iteration}-"
        f"{link.until_iteration - 1} ({link.how}{' by proposal' if link.proposal else ''}"
        f"{'' if link.source_id is None else f' from env {link.source_id}'})"
        for link in budget.links
    )
    log.info(
        "budget %d ES steps: env %d at iteration %d: %s",
        budget.es_steps,
        budget.env_id,
        budget.iteration,
        chain,
    )
