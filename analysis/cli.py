"""``poet``: look at a run, running or finished (read-only access to its database).

    poet status --db run.sqlite [--json]
    poet report --db run.sqlite --out report/ [--eval-suite S] [--eval-seeds N] [--max-solved N]
    poet report --db a.sqlite --db b.sqlite ... [--experiment es.sqlite ...] --out report/
    poet render --db run.sqlite --env ID [--iteration N] --out walk.gif
    poet render --agent agent.npz --out walk.mp4
    poet render --db run.sqlite --active [--iteration N] --out pairs.mp4
    poet eval --db run.sqlite --env ID [--iteration N] [--suite S] [--seeds N] [--out eval.csv]
    poet eval --agent agent.npz [--suite S] [--seeds N] [--out eval.csv]
    poet export --db run.sqlite --env ID [--iteration N] --out agent.npz
    poet export-metrics --db run.sqlite --out metrics/ [--tensorboard]
    poet backup --db run.sqlite --out copy.sqlite

Bad inputs (a missing or foreign database, an unknown environment, an unusable
output path) are reported in one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from pathlib import Path

from analysis.run import AnalysisError, check_output
from coordinator import arguments
from coordinator.storage.reader import Agent, RunReader
from protocol.errors import PoetError

DEFAULT_EVERY = 2  # frames: every 2nd of the walker's 50 steps per second
DEFAULT_MAX_SOLVED = 12  # poet report: solved pairs shown walking and evaluated (a few seconds each)


def _db(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--db", required=required, type=arguments.path, help="the run's SQLite file")


def _agent_choice(p: argparse.ArgumentParser, env_required: bool) -> None:
    p.add_argument(
        "--env",
        required=env_required,
        type=arguments.whole_number(0),
        metavar="ID",
        help="environment id (see poet status)",
    )
    p.add_argument(
        "--iteration",
        type=arguments.whole_number(0),
        metavar="N",
        help="the snapshot of iteration N (the agent scored at its start) instead of the latest agent; "
        "snapshots exist every --snapshot-interval iterations",
    )


def _status_parser(commands) -> None:
    p = commands.add_parser("status", help="iteration, environments, scores, transfers, state digest")
    _db(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def _report_parser(commands) -> None:
    from analysis.evaluation import suites

    p = commands.add_parser(
        "report",
        help="an HTML page with plots (opens from disk, no server): of one run, or of several runs "
        "and the control experiments",
        description="With one --db: writes OUT/index.html and its images: score curves over the "
        "reproduction threshold and the minimal criterion, the environment tree with transfers, rose plots "
        "of solved environments (Figure 5), the solved environments' agents walking (animated GIFs) and on "
        "an eval suite (a table, and eval.csv), Table 2 difficulty counts, transfer statistics (4.3), a "
        "picture of every whole course, config and throughput. With several --db, or any --experiment: "
        "the paper's comparisons instead: every run and the spread of its group (POET, POET without "
        "transfer), coverage and difficulty classes (Figure 10), ES alone against POET (Figures 3-4), the "
        "direct-path control (Figures 6-7), with their significance tests.",
    )
    p.add_argument(
        "--db",
        action="append",
        default=[],
        type=arguments.path,
        help="a POET run's SQLite file (repeat for several runs)",
    )
    p.add_argument(
        "--experiment",
        action="append",
        default=[],
        type=arguments.path,
        help="an experiment database of poet-coordinator --experiment (es-alone or direct-path; repeat)",
    )
    p.add_argument("--out", required=True, type=arguments.path, help="folder for index.html and its images")
    p.add_argument(
        "--eval-suite",
        choices=[*suites.SUITES, "none"],
        help="one run's report: the suite the solved agents are scored on (see poet eval; default "
        f"{suites.DEFAULT_SUITE}; none: no evaluation)",
    )
    p.add_argument(
        "--eval-seeds",
        type=arguments.whole_number(1),
        help="one run's report: seeds 0..N-1 per test of the suite (default 1)",
    )
    p.add_argument(
        "--max-solved",
        type=arguments.whole_number(0),
        help="one run's report: solved environments shown walking and evaluated, most difficult first "
        f"(default {DEFAULT_MAX_SOLVED})",
    )


def _agent_source(p: argparse.ArgumentParser) -> None:
    """--db with --env [--iteration], or --agent: where the agent comes from."""
    _db(p, required=False)
    _agent_choice(p, env_required=False)
    p.add_argument(
        "--agent", type=arguments.path, help="an agent file from poet export (instead of --db and --env)"
    )


def _render_parser(commands) -> None:
    from analysis.video import encode

    p = commands.add_parser(
        "render",
        help="a GIF or MP4 of an agent walking its course, or of every active pair side by side",
        description="Renders the agent of --env (its latest parameters, or its snapshot at --iteration), "
        "or an exported --agent file, walking its course, with no display; or, with --active, every "
        "active pair of the run (or every pair active at --iteration, from its snapshots) side by side "
        f"in a grid. --out .gif needs nothing more; .mp4 needs the video extra: {encode.VIDEO_EXTRA}.",
    )
    _agent_source(p)
    p.add_argument(
        "--active",
        action="store_true",
        help="every active pair side by side in a grid (with --db, not --env)",
    )
    p.add_argument("--out", required=True, type=arguments.path, help="the .gif or .mp4 to write")
    p.add_argument(
        "--max-steps", type=arguments.whole_number(1), help="episode step limit (default: the run's)"
    )
    p.add_argument(
        "--every",
        type=arguments.whole_number(1),
        default=DEFAULT_EVERY,
        help=f"one frame every N steps (default {DEFAULT_EVERY})",
    )
    p.add_argument(
        "--fps",
        type=arguments.whole_number(1),
        help="frames per second (default: real time, 50 / --every; a GIF: at most 100)",
    )


def _eval_parser(commands) -> None:
    from analysis.evaluation import evaluate, suites

    p = commands.add_parser(
        "eval",
        help="an agent's scores on a named test suite over N seeds: a table, and CSV",
        description=f"{evaluate.__doc__}\nSuites: {', '.join(suites.SUITES)}.\n\n{suites.__doc__}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _agent_source(p)
    p.add_argument(
        "--suite", choices=list(suites.SUITES), default=suites.DEFAULT_SUITE, help="the tests (default: full)"
    )
    p.add_argument(
        "--seeds",
        type=arguments.whole_number(1),
        help=f"seeds 0..N-1 per test (default {suites.DEFAULT_SEEDS}; {suites.DCD_EPISODES} for the dcd "
        "suites, as dcd)",
    )
    p.add_argument(
        "--max-steps",
        type=arguments.whole_number(1),
        help="step limit of every episode (default: 2000 on obstacle courses, gymnasium's own limits "
        "for its walkers)",
    )
    p.add_argument("--out", type=arguments.path, help="a .csv file for every episode's result")


def _export_parser(commands) -> None:
    from analysis import export

    p = commands.add_parser(
        "export",
        help="an agent with its environment, as .npz",
        description=export.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _db(p)
    _agent_choice(p, env_required=True)
    p.add_argument("--out", required=True, type=arguments.path, help="the .npz file to write")


def _export_metrics_parser(commands) -> None:
    from coordinator import metrics

    p = commands.add_parser(
        "export-metrics",
        help="per-iteration metrics as CSV, and TensorBoard event files with --tensorboard",
        description=metrics.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _db(p)
    p.add_argument(
        "--out",
        required=True,
        type=arguments.path,
        help="the folder for metrics.csv and scores.csv (made if missing; its metrics files are replaced)",
    )
    p.add_argument(
        "--tensorboard",
        action="store_true",
        help=f"TensorBoard event files too (the tensorboard extra: {metrics.TENSORBOARD_EXTRA})",
    )


def _backup_parser(commands) -> None:
    from coordinator.storage import backup

    p = commands.add_parser(
        "backup",
        help="a consistent, checked copy of the database, also while the coordinator runs",
        description=backup.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _db(p)
    p.add_argument(
        "--out",
        required=True,
        type=arguments.path,
        help="the copy to write: a new file, or an earlier backup of this run (replaced only by a checked "
        "copy; any other existing file is refused)",
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="poet",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,  # a prefix of a flag is an error, never another flag
    )
    commands = p.add_subparsers(
        dest="command",
        required=True,
        parser_class=functools.partial(argparse.ArgumentParser, allow_abbrev=False),
    )
    for add in (
        _status_parser,
        _report_parser,
        _render_parser,
        _eval_parser,
        _export_parser,
        _export_metrics_parser,
        _backup_parser,
    ):
        add(commands)
    return p


def _status(args: argparse.Namespace) -> str:
    """A run's status, or an experiment's (told apart by the marker in their meta table)."""
    from coordinator.experiments.status import experiment_status, format_experiment_status
    from coordinator.experiments.store import is_experiment_database
    from coordinator.status import format_status, status

    if is_experiment_database(args.db):
        report, text = experiment_status(args.db), format_experiment_status
    else:
        report, text = status(args.db), format_status
    return json.dumps(report, indent=2) if args.json else text(report)


def _report(args: argparse.Namespace) -> str:
    """One run's report for one --db alone; else the report over runs and experiments."""
    from coordinator.experiments.store import is_experiment_database
    from coordinator.storage import is_run_database

    for db in args.db:
        if is_experiment_database(db):
            raise AnalysisError(f"{db}: is an experiment database: give it with --experiment, not --db")
    for db in args.experiment:
        if is_run_database(db):
            raise AnalysisError(f"{db}: is a POET run database: give it with --db, not --experiment")
    if len(args.db) == 1 and not args.experiment:
        return _run_report(args)
    return _experiments_report(args)


