"""``poet report``: one HTML page with PNG plots about what a run found.

The page (``index.html``) and its images sit in one folder and link each other by
relative names, with the style inline and no scripts, so the folder opens in any
browser from disk, can be copied or archived whole, and needs no server.  All text
taken from the database is HTML-escaped.  The data is read in one read-only
snapshot (see ``analysis.run``), so a report of a running run is a consistent
picture of its last committed iteration and never holds up the coordinator.

Sections: run summary; score curves of every pair; the environment tree (lifelines,
parent -> child edges, accepted transfers, archived pairs); rose plots of the solved
environments (paper Figure 5); Table 2 difficulty classes; transfer statistics
(§4.3); every environment with a picture of the start of its course; config and
throughput.
"""

from __future__ import annotations

import html
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

from analysis import plots
from analysis.run import AnalysisError, read_run
from analysis.summary import EnvSummary, RunSummary, difficulty_counts, genes_text, summarize
from coordinator.environments import DIFFICULTY_CLASSES
from protocol.encoding import SOLVED_SCORE

STYLE = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; } td, th { padding: 2px 8px; border: 1px solid #ddd; }
th { background: #f3f3f3; text-align: left; } td.n { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; } p.note { color: #555; }
"""
SOLVED_MEANING = f"reached the far end with a score of at least {SOLVED_SCORE:g} at some recorded iteration"


def _e(value: object) -> str:
    return html.escape(str(value))


def _number(value: float | int | None, digits: int = 1) -> str:
    if value is None:
        return "-"
    return f"{value:,}" if isinstance(value, int) else f"{value:,.{digits}f}"


class Markup(str):
    """HTML made here (an image tag), placed in a table cell unescaped."""


def _table(headers: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(_cell(value) for value in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cell(value: object) -> str:
    if isinstance(value, Markup):
        return f"<td>{value}</td>"
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    return f'<td class="n">{_e(_number(value))}</td>' if numeric else f"<td>{_e(value)}</td>"


def _img(name: str, alt: str) -> Markup:
    return Markup(f'<img src="{_e(name)}" alt="{_e(alt)}">')


def _note(text: str) -> str:
    return f'<p class="note">{_e(text)}</p>'


def _section(title: str, *parts: str) -> str:
    return f"<h2>{_e(title)}</h2>\n" + "\n".join(parts)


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
    return f"<h1>POET run report: {_e(run.db.name)}</h1>\n" + _note(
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
    return _section("Summary", _table(("", "count"), rows), _note(f"Solved: {SOLVED_MEANING}."))


def _scores(run: RunSummary, out: Path) -> str:
    scored = [env for env in run.environments if env.scores]
    if not scored:
        return _section("Score curves", _note("No scores recorded yet."))
    name = plots.score_curves(scored, out / "scores.png")
    return _section(
        "Score curves",
        _img(name, "score of every pair against iteration"),
        _note("Each pair's score is that of its agent at the start of the iteration; archived pairs dashed."),
    )


def _tree(run: RunSummary, out: Path) -> str:
    if not run.environments:
        return _section("Environment tree", _note("No environment recorded yet."))
    name = plots.environment_tree(
        run.environments, run.accepted_transfers, run.iteration or 0, out / "tree.png"
    )
    return _section(
        "Environment tree",
        _img(name, "environment tree with transfers"),
        _note(
            "Each row is one environment's lifetime; a solid arrow runs from a parent to the child "
            "created from it, a dashed arrow from the source to the target of an accepted transfer."
        ),
    )


def _roses(run: RunSummary, out: Path) -> str:
    solved = sorted(run.solved, key=lambda env: (-env.difficulty, env.env_id))
    if not solved:
        return _section(
            "Solved environments (Figure 5)", _note(f"No environment solved yet ({SOLVED_MEANING}).")
        )
    name = plots.rose_plots(solved, out / "roses.png")
    shown = min(len(solved), plots.MAX_ROSES)
    return _section(
        "Solved environments (Figure 5)",
        _img(name, "rose plots of the solved environments"),
        _note(
            f"{shown} of {len(solved)} solved environments, most difficult first. Vertices: roughness, gap "
            "width lower/upper, stump height lower/upper, each divided by its Table 1 maximum."
        ),
    )


def _difficulty(run: RunSummary) -> str:
    solved, everything = difficulty_counts(run.solved), difficulty_counts(run.environments)
    names = {None: "below challenging", **{c: c for c in DIFFICULTY_CLASSES if c}}
    rows = [(names[c], solved[c], everything[c]) for c in reversed(DIFFICULTY_CLASSES)]
    return _section(
        "Difficulty (Table 2)",
        _table(("class", "solved", "all environments"), rows),
        _note(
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
    return _section(
        "Transfers (§4.3)",
        _table(("", "count"), rows),
        _note(
            "A replacement attempt tries every other active agent and its one-step ES proposal on a target; "
            "it succeeds when the best of them beats the target's own agent."
        ),
    )


def _environments(run: RunSummary, out: Path) -> str:
    if not run.environments:
        return _section("Environments", _note("No environment recorded yet."))
    rows = [_environment_row(env, out) for env in run.environments]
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
        f"first {plots.COURSE_SAMPLE_M:g} m of the course",
    )
    return _section("Environments", _table(headers, rows))


def _environment_row(env: EnvSummary, out: Path) -> tuple[object, ...]:
    picture = plots.course_sample(env, out / f"course-{env.env_id}.png")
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
        _img(picture, f"course of env {env.env_id}"),
    )


def _config(run: RunSummary, out: Path) -> str:
    # Settings shown exactly as stored (0.9999 is not 1.0), not as rounded table numbers.
    config = _table(("setting", "value"), sorted((key, str(value)) for key, value in run.config.items()))
    if not run.log:
        return _section("Config and throughput", config, _note("No iteration timed yet."))
    seconds = sum(row["seconds"] for row in run.log)
    episodes = sum(row["episodes"] for row in run.log)
    steps = sum(row["env_steps"] for row in run.log)
    rows = [
        ("iterations timed", len(run.log)),
        ("seconds in iterations", seconds),
        ("episodes", episodes),
        ("environment steps", steps),
        ("episodes / s", episodes / seconds if seconds else 0.0),
        ("environment steps / s", steps / seconds if seconds else 0.0),
        ("worker processes (last iteration)", run.log[-1]["processes"]),
    ]
    name = plots.throughput(run.log, out / "throughput.png")
    return _section(
        "Config and throughput", config, _table(("", "value"), rows), _img(name, "throughput per iteration")
    )


def page(run: RunSummary, out: Path) -> str:
    """The whole page; the plots it links are written into ``out`` on the way."""
    sections = [
        _header(run),
        _summary(run),
        _scores(run, out),
        _tree(run, out),
        _roses(run, out),
        _difficulty(run),
        _transfers(run),
        _environments(run, out),
        _config(run, out),
    ]
    body = "\n".join(sections)
    return (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>POET run report: {_e(run.db.name)}</title>\n<style>{STYLE}</style>\n</head>\n"
        f"<body>\n{body}\n</body>\n</html>\n"
    )


def _output_folder(out: Path) -> Path:
    if out.exists() and not out.is_dir():
        raise AnalysisError(f"{out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise AnalysisError(f"{out}: cannot create the folder ({error.strerror or error})") from None
    return out


def write_report(db: Path, out: Path) -> Path:
    """Write ``out/index.html`` and its plots for the run ``db``; returns the page's path."""
    with read_run(db) as store:
        run = summarize(store)
    _output_folder(out)
    index = out / "index.html"
    try:
        index.write_text(page(run, out), encoding="utf-8")
    except OSError as error:
        raise AnalysisError(f"{out}: cannot write the report ({error.strerror or error})") from None
    return index
