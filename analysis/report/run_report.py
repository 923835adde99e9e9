"""``poet report``: one HTML page with PNG plots about what a run found.

The page (``index.html``) and its images sit in one folder and link each other by
relative names, with the style inline and no scripts, so the folder opens in any
browser from disk, can be copied or archived whole, and needs no server.  All text
taken from the database is HTML-escaped.  The data is read in one read-only
snapshot (``coordinator.storage.reader``), so a report of a running run is a consistent
picture of its last committed iteration and never holds up the coordinator.

Sections: run summary; score curves of every pair over the reproduction threshold
and the minimal criterion's band; the environment tree (lifelines, parent -> child
edges, accepted transfers, archived pairs); rose plots of the solved environments
(paper Figure 5); the solved environments' agents walking their courses (animated
GIFs) and their scores on an eval suite (``analysis.evaluation.evaluate``); Table 2 difficulty
classes; transfer statistics (§4.3); every environment, and a picture of each whole
course; config and throughput.

Walks and evaluations are of the solved pairs' latest agents, most difficult first,
at most ``max_solved`` of them, with the run's episode limit; they are the report's
slow part (a few seconds per agent).
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from analysis.evaluation.evaluate import Evaluation, SuiteTestSummary, evaluate, write_csv
from analysis.evaluation.suites import rule
from analysis.report import plots
from analysis.report.html_parts import Markup, document, escape, img, note, section, table
from analysis.report.summary import EnvSummary, RunSummary, difficulty_counts, genes_text, summarize
from analysis.run import AnalysisError
from analysis.video.render import Walk, render
from coordinator.algorithm.environments import DIFFICULTY_CLASSES
from coordinator.storage.reader import Agent, RunReader
from protocol.encoding import SOLVED_SCORE

WALK_EVERY = 4  # a walk's frames: one every 4 steps (12.5 a second of the walker's 50)
SOLVED_MEANING = f"reached the far end with a score of at least {SOLVED_SCORE:g} at some recorded iteration"


# ------------------------------------------------------------------ sections


def _header(run: RunSummary) -> str:
    progress = (
        "no iteration committed yet" if run.iteration is None else f"last committed iteration {run.iteration}"
    )
    state = (
        f"coordinator running (live update {time.strftime('%H:%M:%S UTC', time.gmtime(run.live_updated_at))})"
        if run.live_updated_at is not None
        else "coordinator not running"
    )
    made = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    return f"<h1>POET run report: {escape(run.db.name)}</h1>\n" + note(
        f"{run.db}: {progress}; {state}; made {made}."
    )


def _summary(run: RunSummary) -> str:
    envs = run.environments
    archived = sum(1 for env in envs if env.archived is not None)
    fates = ", ".join(f"{n} {fate}" for fate, n in sorted(run.fates.items())) or "none yet"
    rows = [
        ("environments", len(envs)),
        ("active", len(envs) - archived),
        ("archived", archived),
        ("solved", len(run.solved)),
        ("children considered", sum(run.fates.values())),
        ("children by fate", fates),
    ]
    return section("Summary", table(("", "count"), rows), note(f"Solved: {SOLVED_MEANING}."))


def thresholds(run: RunSummary) -> plots.Thresholds:
    """The run's reproduction threshold and minimal criterion, as configured."""
    config = run.config
    return plots.Thresholds(config["repro_threshold"], config["mc_lower"], config["mc_upper"])


def _scores(run: RunSummary, out: Path) -> str:
    scored = [env for env in run.environments if env.scores]
    if not scored:
        return section("Score curves", note("No scores recorded yet."))
    levels = thresholds(run)
    name = plots.score_curves(scored, levels, out / "scores.png")
    return section(
        "Score curves",
        img(name, "score of every pair against iteration"),
        note(
            "Each pair's score is that of its agent at the start of the iteration; archived pairs dashed. "
            f"Dashed red: the reproduction threshold ({levels.reproduction:g}), the score a pair needs to "
            f"reproduce; shaded green: the minimal criterion [{levels.mc_lower:g}, {levels.mc_upper:g}] "
            f"a child must meet; dotted: solved ({SOLVED_SCORE:g}, at the far end)."
        ),
    )