def _refuse_duplicates(paths: list[Path]) -> None:
    """One database given twice (by any path to it) would count its runs twice."""
    seen: dict[object, Path] = {}
    for path in paths:
        stat = path.stat() if path.exists() else None  # a hard link is the same file: same inode
        same = path.resolve() if stat is None else (stat.st_dev, stat.st_ino)
        if same in seen:
            again = "" if seen[same] == path else f" (as {seen[same]} and as {path})"
            raise AnalysisError(f"{path}: given twice{again}: give each database once")
        seen[same] = path


def _run_report(args: argparse.Namespace) -> str:
    from analysis.evaluation import suites
    from analysis.report.run_report import write_report

    suite = args.eval_suite or suites.DEFAULT_SUITE
    seeds = args.eval_seeds or 1
    most = DEFAULT_MAX_SOLVED if args.max_solved is None else args.max_solved
    return f"wrote {write_report(args.db[0], args.out, None if suite == 'none' else suite, seeds, most)}"


def _experiments_report(args: argparse.Namespace) -> str:
    from analysis.paper.report import write_experiments_report

    if not args.db and not args.experiment:
        raise AnalysisError("give --db (a POET run) or --experiment (an experiment database)")
    if (args.eval_suite, args.eval_seeds, args.max_solved) != (None, None, None):
        raise AnalysisError(
            "--eval-suite, --eval-seeds and --max-solved belong to the report of one run (one --db, "
            "no --experiment)"
        )
    _refuse_duplicates([*args.db, *args.experiment])
    return f"wrote {write_experiments_report(args.db, args.experiment, args.out)}"


