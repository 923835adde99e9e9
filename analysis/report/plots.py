"""The report's figures, drawn with matplotlib's Agg canvas straight to PNG files.

Figures are built as ``Figure`` objects on an explicit ``FigureCanvasAgg`` instead of
through pyplot, so no display, GUI backend or global figure state is ever involved
(a report can be made on a headless server, or twice in one process).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon
from matplotlib.ticker import MaxNLocator

from analysis.report.summary import EnvSummary
from coordinator.algorithm.state import TransferCandidate
from coordinator.storage.reader import LoggedIteration
from protocol.encoding import MAXIMA, SOLVED_SCORE, EnvEncoding
from worker.environment.render import FLAG, GROUND, OBSTACLE, OBSTACLE_EDGE, SKY
from worker.physics.course import FINISH_X, TERRAIN_STEP, Course, build_course

DPI = 100
COURSE_PANELS = 4  # the whole course (93 m) in four rows of some 23 m: each readable, none a strip
COURSE_WIDTH_IN = 11.0
MIN_PANEL_M = 3.0
MAX_ROSES = 36
ROSE_COLUMNS = 6
ROSE_AXES = (
    ("Roughness", "roughness", 0, MAXIMA["roughness"]),
    ("Gap_lower", "gap_width", 0, MAXIMA["gap_width"]),
    ("Gap_upper", "gap_width", 1, MAXIMA["gap_width"]),
    ("Stump_lower", "stump_height", 0, MAXIMA["stump_height"]),
    ("Stump_upper", "stump_height", 1, MAXIMA["stump_height"]),
)
TRANSFER_COLORS = {"direct": "tab:orange", "proposal": "tab:purple"}


def _rgb(color: tuple[int, int, int]) -> tuple[float, float, float]:
    return (color[0] / 255, color[1] / 255, color[2] / 255)


def _save(figure: Figure, path: Path) -> str:
    FigureCanvasAgg(figure)
    figure.savefig(path, dpi=DPI)
    return path.name


def _env_colors(envs: Sequence[EnvSummary]) -> dict[int, str]:
    return {env.env_id: f"C{i % 10}" for i, env in enumerate(envs)}


# ------------------------------------------------------------------ score curves


@dataclass(frozen=True)
class Thresholds:
    """The score levels a run's selection uses: reproduction, and the minimal criterion's band."""

    reproduction: float
    mc_lower: float
    mc_upper: float


def score_figure(envs: Sequence[EnvSummary], thresholds: Thresholds) -> Figure:
    """Every pair's recorded score against iteration, archived pairs dashed, over the run's thresholds."""
    figure = Figure(figsize=(9, 4.5), layout="constrained")
    ax = figure.add_subplot()
    colors = _env_colors(envs)
    ax.axhspan(
        thresholds.mc_lower,
        thresholds.mc_upper,
        color="tab:green",
        alpha=0.1,
        label=f"minimal criterion [{thresholds.mc_lower:g}, {thresholds.mc_upper:g}]",
    )
    ax.axhline(
        thresholds.reproduction,
        color="tab:red",
        linewidth=1.0,
        linestyle="--",
        label=f"reproduction threshold ({thresholds.reproduction:g})",
    )
    ax.axhline(SOLVED_SCORE, color="gray", linewidth=0.8, linestyle=":", label=f"solved ({SOLVED_SCORE:g})")
    for env in envs:
        iterations, scores = zip(*env.scores)
        style = "--" if env.archived is not None else "-"
        marker = "." if len(iterations) < 30 else None
        ax.plot(iterations, scores, style, marker=marker, color=colors[env.env_id], label=f"env {env.env_id}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("score (agent at the start of the iteration)")
    ax.grid(alpha=0.3)
    if len(envs) <= 20:
        ax.legend(fontsize="small", ncols=2, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return figure


def score_curves(envs: Sequence[EnvSummary], thresholds: Thresholds, path: Path) -> str:
    """``score_figure`` as a PNG."""
    return _save(score_figure(envs, thresholds), path)


# ------------------------------------------------------------------ environment tree


def tree_rows(envs: Sequence[EnvSummary]) -> dict[int, int]:
    """Each environment's row: depth-first from the roots, children after their parent."""
    children: dict[int | None, list[int]] = {}
    known = {env.env_id for env in envs}
    for env in envs:
        parent = env.parent_id if env.parent_id in known else None
        children.setdefault(parent, []).append(env.env_id)
    rows: dict[int, int] = {}
    stack = list(reversed(children.get(None, [])))
    while stack:
        env_id = stack.pop()
        rows[env_id] = len(rows)
        stack.extend(reversed(children.get(env_id, [])))
    return rows