def _tree(run: RunSummary, out: Path) -> str:
    if not run.environments:
        return section("Environment tree", note("No environment recorded yet."))
    name = plots.environment_tree(
        run.environments, run.accepted_transfers, run.iteration or 0, out / "tree.png"
    )
    return section(
        "Environment tree",
        img(name, "environment tree with transfers"),
        note(
            "Each row is one environment's lifetime; a solid arrow runs from a parent to the child "
            "created from it, a dashed arrow from the source to the target of an accepted transfer."
        ),
    )


def _roses(run: RunSummary, out: Path) -> str:
    solved = sorted(run.solved, key=lambda env: (-env.difficulty, env.env_id))
    if not solved:
        return section(
            "Solved environments (Figure 5)", note(f"No environment solved yet ({SOLVED_MEANING}).")
        )
    name = plots.rose_plots(solved, out / "roses.png")
    shown = min(len(solved), plots.MAX_ROSES)
    return section(
        "Solved environments (Figure 5)",
        img(name, "rose plots of the solved environments"),
        note(
            f"{shown} of {len(solved)} solved environments, most difficult first. Vertices: roughness, gap "
            "width lower/upper, stump height lower/upper, each divided by its Table 1 maximum."
        ),
    )


def _difficulty(run: RunSummary) -> str:
    solved, everything = difficulty_counts(run.solved), difficulty_counts(run.environments)
    names = {None: "below challenging", **{c: c for c in DIFFICULTY_CLASSES if c}}
    rows = [(names[c], solved[c], everything[c]) for c in reversed(DIFFICULTY_CLASSES)]
    return section(
        "Difficulty (Table 2)",
        table(("class", "solved", "all environments"), rows),
        note(
            "Conditions: top of the stump height range >= 2.4, top of the gap width range >= 6.0, "
            "roughness >= 4.5; challenging meets one, very challenging two, extremely challenging all three."
        ),
    )


def _percent(part: int, whole: int) -> str:
    return f"{part:,} ({100.0 * part / whole:.1f}%)" if whole else "0"


def _transfers(run: RunSummary) -> str:
    t = run.transfers
    kinds = ("direct", "proposal")
    rows = [
        ("replacement attempts (a target's incoming round)", f"{t.replacement_attempts:,}"),
        ("successful replacements", _percent(t.replacements, t.replacement_attempts)),
        *[
            (f"successful by a {kind} transfer", _percent(t.accepted_by_kind.get(kind, 0), t.replacements))
            for kind in kinds
        ],
        *[(f"{kind} candidates evaluated", f"{t.candidates_by_kind.get(kind, 0):,}") for kind in kinds],
        ("children tested with every active agent (parent agent passed the MC)", f"{t.child_tests:,}"),
        ("children admitted with the best tested agent", _percent(t.children_given_an_agent, t.child_tests)),
        (
            "admitted children whose agent came from another environment than the parent",
            _percent(t.children_agent_from_other_env, t.children_given_an_agent),
        ),
    ]
    return section(
        "Transfers (§4.3)",
        table(("", "count"), rows),
        note(
            "A replacement attempt tries every other active agent and its one-step ES proposal on a target; "
            "it succeeds when the best of them beats the target's own agent."
        ),
    )


def _environments(run: RunSummary) -> str:
    if not run.environments:
        return section("Environments", note("No environment recorded yet."))
    rows = [_environment_row(env) for env in run.environments]
    headers = (
        "env",
        "parent",
        "created",
        "archived",
        "genes",
        "difficulty",
        "latest score",
        "best score",
        "first solved",
        "course",
    )
    return section("Environments", table(headers, rows))


def _environment_row(env: EnvSummary) -> tuple[object, ...]:
    return (
        env.env_id,
        "-" if env.parent_id is None else env.parent_id,
        env.created,
        "-" if env.archived is None else env.archived,
        f"{genes_text(env.encoding)} (seed {env.seed})",
        env.difficulty_class or "-",
        env.latest_score,
        env.best_score,
        "-" if env.first_solved is None else env.first_solved,
        Markup(f'<a href="#course-{env.env_id}">picture</a>'),
    )