def _check_agent_source(args: argparse.Namespace) -> None:
    if args.agent is not None:
        if args.db is not None or args.env is not None or args.iteration is not None:
            raise AnalysisError("give either --agent or --db with --env, not both")
    elif args.db is None or args.env is None:
        raise AnalysisError("give --db and --env (or --agent with an exported agent file)")


def _agent(args: argparse.Namespace) -> Agent:
    """The agent that --agent, or --db with --env [--iteration], names."""
    from analysis.export import load_agent

    _check_agent_source(args)
    if args.agent is not None:
        return load_agent(args.agent)
    with RunReader.open(args.db) as run:
        return run.agent(args.env, args.iteration)


def _render(args: argparse.Namespace) -> str:
    from analysis.video.encode import check_video_output
    from analysis.video.render import render

    check_video_output(args.out)
    if args.active:
        return _render_active(args)
    walk = render(_agent(args), args.out, max_steps=args.max_steps, every=args.every, fps=args.fps)
    recorded = (
        ""
        if walk.agent.score is None or walk.max_steps != walk.agent.max_steps
        else f" ({walk.agent.recorded()})"
    )
    return (
        f"wrote {args.out}: {walk.agent.describe()}, {walk.steps} steps, score {walk.score:.2f}{recorded}, "
        f"reached end: {walk.reached_end}"
    )


