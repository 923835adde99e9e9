"""``poet report`` over several runs and control experiments: one page like the paper's figures.

Given POET runs (``--db``, several) and experiment databases (``--experiment``, see
``analysis.paper.experiment_db``), the page shows:

- every run, and per group (POET; POET without transfer, a run whose config has
  ``"transfer": "off"``; runs from before the setting count as POET) the spread of its
  key figures over the runs: mean, sample standard deviation, min-max;
- coverage and the Table 2 classes of the solved environments, POET against POET without
  transfer (Figure 10), with the Mann-Whitney U test on the per-sample nearest distances
  of coverage, pooled over each group's runs;
- ES alone against POET per target (Figures 3 and 4): the ES runs' final scores, POET's
  score, and one-sided one-sample t-tests against POET's score and against 230;
- the direct-path control (Figure 6): rose plots of each target (red) with each control
  run's closest reached environment (blue; the closest solved one outlined beside), and
  the distances to the targets by the target's class (Figure 7) with one-sample t-tests
  against 0 and Mann-Whitney U tests between consecutive classes.  Distances and tests
  are the closest *reached* environment's (scored the reproduction threshold, the rule by
  which a run moves on: "the closest environment reached by the control", as the paper's
  tests are), the closest *solved* one's shown beside them (``coordinator.experiments.closest``).

The statistics are ``analysis.paper.statistics``'; coverage is ``analysis.paper.coverage``'.
Every database is read read-only; the page and its PNGs are written to one folder, as
``analysis.report.run_report`` writes one run's.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from analysis.paper.coverage import COVERED_CLASSES, Coverage, coverage, solved_percentages
from analysis.paper.experiment_db import Experiment, read_experiment
from analysis.paper.statistics import mann_whitney, one_sample_t, spread
from analysis.report import plots
from analysis.report.html_parts import document, escape, img, note, section, table
from analysis.report.run_report import output_folder, write_page, writing_into
from analysis.report.summary import RunSummary, difficulty_counts, genes_text, summarize
from coordinator.algorithm.environments import DIFFICULTY_CLASSES, difficulty_class
from coordinator.storage.reader import RunReader
from protocol.encoding import SOLVED_SCORE

TITLE = "POET experiments report"
GROUP_NAMES = {"on": "POET", "off": "POET without transfer"}
BELOW = "below challenging"
CLASS_NAMES = [name or BELOW for name in DIFFICULTY_CLASSES]


@dataclass(frozen=True)
class ReportedRun:
    """A POET run as this page uses it: its summary, its transfer setting, its coverage."""

    summary: RunSummary
    transfer: str
    coverage: Coverage

    @property
    def group(self) -> str:
        return GROUP_NAMES.get(self.transfer, f"POET (transfer {self.transfer})")

    def solved_in(self, name: str | None) -> int:
        return difficulty_counts(self.summary.solved)[name]

    @property
    def iterations_to_solve(self) -> float | None:
        """Mean iterations from a child's creation to its first solve, over the children solved
        (None if none): how soon new environments are solved, which transfer is there to speed."""
        waits = [e.first_solved - e.created for e in self.summary.solved if e.parent_id is not None]
        return sum(waits) / len(waits) if waits else None


def reported_run(summary: RunSummary) -> ReportedRun:
    """A run's figures; ``transfer`` is its config's setting, "on" for runs that predate it."""
    return ReportedRun(summary, str(summary.config.get("transfer", "on")), coverage(summary.environments))


def load_runs(paths: Sequence[Path]) -> list[ReportedRun]:
    runs = []
    for path in paths:
        with RunReader.open(path) as run:
            runs.append(reported_run(summarize(run)))
    return runs


def _groups(runs: Sequence[ReportedRun]) -> dict[str, list[ReportedRun]]:
    """The runs by group, POET first, then POET without transfer, then any other setting."""
    order = {name: i for i, name in enumerate(GROUP_NAMES.values())}
    groups: dict[str, list[ReportedRun]] = {}
    for run in sorted(runs, key=lambda run: order.get(run.group, len(order))):
        groups.setdefault(run.group, []).append(run)
    return groups


def _coverage_text(cov: Coverage) -> str:
    return "undefined: no challenging env solved" if cov.total is None else f"{cov.total:.1f}"


# ------------------------------------------------------------------ sections


def _header(runs: Sequence[ReportedRun], experiments: Sequence[Experiment]) -> str:
    made = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    inputs = ", ".join([str(run.summary.db) for run in runs] + [str(e.path) for e in experiments])
    return f"<h1>{escape(TITLE)}</h1>\n" + note(
        f"{len(runs)} POET runs and {len(experiments)} experiments: {inputs}; made {made}."
    )


RUN_FIGURES: tuple[tuple[str, Callable[[ReportedRun], float | None]], ...] = (
    ("environments", lambda run: len(run.summary.environments)),
    ("solved", lambda run: len(run.summary.solved)),
    *((f"solved {name}", lambda run, name=name: run.solved_in(name)) for name in COVERED_CLASSES),
    ("iterations to solve a child", lambda run: run.iterations_to_solve),
    ("coverage", lambda run: run.coverage.total),
)


def _cell(value: float | None) -> str | float:
    return "-" if value is None else round(value, 1)


def _runs(runs: Sequence[ReportedRun]) -> str:
    if not runs:
        return section("POET runs", note("No POET run given (--db)."))
    headers = ("run", "group", "last iteration", *(name for name, _ in RUN_FIGURES[:-1]), "coverage")
    rows = [
        (
            run.summary.db.name,
            run.group,
            "-" if run.summary.iteration is None else run.summary.iteration,
            *(_cell(figure(run)) for _, figure in RUN_FIGURES[:-1]),
            _coverage_text(run.coverage),
        )
        for run in runs
    ]
    groups = _groups(runs)
    spreads = [
        (name, *(spread(_defined(figure, members)).text() for members in groups.values()))
        for name, figure in RUN_FIGURES
    ]
    return section(
        "POET runs",
        table(headers, rows),
        table(("figure", *(f"{group}: mean (sd, min-max, n)" for group in groups)), spreads),
        note(
            "Solved: reached the far end with a score of at least "
            f"{SOLVED_SCORE:g}. Coverage: the sum, over 1,000 sampled environments of each of the three "
            "Table 2 classes, of the normalized distance to the nearest environment of those classes that "
            "the run created and solved (lower is better covered; see the README). A run that solved none "
            "of them has no coverage and is left out of its spread (n counts the runs that have one). "
            "Iterations to solve a child: the mean, over the environments the run made and solved (all "
            "but its first), of the iterations from an environment's creation to its first solve "
            "(- if none)."
        ),
    )


def _defined(figure: Callable[[ReportedRun], float | None], runs: Sequence[ReportedRun]) -> list[float]:
    return [value for value in map(figure, runs) if value is not None]


def _coverage(runs: Sequence[ReportedRun], out: Path) -> str:
    title = "Coverage and difficulty: POET against POET without transfer (Figure 10)"
    if not runs:
        return section(title, note("No POET run given (--db)."))
    groups = _groups(runs)
    shares = {
        group: [list(percentages.values()) for percentages in _shares(members)]
        for group, members in groups.items()
    }
    name = plots.class_percentages(list(shares.items()), CLASS_NAMES, out / "classes.png")
    rows = [
        (label, *(spread([run[i] for run in group_shares]).text() for group_shares in shares.values()))
        for i, label in enumerate(CLASS_NAMES)
    ]
    poet = _pooled(groups.get(GROUP_NAMES["on"], []))
    control = _pooled(groups.get(GROUP_NAMES["off"], []))
    test = mann_whitney(poet, control, "less")
    return section(
        title,
        img(name, "percentage of solved environments per difficulty class"),
        table(("class", *(f"{group}: % of solved, mean (sd, min-max, n)" for group in shares)), rows),
        table(
            ("test", "result"),
            [("Mann-Whitney U: POET's nearest distances smaller than without transfer's", test.text())],
        ),
        note(
            "Each bar is the mean over a group's runs of the share of each class among the run's solved "
            "environments, the whiskers its runs' range; a run that solved none has no shares and is left "
            "out (n). The test pools the 3,000 per-sample nearest "
            "distances of coverage of every run of a group that has a coverage (one-sided: alternative "
            "'less')."
        ),
    )


def _shares(runs: Sequence[ReportedRun]) -> list[dict[str | None, float]]:
    """The class shares of each run that solved anything (the others have none)."""
    found = (solved_percentages(run.summary.environments) for run in runs)
    return [percentages for percentages in found if percentages is not None]


def _pooled(runs: Sequence[ReportedRun]) -> list[float]:
    return [float(d) for run in runs if run.coverage.per_sample is not None for d in run.coverage.per_sample]


def _target_class(experiment: Experiment) -> str:
    return difficulty_class(experiment.target) or BELOW


def _final_scores(experiment: Experiment) -> list[float]:
    return [run.final_score for run in experiment.finished if run.final_score is not None]


def _es_alone(experiments: Sequence[Experiment], out: Path) -> str:
    title = "ES alone against POET (Figures 3 and 4)"
    chosen = [e for e in experiments if e.kind == "es-alone"]
    if not chosen:
        return section(title, note("No es-alone experiment given (--experiment)."))
    rows = [_es_alone_row(e) for e in chosen]
    headers = (
        "target", "genes", "class", "POET score", "ES runs", "ES steps per run", "reached target",
        "final score: mean (sd, min-max, n)", "best score", "t-test: ES below POET",
        f"t-test: ES below {SOLVED_SCORE:g}",
    )  # fmt: skip
    name = plots.es_alone_scores(
        [(e.label, _final_scores(e), e.poet_score) for e in chosen], out / "es-alone.png"
    )
    return section(
        title,
        table(headers, rows),
        img(name, "ES-alone final scores against POET's score per target"),
        note(
            "Each ES run optimizes a fresh agent on the target alone; its final score is that of its "
            "agent at the end of its budget. Only finished runs count (a run still within its budget "
            "is listed, not counted). The paper's single-sample t-test assumes POET's distribution "
            "is centred on its one score and asks whether the ES runs' mean is significantly lower "
            "(one-sided, alternative 'less'); the second test asks the same against the success "
            f"threshold {SOLVED_SCORE:g}."
        ),
    )


def _es_alone_row(experiment: Experiment) -> tuple[object, ...]:
    scores = _final_scores(experiment)
    best = [run.best_score for run in experiment.finished if run.best_score is not None]
    return (
        experiment.label,
        f"{genes_text(experiment.target)} (seed {experiment.target_seed})",
        _target_class(experiment),
        "-" if experiment.poet_score is None else f"{experiment.poet_score:.1f}",
        _run_count(experiment),
        experiment.budget_es_steps,
        sum(run.reached_target for run in experiment.finished),
        spread(scores).text(),
        f"{max(best):.1f}" if best else "-",
        one_sample_t(scores, experiment.poet_score, "less").text(),
        one_sample_t(scores, SOLVED_SCORE, "less").text(),
    )


def _distances(experiment: Experiment) -> list[float]:
    """The finished runs' distances from their closest reached environment to the target (the tests')."""
    found = (run.closest_reached_distance for run in experiment.finished)
    return [distance for distance in found if distance is not None]


def _solved_distances(experiment: Experiment) -> list[float]:
    """The same from the closest solved environment (230 and the far end), shown beside."""
    return [run.closest_distance for run in experiment.finished if run.closest_distance is not None]


def _run_count(experiment: Experiment) -> str:
    return f"{len(experiment.runs)} ({len(experiment.finished)} finished)"


def _direct_path(experiments: Sequence[Experiment], out: Path) -> str:
    title = "Direct-path control against POET (Figure 6)"
    chosen = sorted(
        (e for e in experiments if e.kind == "direct-path"),
        key=lambda e: (-CLASS_NAMES.index(_target_class(e)), e.label),
    )
    if not chosen:
        return section(title, note("No direct-path experiment given (--experiment)."))
    roses = [
        plots.ControlRoses(
            f"{e.label}\n{_target_class(e)}",
            e.target,
            [run.closest_reached_encoding for run in e.finished if run.closest_reached_encoding],
            [run.closest_encoding for run in e.finished if run.closest_encoding],
        )
        for e in chosen
    ]
    name = plots.control_roses(roses, out / "control-roses.png")
    rows = [
        (
            e.label,
            f"{genes_text(e.target)} (seed {e.target_seed})",
            _target_class(e),
            _run_count(e),
            e.budget_es_steps,
            sum(run.reached_target for run in e.finished),
            spread([run.path_solved for run in e.finished]).text(),
            spread(_distances(e)).text(3),
            spread(_solved_distances(e)).text(3),
        )
        for e in chosen
    ]
    headers = (
        "target", "genes", "class", "control runs", "ES steps per run", "reached target",
        "curriculum envs solved: mean (sd, min-max, n)",
        "distance closest reached-target: mean (sd, min-max, n)",
        "distance closest solved-target: mean (sd, min-max, n)",
    )  # fmt: skip
    return section(
        title,
        img(
            name,
            "rose plots: targets in red, the control runs' closest reached environments in blue, "
            "their closest solved ones outlined in black",
        ),
        table(headers, rows),
        note(
            "Reached target: on the target and solved it (230 and the far end). Closest reached: the "
            "environment closest to the target on which the run scored at least the reproduction "
            "threshold (the rule by which it moves on; the target itself counts once it scored that "
            "there); closest solved: the closest it solved (230 and the far end). Each is flat ground "
            "if none. A run moves on at the threshold, so it rarely solves an environment before the "
            "target: the paper's tests are on the closest reached, and so are this page's."
        ),
        _distance_classes(chosen, out),
    )


def _distance_classes(chosen: Sequence[Experiment], out: Path) -> str:
    by_class = {
        name: [d for e in chosen if _target_class(e) == name for d in _distances(e)]
        for name in COVERED_CLASSES
    }
    solved = {
        name: [d for e in chosen if _target_class(e) == name for d in _solved_distances(e)]
        for name in COVERED_CLASSES
    }
    name = plots.distances_by_class(list(by_class.items()), out / "distances.png", list(solved.values()))
    rows = [
        (
            name,
            len(values),
            spread(values).text(3),
            one_sample_t(values, 0.0, "greater").text(),
            spread(solved[name]).text(3),
        )
        for name, values in by_class.items()
    ]
    pairs = list(zip(COVERED_CLASSES, COVERED_CLASSES[1:]))
    tests = [
        (f"{higher} greater than {lower}", mann_whitney(by_class[higher], by_class[lower], "greater").text())
        for lower, higher in pairs
    ]
    return "\n".join(
        [
            "<h3>Distances by the target's difficulty class (Figure 7)</h3>",
            img(
                name,
                "distance from each control run's closest reached environment to its target, by class "
                "(boxes and blue points; the closest solved ones as black crosses beside)",
            ),
            table(
                (
                    "class",
                    "distances",
                    "closest reached: mean (sd, min-max, n)",
                    "t-test: reached above 0",
                    "closest solved, beside: mean (sd, min-max, n)",
                ),
                rows,
            ),
            table(("Mann-Whitney U (closest reached)", "result"), tests),
            note(
                "Distance: the paper's normalized distance (E_Max roughness 8, gap 8, stump 3, over "
                "sqrt(5)) from the closest-to-target environment a control run reached to the target (the "
                "paper's \"distance between the closest environment reached by the control and the "
                "POET-generated target\"); the closest solved one's is shown beside and enters no test. "
                "One-sample t-tests against 0 (one-sided, alternative 'greater': the control stays away "
                "from the target); Mann-Whitney U of the harder class's distances against the easier's "
                "(one-sided, alternative 'greater': harder targets stay farther out of reach). Targets "
                "below challenging are in the table above but in no class here; only finished runs count."
            ),
        ]
    )


def page(runs: Sequence[ReportedRun], experiments: Sequence[Experiment], out: Path) -> str:
    """The whole page; its plots are written into ``out`` on the way."""
    sections = [
        _header(runs, experiments),
        _runs(runs),
        _coverage(runs, out),
        _es_alone(experiments, out),
        _direct_path(experiments, out),
    ]
    return document(TITLE, "\n".join(sections))


def write_experiments_report(dbs: Sequence[Path], experiments: Sequence[Path], out: Path) -> Path:
    """Write ``out/index.html`` and its plots for the runs ``dbs`` and the ``experiments``."""
    runs = load_runs(dbs)
    read = [read_experiment(path) for path in experiments]
    output_folder(out)
    with writing_into(out):
        return write_page(out, page(runs, read, out))