def _courses(run: RunSummary, out: Path) -> str:
    if not run.environments:
        return ""
    parts = [
        note(
            f"Each course whole, in {plots.COURSE_PANELS} rows from the start (top left) to the far end, "
            "in metres at one scale; the red line is the finish."
        )
    ]
    for env in run.environments:
        picture = plots.course_picture(env, out / f"course-{env.env_id}.png")
        title = f"env {env.env_id}: {genes_text(env.encoding)} (seed {env.seed})"
        picture_tag = img(picture, f"course of env {env.env_id}")
        parts.append(f'<h3 id="course-{env.env_id}">{escape(title)}</h3>\n{picture_tag}')
    return section("Courses", *parts)


def _walks(solved: Sequence[SolvedAgent], shown: str) -> str:
    if not solved:
        return ""
    cells = "".join(
        f'<figure class="walk">{img(agent.gif, f"env {agent.env.env_id} walking")}<figcaption>'
        f"{escape(_walk_caption(agent))}</figcaption></figure>"
        for agent in solved
    )
    explanation = note(
        f"{shown}: each latest agent's episode on its own course, a frame every {WALK_EVERY} steps, in real "
        "time."
    )
    return section("Solved environments walking", explanation, f'<div class="walks">{cells}</div>')


def _walk_caption(agent: SolvedAgent) -> str:
    walk = agent.walk
    end = "reached the end" if walk.reached_end else "did not reach the end"
    level = agent.env.difficulty_class or "below challenging"
    return f"env {agent.env.env_id} ({level}): score {walk.score:.1f}, {walk.steps} steps, {end}"


def _evaluation(solved: Sequence[SolvedAgent], shown: str, csv_name: str | None) -> str:
    evaluated = [agent for agent in solved if agent.evaluation is not None]
    if not evaluated:
        return ""
    first = evaluated[0].evaluation
    summaries = [agent.evaluation.summaries() for agent in evaluated]
    headers = ("test", "group", *(f"env {agent.env.env_id}" for agent in evaluated))
    rows = [
        (test.test.name, test.test.group, *(_eval_cell(agent_tests[i]) for agent_tests in summaries))
        for i, test in enumerate(summaries[0])
    ]
    seeds = "seed 0" if first.seeds == 1 else f"seeds 0-{first.seeds - 1}"
    limit = first.episodes[0].max_steps
    explanation = note(
        f"{shown}: each latest agent's mean score on every test of the suite {first.suite!r} ({seeds}; "
        f"episodes of at most {limit} steps, the run's limit); * every episode solved the test "
        f"({rule(first.suite).text}), (k/n): k of n episodes did."
    )
    link = f'<p><a href="{escape(csv_name)}">every episode as CSV</a></p>' if csv_name else ""
    return section("Solved environments on the eval suite", explanation, table(headers, rows), link)


def _eval_cell(summary: SuiteTestSummary) -> str:
    n = len(summary.episodes)
    mark = " *" if summary.solved == n else (f" ({summary.solved}/{n})" if summary.solved else "")
    return f"{summary.mean:,.1f}{mark}"


def _config(run: RunSummary, out: Path) -> str:
    # Settings shown exactly as stored (0.9999 is not 1.0), not as rounded table numbers.
    config = table(("setting", "value"), sorted((key, str(value)) for key, value in run.config.items()))
    if not run.log:
        return section("Config and throughput", config, note("No iteration timed yet."))
    seconds = sum(row.seconds for row in run.log)
    episodes = sum(row.episodes for row in run.log)
    steps = sum(row.env_steps for row in run.log)
    rows = [
        ("iterations timed", len(run.log)),
        ("seconds in iterations", seconds),
        ("episodes", episodes),
        ("environment steps", steps),
        ("episodes / s", episodes / seconds if seconds else 0.0),
        ("environment steps / s", steps / seconds if seconds else 0.0),
        ("worker processes (last iteration)", run.log[-1].processes),
    ]
    name = plots.throughput(run.log, out / "throughput.png")
    return section(
        "Config and throughput", config, table(("", "value"), rows), img(name, "throughput per iteration")
    )