def _render_active(args: argparse.Namespace) -> str:
    from analysis.video.render import render_grid

    if args.db is None or args.env is not None or args.agent is not None:
        raise AnalysisError("--active: give --db (and optionally --iteration), not --env or --agent")
    with RunReader.open(args.db) as run:
        agents = run.active_agents(args.iteration)
    walks = render_grid(agents, args.out, max_steps=args.max_steps, every=args.every, fps=args.fps)
    outcomes = "; ".join(
        f"env {w.agent.env_id}: {w.steps} steps, score {w.score:.2f}, reached end: {w.reached_end}"
        for w in walks
    )
    when = "latest agents" if args.iteration is None else f"snapshots at iteration {args.iteration}"
    return f"wrote {args.out}: {len(walks)} pairs side by side ({when}); {outcomes}"


def _eval(args: argparse.Namespace) -> str:
    from analysis.evaluation.evaluate import evaluate, format_table, write_csv
    from analysis.evaluation.suites import default_seeds

    if args.out is not None:
        check_output(args.out, (".csv",), "an evaluation")
    seeds = default_seeds(args.suite) if args.seeds is None else args.seeds
    (evaluation,) = evaluate([_agent(args)], args.suite, seeds, args.max_steps)
    lines = [format_table(evaluation)]
    if args.out is not None:
        write_csv([evaluation], args.out)
        lines.append(f"wrote {args.out}: {len(evaluation.episodes)} episodes")
    return "\n".join(lines)


def _export(args: argparse.Namespace) -> str:
    from analysis.export import export

    agent = export(args.db, args.env, args.iteration, args.out)
    score = "" if agent.score is None else f", {agent.recorded()}"
    return f"wrote {args.out}: {agent.describe()}{score}"


def _export_metrics(args: argparse.Namespace) -> str:
    from coordinator.metrics import METRICS_CSV, SCORES_CSV, check_options, export_metrics

    check_options(args.out, args.tensorboard)
    with RunReader.open(args.db) as run:
        count = export_metrics(run, args.out, args.tensorboard)
    events = " and TensorBoard event files" if args.tensorboard else ""
    return f"wrote {args.out}: {count} iterations in {METRICS_CSV}, {SCORES_CSV}{events}"


def _backup(args: argparse.Namespace) -> str:
    from coordinator.storage.backup import backup

    return backup(args.db, args.out).describe()


COMMANDS = {
    "status": _status,
    "report": _report,
    "render": _render,
    "eval": _eval,
    "export": _export,
    "export-metrics": _export_metrics,
    "backup": _backup,
}


# The exit status of a program whose reader went away (128 + SIGPIPE), as a shell reports it.
EXIT_BROKEN_PIPE = 141


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        text = COMMANDS[args.command](args)
    except PoetError as error:
        print(f"poet {args.command}: {error}", file=sys.stderr)
        return 2
    try:
        print(text, flush=True)
    except BrokenPipeError:  # ``poet status | head``: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing left to flush at exit
        return EXIT_BROKEN_PIPE
    return 0


if __name__ == "__main__":
    sys.exit(main())