def environment_tree(
    envs: Sequence[EnvSummary], transfers: Sequence[TransferCandidate], last_iteration: int, path: Path
) -> str:
    """Lifelines of the environments, parent -> child edges and accepted transfers as arrows."""
    rows = tree_rows(envs)
    figure = Figure(figsize=(10, min(1.8 + 0.32 * len(envs), 120)), layout="constrained")
    ax = figure.add_subplot()
    for env in envs:
        _lifeline(ax, env, rows, last_iteration)
    for transfer in transfers:
        _arrow(
            ax,
            (transfer.iteration, rows[transfer.source_id]),
            (transfer.iteration, rows[transfer.target_id]),
            color=TRANSFER_COLORS[transfer.kind],
            style="--",
            bend=0.35,
        )
    ax.set_yticks(range(len(rows)), [f"env {env_id}" for env_id in rows])
    ax.set_ylim(len(rows) - 0.4, -0.6)
    ax.set_xlim(-0.5, max(last_iteration, 1) + 0.5)
    ax.set_xlabel("iteration")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(handles=_tree_legend(), fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(figure, path)


def _lifeline(ax, env: EnvSummary, rows: dict[int, int], last_iteration: int) -> None:
    row = rows[env.env_id]
    archived = env.archived is not None
    end = env.archived if archived else last_iteration
    color = "0.6" if archived else "tab:blue"
    ax.plot([env.created, end], [row, row], "--" if archived else "-", color=color, linewidth=2.5)
    ax.plot([env.created], [row], "o", color=color, markersize=6)
    if archived:
        ax.plot([end], [row], "x", color="0.3", markersize=8, markeredgewidth=2)
    if env.first_solved is not None:
        ax.plot([env.first_solved], [row], "*", color="gold", markeredgecolor="black", markersize=13)
    if env.parent_id in rows:
        _arrow(ax, (env.created, rows[env.parent_id]), (env.created, row), color="0.25", style="-", bend=0.0)


def _arrow(
    ax, start: tuple[float, float], end: tuple[float, float], color: str, style: str, bend: float
) -> None:
    ax.annotate(
        "",
        xy=end,
        xytext=start,
        arrowprops={
            "arrowstyle": "-|>",
            "color": color,
            "linestyle": style,
            "linewidth": 1.3,
            "shrinkA": 4,
            "shrinkB": 4,
            "connectionstyle": f"arc3,rad={bend}",
        },
    )


def _tree_legend() -> list[Line2D]:
    return [
        Line2D([], [], color="tab:blue", linewidth=2.5, marker="o", label="active pair (created at o)"),
        Line2D(
            [],
            [],
            color="0.6",
            linewidth=2.5,
            linestyle="--",
            marker="x",
            markeredgecolor="0.3",
            label="archived pair (archived at x)",
        ),
        Line2D([], [], color="0.25", marker=">", label="parent -> child"),
        Line2D(
            [],
            [],
            color=TRANSFER_COLORS["direct"],
            linestyle="--",
            marker=">",
            label="accepted direct transfer",
        ),
        Line2D(
            [],
            [],
            color=TRANSFER_COLORS["proposal"],
            linestyle="--",
            marker=">",
            label="accepted proposal transfer",
        ),
        Line2D(
            [],
            [],
            color="gold",
            linestyle="",
            marker="*",
            markeredgecolor="black",
            markersize=12,
            label="first solved",
        ),
    ]


# ------------------------------------------------------------------ rose plots


def _gene_value(encoding: EnvEncoding, gene: str, end: int) -> float:
    if gene == "roughness":
        return encoding.roughness
    interval = getattr(encoding, gene)
    return interval[end] if interval else 0.0


def rose_values(encoding: EnvEncoding) -> np.ndarray:
    """The five Figure 5 vertices of an environment, each divided by its Table 1 maximum."""
    return np.array([_gene_value(encoding, gene, end) / maximum for _, gene, end, maximum in ROSE_AXES])


_ROSE_ANGLES = np.linspace(0.0, 2 * np.pi, len(ROSE_AXES), endpoint=False)


def _rose(ax, encodings: Sequence[EnvEncoding], color: str, alpha: float) -> None:
    """Pentagons of ``encodings`` on one polar axis, filled ``color``."""
    closed = np.append(_ROSE_ANGLES, _ROSE_ANGLES[0])
    for encoding in encodings:
        values = rose_values(encoding)
        ax.fill(closed, np.append(values, values[0]), color=color, alpha=alpha)
        ax.plot(closed, np.append(values, values[0]), color=color, linewidth=1.5)


def _rose_outline(ax, encodings: Sequence[EnvEncoding]) -> None:
    """Pentagons of ``encodings``, dashed black outlines only (drawn over the filled ones)."""
    closed = np.append(_ROSE_ANGLES, _ROSE_ANGLES[0])
    for encoding in encodings:
        values = rose_values(encoding)
        ax.plot(closed, np.append(values, values[0]), color="black", linewidth=1.0, linestyle="--")


def _rose_grid(count: int) -> tuple[Figure, int, int]:
    columns = min(ROSE_COLUMNS, count)
    lines = math.ceil(count / columns)
    return Figure(figsize=(2.3 * columns, 2.5 * lines + 0.4), layout="constrained"), lines, columns


def _rose_axis(figure: Figure, lines: int, columns: int, index: int, title: str):
    ax = figure.add_subplot(lines, columns, index + 1, projection="polar")
    ax.set_ylim(0, 1)
    ax.set_yticks([0.25, 0.5, 0.75, 1.0], [])
    ax.set_xticks(_ROSE_ANGLES, [name for name, *_ in ROSE_AXES], fontsize=6)
    ax.set_title(title, fontsize=8, pad=10)
    return ax


def _rose_key() -> str:
    maxima = ", ".join(f"{name} MAX {maximum:g}" for name, _, _, maximum in ROSE_AXES)
    return f"outer circle: {maxima}"


_TITLE_CHARACTERS_PER_INCH = 15  # at font size 8, with a margin


def _rose_suptitle(figure: Figure, *lines: str) -> None:
    """The roses' key, wrapped to the figure's width: a grid of one rose is 2.3 inches wide."""
    width = int(figure.get_figwidth() * _TITLE_CHARACTERS_PER_INCH)
    figure.suptitle("\n".join(textwrap.fill(line, width) for line in lines), fontsize=8)


def rose_plots(envs: Sequence[EnvSummary], path: Path) -> str:
    """One pentagon per solved environment (the first ``MAX_ROSES`` given), as in Figure 5."""
    shown = envs[:MAX_ROSES]
    figure, lines, columns = _rose_grid(len(shown))
    for i, env in enumerate(shown):
        ax = _rose_axis(
            figure, lines, columns, i, f"env {env.env_id}\n{env.difficulty_class or 'below challenging'}"
        )
        _rose(ax, [env.encoding], "tab:red", 0.35)
    _rose_suptitle(figure, _rose_key())
    return _save(figure, path)


@dataclass(frozen=True)
class ControlRoses:
    """One rose of Figure 6: a POET target, the closest environment each control run reached
    (scored the reproduction threshold), and the closest each solved."""

    title: str
    target: EnvEncoding
    closest: Sequence[EnvEncoding]  # reached
    solved: Sequence[EnvEncoding] = ()


def control_roses(targets: Sequence[ControlRoses], path: Path) -> str:
    """Figure 6: each target in red, each control run's closest reached environment in blue, its
    closest solved one outlined in black."""
    shown = targets[:MAX_ROSES]
    figure, lines, columns = _rose_grid(len(shown))
    for i, target in enumerate(shown):
        ax = _rose_axis(figure, lines, columns, i, target.title)
        _rose(ax, [target.target], "tab:red", 0.3)
        _rose(ax, target.closest, "tab:blue", 0.15)
        _rose_outline(ax, target.solved)
    _rose_suptitle(
        figure,
        "red: POET's target; blue: each control run's closest reached; black outline: its closest solved",
        _rose_key(),
    )
    return _save(figure, path)


# ------------------------------------------------------------------ the paper's comparisons


def _boxes_with_points(ax, groups: Sequence[tuple[str, Sequence[float]]]) -> None:
    """A box per group (median, quartiles, range) with every value drawn over it, jittered."""
    data = [list(values) for _, values in groups]
    positions = list(range(1, len(groups) + 1))
    filled = [(x, values) for x, values in zip(positions, data) if values]
    if filled:
        ax.boxplot(
            [values for _, values in filled],
            positions=[x for x, _ in filled],
            widths=0.5,
            whis=(0, 100),
            medianprops={"color": "tab:red"},
        )
    jitter = np.random.default_rng(0)  # the same picture every time; the offsets carry no data
    for x, values in filled:
        ax.plot(x + jitter.uniform(-0.12, 0.12, len(values)), values, "o", color="tab:blue", alpha=0.6)
    ax.set_xticks(positions, [label for label, _ in groups], fontsize=8)
    ax.set_xlim(0.4, len(groups) + 0.6)
    ax.grid(axis="y", alpha=0.3)


def es_alone_scores(targets: Sequence[tuple[str, Sequence[float], float | None]], path: Path) -> str:
    """Figure 3/4: per target, the ES-alone runs' final scores (box and points) and POET's score."""
    figure = Figure(figsize=(max(4.0, 1.6 * len(targets) + 2.0), 4.2), layout="constrained")
    ax = figure.add_subplot()
    _boxes_with_points(ax, [(label, scores) for label, scores, _ in targets])
    for x, (_, _, poet) in enumerate(targets, start=1):
        if poet is not None:
            ax.plot([x], [poet], "D", color="tab:red", markersize=8)
    ax.axhline(SOLVED_SCORE, color="gray", linewidth=0.8, linestyle=":")
    ax.set_ylabel("score")
    ax.legend(handles=_score_legend(), fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(figure, path)


def _score_legend() -> list[Line2D]:
    return [
        Line2D([], [], color="tab:blue", marker="o", linestyle="", label="ES alone (final score)"),
        Line2D([], [], color="tab:red", marker="D", linestyle="", label="POET's agent"),
        Line2D([], [], color="gray", linestyle=":", label=f"solved ({SOLVED_SCORE:g})"),
    ]


def distances_by_class(
    groups: Sequence[tuple[str, Sequence[float]]], path: Path, solved: Sequence[Sequence[float]] = ()
) -> str:
    """Figure 7: the direct-path control's distances to its targets (closest reached), by the target's
    class; ``solved``, per group, the closest solved ones' distances, drawn beside as crosses."""
    figure = Figure(figsize=(6.5, 4.0), layout="constrained")
    ax = figure.add_subplot()
    _boxes_with_points(ax, groups)
    for x, values in enumerate(solved, start=1):
        ax.plot([x + 0.32] * len(values), values, "x", color="black", alpha=0.7)
    ax.set_ylabel("normalized distance to target\n(points: closest reached; x: closest solved)", fontsize=9)
    ax.set_ylim(bottom=0)
    return _save(figure, path)


def class_percentages(
    groups: Sequence[tuple[str, Sequence[Sequence[float]]]], classes: Sequence[str], path: Path
) -> str:
    """Figure 10: per class, each group's mean share of its runs' solved environments (bars, runs' range)."""
    figure = Figure(figsize=(7.5, 4.0), layout="constrained")
    ax = figure.add_subplot()
    width = 0.8 / max(len(groups), 1)
    for i, (label, runs) in enumerate(groups):
        if not runs:
            continue
        shares = np.array(runs, dtype=float)
        mean = shares.mean(axis=0)
        errors = [mean - shares.min(axis=0), shares.max(axis=0) - mean]
        x = np.arange(len(classes)) + (i - (len(groups) - 1) / 2) * width
        ax.bar(x, mean, width, yerr=errors, capsize=4, color=f"C{i}", label=f"{label} ({len(runs)} runs)")
    ax.set_xticks(np.arange(len(classes)), classes, fontsize=8)
    ax.set_ylabel("% of the run's solved environments")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    if ax.get_legend_handles_labels()[1]:  # no group with runs: no bars, nothing to name
        ax.legend(fontsize="small")
    return _save(figure, path)


# ------------------------------------------------------------------ courses


def _panel_heights(course: Course, spans: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Each panel's (bottom, top) in metres: its ground and obstacles, with room for the walker."""
    limits = []
    for left, right in spans:
        heights = [y for x, y in course.ground if left - TERRAIN_STEP <= x <= right + TERRAIN_STEP]
        for shape in course.shapes:
            xs = [x for x, _ in shape.vertices]
            if shape.kind != "ground" and max(xs) >= left and min(xs) <= right:
                heights += [y for _, y in shape.vertices]
        bottom, top = min(heights) - 0.5, max(heights) + 2.0
        limits.append((bottom, max(top, bottom + MIN_PANEL_M)))
    return limits


def course_figure(encoding: EnvEncoding, seed: int) -> Figure:
    """The whole course, in ``COURSE_PANELS`` stacked panels drawn at one scale (metres square)."""
    course = build_course(encoding, seed)
    length = course.ground[-1][0]
    width = length / COURSE_PANELS
    spans = [(i * width, (i + 1) * width) for i in range(COURSE_PANELS)]
    limits = _panel_heights(course, spans)
    ratios = [top - bottom for bottom, top in limits]
    inches = COURSE_WIDTH_IN * sum(ratios) / width + 0.45 * COURSE_PANELS
    figure = Figure(figsize=(COURSE_WIDTH_IN, inches), layout="constrained")
    axes = figure.subplots(COURSE_PANELS, 1, gridspec_kw={"height_ratios": ratios})
    xs, ys = zip(*course.ground)
    obstacles = [shape.vertices for shape in course.shapes if shape.kind != "ground"]
    for ax, (left, right), (bottom, top) in zip(axes, spans, limits):
        ax.set_facecolor(_rgb(SKY))
        ax.fill_between(xs, ys, bottom - 1.0, color=_rgb(GROUND))
        for vertices in obstacles:
            ax.add_patch(Polygon(vertices, facecolor=_rgb(OBSTACLE), edgecolor=_rgb(OBSTACLE_EDGE)))
        if left <= FINISH_X <= right:
            ax.axvline(FINISH_X, color=_rgb(FLAG), linewidth=1.5)
            ax.text(FINISH_X, top, " finish", color=_rgb(FLAG), va="top", fontsize=7)
        ax.set_xlim(left, right)
        ax.set_ylim(bottom, top)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    axes[-1].set_xlabel("metres", fontsize=7)
    return figure


def course_picture(env: EnvSummary, path: Path) -> str:
    """``course_figure`` of an environment as a PNG."""
    return _save(course_figure(env.encoding, env.seed), path)


# ------------------------------------------------------------------ throughput


def throughput(log: Sequence[LoggedIteration], path: Path) -> str:
    """Environment steps per second and connected worker processes, per iteration."""
    figure = Figure(figsize=(9, 3.2), layout="constrained")
    ax = figure.add_subplot()
    iterations = [row.iteration for row in log]
    rates = [row.env_steps / row.seconds if row.seconds > 0 else 0.0 for row in log]
    ax.plot(iterations, rates, ".-", color="tab:green", label="environment steps / s")
    ax.set_xlabel("iteration")
    ax.set_ylabel("environment steps / s")
    ax.grid(alpha=0.3)
    processes = ax.twinx()
    processes.step(iterations, [row.processes for row in log], where="mid", color="0.4", label="processes")
    processes.set_ylabel("worker processes")
    processes.set_ylim(bottom=0)
    processes.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(bottom=0)
    figure.legend(loc="outside upper center", ncols=2, fontsize="small")
    return _save(figure, path)