def page(run: RunSummary, out: Path, solved: Sequence[SolvedAgent] = (), eval_csv: str | None = None) -> str:
    """The whole page; the plots it links are written into ``out`` on the way.

    ``solved`` are the solved pairs shown walking and evaluated (``solved_agents``).
    """
    shown = f"{len(solved)} of {len(run.solved)} solved environments, most difficult first"
    sections = [
        _header(run),
        _summary(run),
        _scores(run, out),
        _tree(run, out),
        _roses(run, out),
        _walks(solved, shown),
        _evaluation(solved, shown, eval_csv),
        _difficulty(run),
        _transfers(run),
        _environments(run),
        _courses(run, out),
        _config(run, out),
    ]
    return document(f"POET run report: {run.db.name}", "\n".join(sections))


def output_folder(out: Path) -> Path:
    """``out``, made if missing, once a file can be written in it (else why not, in one line)."""
    if out.exists() and not out.is_dir():
        raise AnalysisError(f"{out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise AnalysisError(f"{out}: cannot create the folder ({error.strerror or error})") from None
    try:  # a try, not os.access: that answers yes to root, and knows nothing of some file systems
        descriptor, probe = tempfile.mkstemp(prefix=".poet-report.", suffix=".tmp", dir=out)
    except OSError as error:
        raise AnalysisError(f"{out}: cannot write ({error.strerror or error})") from None
    os.close(descriptor)
    os.unlink(probe)
    return out


@contextmanager
def writing_into(out: Path) -> Iterator[None]:
    """A file of the report that cannot be written (one already there and read-only, a full disk):
    one line naming it."""
    try:
        yield
    except OSError as error:
        raise AnalysisError(f"{error.filename or out}: cannot write ({error.strerror or error})") from None


@dataclass(frozen=True)
class SolvedAgent:
    """A solved pair's latest agent, walking its course (``gif``) and on the eval suite."""

    env: EnvSummary
    walk: Walk
    gif: str
    evaluation: Evaluation | None


def most_difficult_solved(run: RunSummary, limit: int) -> list[EnvSummary]:
    """The solved environments in the order the report shows them: most difficult first."""
    return sorted(run.solved, key=lambda env: (-env.difficulty, env.env_id))[:limit]


def solved_agents(
    agents: Sequence[Agent], envs: Sequence[EnvSummary], out: Path, eval_suite: str | None, eval_seeds: int
) -> list[SolvedAgent]:
    """Walk each agent to a GIF in ``out`` and score it on ``eval_suite`` (None: no evaluation)."""
    evaluations = (
        evaluate(agents, eval_suite, eval_seeds, agents[0].max_steps)
        if eval_suite and agents
        else [None] * len(agents)
    )
    solved = []
    for agent, env, evaluation in zip(agents, envs, evaluations):
        gif = f"walk-{env.env_id}.gif"
        walk = render(agent, out / gif, every=WALK_EVERY)
        solved.append(SolvedAgent(env, walk, gif, evaluation))
    return solved


def write_report(db: Path, out: Path, eval_suite: str | None, eval_seeds: int, max_solved: int) -> Path:
    """Write ``out/index.html`` and its plots for the run ``db``; returns the page's path.

    ``eval_suite`` None evaluates nothing; ``max_solved`` caps the solved pairs shown walking and evaluated.
    """
    with RunReader.open(db) as reader:
        run = summarize(reader)
        chosen = most_difficult_solved(run, max_solved)
        agents = [reader.agent(env.env_id) for env in chosen]
    output_folder(out)
    solved = solved_agents(agents, chosen, out, eval_suite, eval_seeds)
    eval_csv = None
    with writing_into(out):
        if any(agent.evaluation is not None for agent in solved):
            eval_csv = "eval.csv"
            write_csv([agent.evaluation for agent in solved], out / eval_csv)
        return write_page(out, page(run, out, solved, eval_csv))


def write_page(out: Path, text: str) -> Path:
    """``text`` as ``out/index.html``; the page's path (called within ``writing_into``)."""
    index = out / "index.html"
    index.write_text(text, encoding="utf-8")
    return index
