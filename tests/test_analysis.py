"""``poet report``, ``poet render`` and ``poet export`` on a small real run.

One run per module (coordinator and 2 local workers, short episodes, thresholds low
enough that children are admitted, pairs archived and transfers accepted).  While it
is still going, a report and an export are made from its database; the finished run
is then reported, rendered and exported, and the exported agent is run with the
loader snippet documented in ``analysis.export``.
"""

from __future__ import annotations

import html
import importlib.util
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urljoin, urlparse

import gymnasium as gym
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from paper_inputs import ControlRunRow, write_experiment
from PIL import Image, ImageSequence
from poet_command import csv_rows, poet
from small_run import copy_run
from test_experiments import _staged_run

from analysis.cli import parser
from analysis.evaluation import suites
from analysis.export import load_agent, loader_snippet
from analysis.report import plots
from analysis.report import run_report as report_module
from analysis.report.summary import EnvSummary, summarize
from analysis.video import render as render_module
from analysis.video.render import expected_frames
from coordinator.config import PoetConfig
from coordinator.storage import RunStore
from coordinator.storage.reader import RunReader
from poet_zenoh.testing import free_endpoint
from protocol.encoding import EnvEncoding
from worker.physics.course import build_course
from worker.rollouts.policy import BatchedPolicy
from worker.rollouts.rollout import rollout

LIVE_AFTER_ITERATION = 3
SMALL_RUN = [
    "--iterations", "7", "--population", "8", "--max-steps", "60", "--capacity", "3",
    "--max-children", "6", "--max-admitted", "2", "--repro-threshold", "-200",
    "--mc-lower", "-2.15", "--mc-upper", "50", "--mutate-interval", "2", "--transfer-interval", "2",
    "--noise-size", "262144", "--seed", "3", "--snapshot-interval", "3",
]  # fmt: skip


@dataclass
class Run:
    """The finished run's database, and what was made from it while it was running."""

    root: Path
    db: Path
    live_report: Path
    live_agent: Path


def _start_coordinator(db: Path, cache: Path) -> subprocess.Popen:
    command = [
        sys.executable, "-m", "coordinator", "--db", str(db), "--listen", free_endpoint(),
        "--local-workers", "2", "--namespace", f"poet/test-analysis-{os.getpid()}", *SMALL_RUN,
    ]  # fmt: skip
    env = {**os.environ, "POET_CACHE_DIR": str(cache)}
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _read_until_iteration(proc: subprocess.Popen, iteration: int) -> list[str]:
    """Coordinator output up to its progress line for ``iteration`` (printed after the commit)."""
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith(f"iteration {iteration} |"):
            return lines
    tail = "".join(lines)[-3000:]
    pytest.fail(f"coordinator ended before iteration {iteration}:\n{tail}")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    root = tmp_path_factory.mktemp("analysis")
    db = root / "run.sqlite"
    proc = _start_coordinator(db, root / "cache")
    try:
        output = _read_until_iteration(proc, LIVE_AFTER_ITERATION)
        made = Run(root, db, root / "live-report", root / "live-agent.npz")
        assert poet("report", "--db", db, "--out", made.live_report)[0] == 0
        code, _, err = poet(
            "export", "--db", db, "--env", 0, "--iteration", LIVE_AFTER_ITERATION, "--out", made.live_agent
        )
        assert code == 0, err
        rest, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, ("".join(output) + rest)[-3000:]
    return made


class _Images(HTMLParser):
    """The page's image sources and link targets, as written in its HTML."""

    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []
        self.links: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "img":
            self.sources.append(dict(attrs)["src"])
        elif tag == "a" and dict(attrs).get("href"):
            self.links.append(dict(attrs)["href"])


def image_sources(page: str) -> list[str]:
    parser = _Images()
    parser.feed(page)
    return parser.sources


def link_targets(page: str) -> list[str]:
    parser = _Images()
    parser.feed(page)
    return parser.links


def assert_real_png(path: Path) -> None:
    """``path`` decodes as a PNG with more than a few colours (not a blank canvas)."""
    with Image.open(path) as image:
        assert image.format == "PNG", path
        colours = image.convert("RGB").getcolors(maxcolors=1 << 24)
    assert len(colours) > 8, f"{path.name}: only {len(colours)} colours"


def _query(db: Path, sql: str, *params: object) -> list[tuple]:
    with RunReader.open(db) as run:
        return [tuple(row) for row in run.store.db.execute(sql, params).fetchall()]


def _last_snapshot(db: Path) -> tuple[int, int, float, int]:
    """(env_id, iteration, recorded score, steps) of the latest snapshot with the lowest env id."""
    return _query(
        db,
        "SELECT s.env_id, s.iteration, c.score, c.steps FROM snapshots s JOIN scores c "
        "ON c.env_id = s.env_id AND c.iteration = s.iteration ORDER BY s.iteration DESC, s.env_id LIMIT 1",
    )[0]


# ------------------------------------------------------------------ status


def test_status_shows_each_environments_parent_and_a_dash_for_none(run: Run) -> None:
    code, out, err = poet("status", "--db", run.db)
    assert code == 0, err
    shown = {int(m[1]): m[2] for m in re.finditer(r"^ +(\d+) .* parent (\S+) created ", out, re.MULTILINE)}
    parents = _query(run.db, "SELECT env_id, parent_id FROM environments")
    assert shown == {env_id: "-" if parent is None else str(parent) for env_id, parent in parents}
    assert shown[0] == "-"


def test_status_counts_transfers_as_the_paper_does(tmp_path: Path) -> None:
    """The staged run's transfer rounds onto a pair (child tests are not counted): at 3 onto env 0,
    at 5 onto envs 2 and 1, at 6 onto env 1, each successful (1 direct candidate accepted at 3, 5 and
    6, 1 proposal at 5); and one more here, at 7 onto env 3, whose 2 candidates are both refused.
    5 replacement attempts, 4 successful (80.0%), 3 direct and 1 proposal; 7 candidates evaluated."""
    db = _staged_run(tmp_path / "run.sqlite")
    store = RunStore.open(db)
    refused = {"child": None, "score": 0.0, "target_score": 1.0, "accepted": 0}
    store.db["transfers"].insert_all(
        [
            {"iteration": 7, "attempt": 9, "source_id": 0, "target_id": 3, "kind": "direct", **refused},
            {"iteration": 7, "attempt": 10, "source_id": 1, "target_id": 3, "kind": "proposal", **refused},
        ]
    )
    store.close()
    code, out, err = poet("status", "--db", db)
    assert code == 0, err
    assert (
        "transfers: 5 replacement attempts, 4 successful (80.0%): 3 by a direct transfer, 1 by a proposal "
        "transfer; 7 candidates evaluated\n"
    ) in out
    code, out, err = poet("status", "--db", db, "--json")
    assert json.loads(out)["transfers"] == {
        "replacement_attempts": 5,
        "successful_replacements": 4,
        "direct_transfers": 3,
        "proposal_transfers": 1,
        "candidates_evaluated": 7,
    }


# ------------------------------------------------------------------ report


def test_report_page_links_only_real_plots(run: Run, tmp_path: Path) -> None:
    code, out, err = poet("report", "--db", run.db, "--out", tmp_path / "report")
    assert code == 0, err
    index = tmp_path / "report" / "index.html"
    assert str(index) in out
    page = index.read_text(encoding="utf-8")
    sources = image_sources(page)
    env_ids = [row[0] for row in _query(run.db, "SELECT env_id FROM environments")]
    expected = {"scores.png", "tree.png", "throughput.png", *(f"course-{i}.png" for i in env_ids)}
    assert set(sources) == expected
    for name in sources:
        assert_real_png(index.parent / name)
    assert "No environment solved yet" in page
    for heading in ("Score curves", "Environment tree", "Difficulty (Table 2)", "Transfers", "Environments"):
        assert f"<h2>{heading}" in page
    assert "<td>learning_rate_decay</td><td>0.9999</td>" in page  # settings exact, not rounded


def test_report_counts_match_the_database(run: Run) -> None:
    rows = _query(
        run.db, "SELECT iteration, target_id, kind, accepted FROM transfers WHERE target_id IS NOT NULL"
    )
    rounds: dict[tuple[int, int], int] = {}
    for iteration, target, _, accepted in rows:
        rounds[iteration, target] = max(rounds.get((iteration, target), 0), accepted)
    with RunReader.open(run.db) as reader:
        summary = summarize(reader)
    stats = summary.transfers
    assert stats.replacement_attempts == len(rounds) > 0
    assert stats.replacements == sum(rounds.values()) > 0
    for kind in ("direct", "proposal"):
        assert stats.accepted_by_kind[kind] == sum(1 for r in rows if r[2] == kind and r[3])
    assert len(summary.accepted_transfers) == sum(r[3] for r in rows)
    assert any(env.archived is not None for env in summary.environments)
    assert stats.child_tests > 0 and summary.fates["admitted"] == stats.children_given_an_agent


def test_report_made_while_the_run_was_going(run: Run) -> None:
    page = (run.live_report / "index.html").read_text(encoding="utf-8")
    committed = int(re.search(r"last committed iteration (\d+)", page)[1])
    assert LIVE_AFTER_ITERATION <= committed and "coordinator running" in page
    for name in image_sources(page):
        assert_real_png(run.live_report / name)


SOLVED_ENV = 2


def _solved_copy(run: Run, folder: Path) -> Path:
    """A copy of the run in which env 2 is solved at every recorded iteration."""
    return copy_run(
        run.db,
        folder / "solved.sqlite",
        f"UPDATE scores SET score = 300.0, reached_end = 1 WHERE env_id = {SOLVED_ENV}",
    )


def test_report_of_a_run_with_a_solved_environment(run: Run, tmp_path: Path) -> None:
    copy = _solved_copy(run, tmp_path)
    report = tmp_path / "report"
    code, _, err = poet("report", "--db", copy, "--out", report)
    assert code == 0, err
    page = (report / "index.html").read_text(encoding="utf-8")
    assert "roses.png" in image_sources(page)
    assert_real_png(report / "roses.png")
    assert '<td>below challenging</td><td class="n">1</td>' in page
    # The solved pair's latest agent walks its course ...
    steps = _episode_steps(run.db, SOLVED_ENV, None)
    assert f"walk-{SOLVED_ENV}.gif" in image_sources(page)
    assert len(_frames(report / f"walk-{SOLVED_ENV}.gif")) == expected_frames(steps, report_module.WALK_EVERY)
    assert f"env {SOLVED_ENV} (below challenging): score " in page and f", {steps} steps, " in page
    # ... and is scored on the full suite, at the run's episode limit.
    rows = csv_rows(report / "eval.csv")
    assert {row["env_id"] for row in rows} == {str(SOLVED_ENV)} and {row["max_steps"] for row in rows} == {
        "60"
    }
    assert [row["test"] for row in rows] == [suites.OWN] + [test.name for test in suites.SUITES["full"]]
    ((theta, encoding),) = _query(
        run.db,
        "SELECT theta, encoding FROM pairs JOIN environments USING (env_id) WHERE env_id = ?",
        SOLVED_ENV,
    )
    own = rollout(np.frombuffer(theta, dtype="<f8"), json.loads(encoding), 0, 60)
    assert float(rows[0]["score"]) == own.reward
    for row in rows:
        assert (
            f"<td>{html.escape(row['test'])}</td><td>{row['group']}</td><td>{float(row['score']):,.1f}</td>"
            in page
        )
    assert '<a href="eval.csv">' in page


def test_report_shows_the_runs_thresholds_and_every_whole_course(run: Run, tmp_path: Path) -> None:
    code, _, err = poet("report", "--db", run.db, "--out", tmp_path / "report")
    assert code == 0, err
    page = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    config = PoetConfig.from_json(_query(run.db, "SELECT value FROM meta WHERE key = 'config'")[0][0])
    assert f"reproduction threshold ({config.repro_threshold:g})" in page
    assert f"minimal criterion [{config.mc_lower:g}, {config.mc_upper:g}]" in page
    for (env_id,) in _query(run.db, "SELECT env_id FROM environments"):
        assert f'href="#course-{env_id}"' in page and f'<h3 id="course-{env_id}">env {env_id}: ' in page
        with Image.open(tmp_path / "report" / f"course-{env_id}.png") as picture:
            assert picture.width >= 1000
    assert "Solved environments walking" not in page and not (tmp_path / "report" / "eval.csv").exists()


@pytest.mark.parametrize(
    ("flags", "walks", "evaluated"),
    [(("--eval-suite", "none"), True, False), (("--max-solved", 0), False, False)],
)
def test_report_without_evaluation_or_walks(
    run: Run, tmp_path: Path, flags: tuple, walks: bool, evaluated: bool
) -> None:
    code, _, err = poet("report", "--db", _solved_copy(run, tmp_path), "--out", tmp_path / "report", *flags)
    assert code == 0, err
    page = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert ("<h2>Solved environments walking" in page) == walks
    assert ("<h2>Solved environments on the eval suite" in page) == evaluated
    assert (tmp_path / "report" / "eval.csv").exists() == evaluated


def test_report_of_a_run_with_no_iteration_yet(tmp_path: Path) -> None:
    RunStore.create(tmp_path / "new.sqlite", PoetConfig()).close()
    code, _, err = poet("report", "--db", tmp_path / "new.sqlite", "--out", tmp_path / "report")
    assert code == 0, err
    page = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert "no iteration committed yet" in page and "No scores recorded yet" in page
    assert image_sources(page) == []


def test_rose_plot_vertices_are_normalised_by_table_1_maxima(tmp_path: Path) -> None:
    encodings = [
        EnvEncoding(roughness=5.0, gap_width=(2.0, 7.0), stump_height=(1.0, 3.0)),
        EnvEncoding(stump_height=(0.4, 2.6)),
    ]
    envs = [EnvSummary(i, e, 1, None, 0, None, None, [(0, 300.0)], 0) for i, e in enumerate(encodings)]
    np.testing.assert_allclose(plots.rose_values(envs[0].encoding), [0.5, 0.2, 0.7, 0.2, 0.6])
    np.testing.assert_allclose(plots.rose_values(envs[1].encoding), [0.0, 0.0, 0.0, 0.08, 0.52])
    assert_real_png(tmp_path / plots.rose_plots(envs, tmp_path / "roses.png"))


def test_the_roses_key_fits_a_grid_of_one_rose() -> None:
    figure, _, _ = plots._rose_grid(1)
    key = "red: POET's target; blue: each control run's closest solved"
    plots._rose_suptitle(figure, key, plots._rose_key())
    renderer = FigureCanvasAgg(figure).get_renderer()
    extent = figure._suptitle.get_window_extent(renderer)
    assert 0 <= extent.x0 and extent.x1 <= figure.bbox.width, (extent, figure.bbox.width)


def _summaries() -> list[EnvSummary]:
    scored = [(0, -40.0), (1, 120.0), (2, 260.0)]
    return [
        EnvSummary(0, EnvEncoding(), 1, None, 0, None, None, scored, 2),
        EnvSummary(1, EnvEncoding(), 2, 0, 1, 2, None, scored[1:]),
    ]


def test_score_plot_draws_the_reproduction_threshold_and_the_mc_band() -> None:
    figure = plots.score_figure(
        _summaries(), plots.Thresholds(reproduction=200.0, mc_lower=50.0, mc_upper=300.0)
    )
    (ax,) = figure.axes
    drawn = {artist.get_label(): artist for artist in ax.get_children()}
    band = drawn["minimal criterion [50, 300]"]
    assert (band.get_y(), band.get_y() + band.get_height()) == (50.0, 300.0)
    assert list(drawn["reproduction threshold (200)"].get_ydata()) == [200.0, 200.0]
    assert list(drawn["solved (230)"].get_ydata()) == [230.0, 230.0]
    legend = [text.get_text() for text in ax.get_legend().get_texts()]
    assert "reproduction threshold (200)" in legend and "minimal criterion [50, 300]" in legend


def test_a_course_picture_shows_the_whole_course_at_one_scale() -> None:
    # High stairs: the panels' height ranges differ (3 to 16 m), so each needs its own height.
    encoding = EnvEncoding.from_dict(
        {"roughness": 1.0, "stump_height": [0.5, 1.0], "step_height": [2.0, 3.0], "step_number": 6}
    )
    course = build_course(encoding, 3)
    figure = plots.course_figure(encoding, 3)
    axes = figure.axes
    spans = [ax.get_xlim() for ax in axes]
    assert len(axes) == plots.COURSE_PANELS and spans[0][0] == 0.0 and spans[-1][1] == course.ground[-1][0]
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:])), "the panels leave out part of the course"
    for shape in course.shapes:
        xs, ys = zip(*shape.vertices)
        for ax, (left, right) in zip(axes, spans):
            bottom, top = ax.get_ylim()
            if max(xs) > left and min(xs) < right:
                assert bottom <= min(ys) and max(ys) <= top, f"a {shape.kind} is cut off"
    # Drawn at one scale (metres square), no panel is squeezed: each spans nearly the figure's width.
    FigureCanvasAgg(figure).draw()
    assert all(ax.get_aspect() == 1.0 and ax.get_position().width > 0.85 for ax in axes)


def test_html_escapes_text_from_the_database(run: Run, tmp_path: Path) -> None:
    hostile = copy_run(run.db, tmp_path / "<b>&run.sqlite")
    assert poet("report", "--db", hostile, "--out", tmp_path / "report")[0] == 0
    page = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert "<b>" not in page and "&lt;b&gt;&amp;run.sqlite" in page


# ------------------------------------------------------------------ render


def _frames(path: Path) -> list[np.ndarray]:
    with Image.open(path) as gif:
        return [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(gif)]


def test_render_a_snapshot_walk(run: Run, tmp_path: Path) -> None:
    env_id, iteration, score, steps = _last_snapshot(run.db)
    gif = tmp_path / "walk.gif"
    code, out, err = poet(
        "render", "--db", run.db, "--env", env_id, "--iteration", iteration, "--out", gif, "--every", 3
    )
    assert code == 0, err
    assert f"score {score:.2f} (recorded {score:.2f})" in out
    frames = _frames(gif)
    assert len(frames) == expected_frames(steps, 3) == 1 + math.ceil(steps / 3)
    assert frames[0].shape == (400, 600, 3)
    assert all((a != b).any() for a, b in zip(frames, frames[1:])), "consecutive frames are identical"


def test_render_latest_agent_and_exported_agent_alike(run: Run, tmp_path: Path) -> None:
    assert poet("export", "--db", run.db, "--env", 1, "--out", tmp_path / "agent.npz")[0] == 0
    assert poet("render", "--db", run.db, "--env", 1, "--out", tmp_path / "db.gif", "--max-steps", 20)[0] == 0
    code, out, err = poet(
        "render", "--agent", tmp_path / "agent.npz", "--out", tmp_path / "file.gif", "--max-steps", 20
    )
    assert code == 0, err
    steps = int(re.search(r"(\d+) steps", out)[1])
    assert steps <= 20 and len(_frames(tmp_path / "file.gif")) == expected_frames(steps, 2)
    assert (tmp_path / "db.gif").read_bytes() == (tmp_path / "file.gif").read_bytes()


NO_VIDEO_EXTRA = (
    "the video extra is not installed (pip install -e '.[video]'): no MP4 was written and decoded"
)


def _mp4_frames(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


@pytest.mark.skipif(importlib.util.find_spec("av") is None, reason=NO_VIDEO_EXTRA)
def test_render_an_mp4_that_decodes_to_the_expected_frames(run: Run, tmp_path: Path) -> None:
    env_id, iteration, score, steps = _last_snapshot(run.db)
    mp4 = tmp_path / "walk.mp4"
    code, out, err = poet(
        "render", "--db", run.db, "--env", env_id, "--iteration", iteration, "--out", mp4, "--every", 3
    )
    assert code == 0, err
    assert f"score {score:.2f} (recorded {score:.2f})" in out
    frames = _mp4_frames(mp4)
    assert len(frames) == expected_frames(steps, 3) and frames[0].shape == (400, 600, 3)
    gif = tmp_path / "walk.gif"
    assert (
        poet("render", "--db", run.db, "--env", env_id, "--iteration", iteration, "--out", gif, "--every", 3)[
            0
        ]
        == 0
    )
    first = _frames(gif)[0].astype(int)
    assert np.abs(frames[0].astype(int) - first).mean() < 8, "the MP4's first frame is not the walk's"


def test_mp4_without_the_extra_is_refused_in_one_line(
    run: Run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    code, out, err = poet("render", "--db", run.db, "--env", 0, "--out", tmp_path / "w.mp4")
    assert code == 2 and "MP4 needs the video extra: pip install 'poet-zenoh[video]'" in err and out == ""


def _episode_steps(db: Path, env_id: int, iteration: int | None) -> int:
    """Steps of the pair's agent (latest, or its snapshot) on its course, from a rollout."""
    if iteration is None:
        ((theta,),) = _query(db, "SELECT theta FROM pairs WHERE env_id = ?", env_id)
    else:
        ((theta,),) = _query(
            db, "SELECT theta FROM snapshots WHERE env_id = ? AND iteration = ?", env_id, iteration
        )
    ((encoding, seed),) = _query(db, "SELECT encoding, seed FROM environments WHERE env_id = ?", env_id)
    return rollout(np.frombuffer(theta, dtype="<f8"), json.loads(encoding), seed, 60).steps


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
@pytest.mark.parametrize("iteration", [None, 3], ids=["latest", "snapshots"])
def test_render_every_active_pair_side_by_side(
    run: Run, tmp_path: Path, suffix: str, iteration: int | None
) -> None:
    if suffix == ".mp4" and importlib.util.find_spec("av") is None:
        pytest.skip(NO_VIDEO_EXTRA)
    where = (
        "archived_iteration IS NULL"
        if iteration is None
        else f"env_id IN (SELECT env_id FROM snapshots WHERE iteration = {iteration})"
    )
    env_ids = [
        row[0] for row in _query(run.db, f"SELECT env_id FROM environments WHERE {where} ORDER BY env_id")
    ]
    out = tmp_path / f"pairs{suffix}"
    args = ("render", "--db", run.db, "--active", "--out", out, "--every", 4)
    code, text, err = poet(*args, *(() if iteration is None else ("--iteration", iteration)))
    assert code == 0, err
    assert f"{len(env_ids)} pairs side by side" in text and len(env_ids) > 1
    steps = [_episode_steps(run.db, env_id, iteration) for env_id in env_ids]
    for env_id, n in zip(env_ids, steps):
        assert f"env {env_id}: {n} steps" in text
    frames = _mp4_frames(out) if suffix == ".mp4" else _frames(out)
    rows, columns = render_module.grid_shape(len(env_ids))
    assert len(frames) == max(expected_frames(n, 4) for n in steps)
    assert frames[0].shape == (rows * 200, columns * 300, 3)


# ------------------------------------------------------------------ export


def test_exported_snapshot_replays_its_recorded_score_with_the_documented_snippet(
    run: Run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env_id, iteration, score, steps = _last_snapshot(run.db)
    code, _, err = poet(
        "export", "--db", run.db, "--env", env_id, "--iteration", iteration, "--out", tmp_path / "agent.npz"
    )
    assert code == 0, err
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(loader_snippet(), namespace)
    assert namespace["total"] == score
    assert namespace["info"]["steps"] == steps
    agent = namespace["agent"]
    encoding, seed = _query(run.db, "SELECT encoding, seed FROM environments WHERE env_id = ?", env_id)[0]
    assert json.loads(str(agent["encoding"])) == json.loads(encoding) and int(agent["seed"]) == seed
    assert int(agent["max_steps"]) == 60 and int(agent["iteration"]) == iteration
    assert str(agent["moment"]) == "start" and float(agent["score"]) == score
    assert int(agent["score_iteration"]) == iteration


PAIRS_IN = {"active": "archived_iteration IS NULL", "archived": "archived_iteration IS NOT NULL"}


@pytest.mark.parametrize("state", PAIRS_IN)
def test_export_latest_agent_carries_its_latest_recorded_score(run: Run, tmp_path: Path, state: str) -> None:
    ((env_id,),) = _query(run.db, f"SELECT MIN(env_id) FROM environments WHERE {PAIRS_IN[state]}")
    code, out, err = poet("export", "--db", run.db, "--env", env_id, "--out", tmp_path / "agent.npz")
    assert code == 0, err
    ((theta, updated),) = _query(
        run.db, "SELECT theta, updated_iteration FROM pairs WHERE env_id = ?", env_id
    )
    ((score, scored_at),) = _query(
        run.db, "SELECT score, iteration FROM scores WHERE env_id = ? ORDER BY iteration DESC LIMIT 1", env_id
    )
    # What the file documents: the latest parameters replaced the agent scored at scored_at, in that
    # iteration (an archived pair's last update is its archiving, one iteration after its last score).
    assert scored_at == (updated if state == "active" else updated - 1)
    with np.load(tmp_path / "agent.npz") as agent:
        np.testing.assert_array_equal(agent["theta"], np.frombuffer(theta, dtype="<f8"))
        assert str(agent["moment"]) == "end" and int(agent["iteration"]) == updated
        assert float(agent["score"]) == score and int(agent["score_iteration"]) == scored_at
    recorded = f"latest recorded {score:.2f}: its agent at the start of iteration {scored_at}, before"
    assert f"env {env_id} after iteration {updated}, {recorded}" in out


def test_an_agent_file_from_before_score_iteration_loads_with_its_snapshots_iteration(
    run: Run, tmp_path: Path
) -> None:
    env_id, iteration, score, _ = _last_snapshot(run.db)
    new = tmp_path / "new.npz"
    assert poet("export", "--db", run.db, "--env", env_id, "--iteration", iteration, "--out", new)[0] == 0
    with np.load(new) as data:
        older = {key: data[key] for key in data.files if key != "score_iteration"}
    np.savez(tmp_path / "old.npz", **older)
    agent = load_agent(tmp_path / "old.npz")
    assert (agent.score, agent.score_iteration) == (score, iteration)


def test_export_made_while_the_run_was_going_matches_the_finished_snapshot(run: Run) -> None:
    ((theta,),) = _query(
        run.db, "SELECT theta FROM snapshots WHERE env_id = 0 AND iteration = ?", LIVE_AFTER_ITERATION
    )
    with np.load(run.live_agent) as agent:
        np.testing.assert_array_equal(agent["theta"], np.frombuffer(theta, dtype="<f8"))


def test_export_help_prints_the_loader_snippet() -> None:
    code, out, _ = poet("export", "--help")
    assert code == 0
    assert loader_snippet().strip().splitlines()[0] in out
    assert 'gymnasium.make("poet/ObstacleCourse-v0"' in loader_snippet()


# ------------------------------------------------------------------ eval


def _gymnasium_episode(theta: np.ndarray, gym_id: str, seed: int, max_steps: int) -> tuple[float, int]:
    """Score and steps of the controller on gymnasium's own walker, stepped here directly."""
    env = gym.make(gym_id, max_episode_steps=max_steps)
    policy = BatchedPolicy(theta)
    observation, _ = env.reset(seed=seed)
    total, steps, done = 0.0, 0, False
    while not done:
        observation, reward, terminated, truncated, _ = env.step(policy.act(observation[None])[0])
        total, steps, done = total + float(reward), steps + 1, terminated or truncated
    return total, steps


def test_eval_scores_an_agent_on_gymnasiums_walkers_and_on_its_genes(run: Run, tmp_path: Path) -> None:
    out = tmp_path / "eval.csv"
    code, text, err = poet(
        "eval",
        "--db",
        run.db,
        "--env",
        0,
        "--suite",
        "gymnasium",
        "--seeds",
        2,
        "--max-steps",
        60,
        "--out",
        out,
    )
    assert code == 0, err
    ((theta, encoding),) = _query(
        run.db, "SELECT theta, encoding FROM pairs JOIN environments USING (env_id) WHERE env_id = 0"
    )
    theta = np.frombuffer(theta, dtype="<f8")
    rows = csv_rows(out)
    tests = ("own genes", "BipedalWalker-v3", "BipedalWalkerHardcore-v3")
    assert [(row["test"], int(row["seed"])) for row in rows] == [(t, s) for t in tests for s in (0, 1)]
    for row in rows:
        seed = int(row["seed"])
        if row["group"] == "gymnasium":
            expected = _gymnasium_episode(theta, row["test"], seed, 60)
        else:
            result = rollout(theta, json.loads(encoding), seed, 60)
            expected = (result.reward, result.steps)
        assert (float(row["score"]), int(row["steps"]), row["max_steps"]) == (*expected, "60"), row
    hardcore = np.mean([float(row["score"]) for row in rows if row["test"] == tests[2]])
    assert re.search(rf"^BipedalWalkerHardcore-v3 +gymnasium +{hardcore:.1f} ", text, re.MULTILINE), text
    assert f"wrote {out}: 6 episodes" in text


def test_eval_of_an_exported_agent_equals_eval_from_the_run(run: Run, tmp_path: Path) -> None:
    env_id, iteration, _, _ = _last_snapshot(run.db)
    agent = tmp_path / "agent.npz"
    assert poet("export", "--db", run.db, "--env", env_id, "--iteration", iteration, "--out", agent)[0] == 0
    options = ("--suite", "table2", "--seeds", 1, "--max-steps", 60)
    from_run = poet(
        "eval",
        "--db",
        run.db,
        "--env",
        env_id,
        "--iteration",
        iteration,
        *options,
        "--out",
        tmp_path / "a.csv",
    )
    from_file = poet("eval", "--agent", agent, *options, "--out", tmp_path / "b.csv")
    assert from_run[0] == from_file[0] == 0, from_run[2] + from_file[2]
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert len(csv_rows(tmp_path / "a.csv")) == 8  # own genes and Table 2's seven


def _readme_section(title: str) -> str:
    text = (Path(__file__).parents[1] / "README.md").read_text(encoding="utf-8")
    return text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_readme_examples_name_what_a_fresh_default_run_has() -> None:
    """Env 0 is the only environment before the first reproduction; snapshots come every
    snapshot_interval iterations.  The examples must work from then on."""
    section = _readme_section("Looking at a run")
    commands = [shlex.split(line.split("#")[0]) for line in section.splitlines() if line.startswith("poet ")]
    config = PoetConfig()
    assert any("--iteration" in command for command in commands)
    for command in commands:
        args = parser().parse_args(command[1:])
        assert getattr(args, "env", None) in (None, 0), command
        iteration = getattr(args, "iteration", None)
        assert iteration is None or iteration % config.snapshot_interval == 0, command
        assert iteration is None or iteration < config.mutate_interval, command
    assert loader_snippet().strip() in section


# ------------------------------------------------------------------ bad inputs


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Files that are not what a command expects: text, a foreign .npz, a folder named .gif."""
    root = tmp_path_factory.mktemp("bad")
    (root / "notes.sqlite").write_text("not a database\n")
    np.savez(root / "foreign.npz", x=np.zeros(3))
    (root / "folder.gif").mkdir()
    return {"not_a_run": root / "notes.sqlite", "foreign": root / "foreign.npz", "bad": root}


BAD_INPUTS = {
    "missing db": (("report", "--db", "{root}/missing.sqlite", "--out", "{tmp}/r"), "no such database"),
    "not a POET db": (
        ("export", "--db", "{not_a_run}", "--env", "0", "--out", "{tmp}/a.npz"),
        "not a POET run",
    ),
    "unknown env": (("export", "--db", "{db}", "--env", "99", "--out", "{tmp}/a.npz"), "no environment 99 ("),
    "no such snapshot": (
        ("render", "--db", "{db}", "--env", "0", "--iteration", "1", "--out", "{tmp}/w.gif"),
        "no snapshot at iteration 1 (snapshot iterations of env 0: 0, 3;",
    ),
    "avi": (
        ("render", "--db", "{db}", "--env", "0", "--out", "{tmp}/w.avi"),
        "a video is written as .gif or .mp4 only (got .avi)",
    ),
    "active and env": (
        ("render", "--db", "{db}", "--active", "--env", "0", "--out", "{tmp}/w.gif"),
        "--active: give --db (and optionally --iteration), not --env or --agent",
    ),
    "active at no snapshot": (
        ("render", "--db", "{db}", "--active", "--iteration", "1", "--out", "{tmp}/w.gif"),
        "no snapshot at iteration 1 (snapshot iterations: 0, 3, 6)",
    ),
    "export suffix": (
        ("export", "--db", "{db}", "--env", "0", "--out", "{tmp}/a.txt"),
        "an agent is written as .npz only (got .txt)",
    ),
    "render into a missing folder": (
        ("render", "--db", "{db}", "--env", "0", "--out", "{tmp}/nowhere/w.gif"),
        "is not an existing folder",
    ),
    "report onto a file": (("report", "--db", "{db}", "--out", "{not_a_run}"), "exists and is not a folder"),
    "report under a file": (("report", "--db", "{db}", "--out", "{not_a_run}/r"), "cannot create the folder"),
    "export under a file": (
        ("export", "--db", "{db}", "--env", "0", "--out", "{not_a_run}/a.npz"),
        "is not an existing folder",
    ),
    "agent and db": (
        ("render", "--agent", "{not_a_run}", "--db", "{db}", "--env", "0", "--out", "{tmp}/w.gif"),
        "either --agent or --db",
    ),
    "not an agent file": (
        ("render", "--agent", "{not_a_run}", "--out", "{tmp}/w.gif"),
        "not a POET agent file",
    ),
    "foreign npz": (
        ("render", "--agent", "{foreign}", "--out", "{tmp}/w.gif"),
        "not a POET agent file (missing",
    ),
    "render onto a folder": (
        ("render", "--db", "{db}", "--env", "0", "--out", "{bad}/folder.gif"),
        "is a folder",
    ),
    "render without env": (("render", "--db", "{db}", "--out", "{tmp}/w.gif"), "give --db and --env"),
    "bad env id": (("export", "--db", "{db}", "--env", "x", "--out", "{tmp}/a.npz"), "expected an integer"),
    "eval suffix": (
        ("eval", "--db", "{db}", "--env", "0", "--out", "{tmp}/e.txt"),
        "an evaluation is written as .csv only (got .txt)",
    ),
    "eval agent and db": (
        ("eval", "--agent", "{foreign}", "--db", "{db}", "--env", "0"),
        "either --agent or --db",
    ),
    "eval unknown suite": (("eval", "--agent", "{foreign}", "--suite", "easy"), "invalid choice: 'easy'"),
    "eval no seeds": (("eval", "--agent", "{foreign}", "--seeds", "0"), "expected an integer >= 1"),
}


@pytest.mark.parametrize("case", BAD_INPUTS, ids=list(BAD_INPUTS))
def test_bad_inputs_exit_2_with_a_clear_message(
    run: Run, bad_files: dict[str, Path], tmp_path: Path, case: str
) -> None:
    template, message = BAD_INPUTS[case]
    places = {"root": run.root, "db": run.db, "tmp": tmp_path, **bad_files}
    code, out, err = poet(*(arg.format(**places) for arg in template))
    assert code == 2 and message in err, err
    assert "Traceback" not in err and out == ""
    assert not list(tmp_path.glob("**/*.tmp*")), "a temporary file was left behind"


def test_the_poet_program_exits_2_with_one_line_on_bad_input(run: Run, tmp_path: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "analysis.cli",
            "export",
            "--db",
            run.db,
            "--env",
            "99",
            "--out",
            tmp_path / "a.npz",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert result.stderr.startswith("poet export: ") and result.stderr.count("\n") == 1, result.stderr


# ------------------------------------------------------------------ in a browser

CONSOLE_LINE = re.compile(r":(?P<level>[A-Z]+):CONSOLE[(:]")


def console_errors(stderr: str) -> list[str]:
    """Chromium's logged console messages that are errors (its own unrelated logging is ignored)."""
    errors = []
    for line in stderr.splitlines():
        match = CONSOLE_LINE.search(line)
        if "Uncaught" in line or (
            match and (match["level"] in ("ERROR", "FATAL") or "Failed to load resource" in line)
        ):
            errors.append(line)
    return errors


def test_console_error_detection() -> None:
    stderr = "\n".join(
        [
            '[1:1:1212/120000.0:INFO:CONSOLE:3] "hello", source: file:///r/index.html (3)',
            "[1:1:1212/120000.0:ERROR:gpu_init.cc(1)] unrelated",
            '[1:1:1212/120000.0:ERROR:CONSOLE(4)] "Uncaught ReferenceError: x", source: index.html (4)',
            '[1:1:1212/120000.0:INFO:CONSOLE:0] "Failed to load resource: net::ERR_FILE_NOT_FOUND"',
        ]
    )
    assert len(console_errors(stderr)) == 2


def _chromium() -> str | None:
    return shutil.which("chromium") or (
        "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None
    )


def _run_chromium(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    """Run Chromium in its own process group and kill whatever of the group is left afterwards."""
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail("Chromium did not finish")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.communicate()
    return subprocess.CompletedProcess(args, proc.returncode, out, err)


# What only a browser knows, measured once the page and its images have loaded: whether each
# image decoded and at what size, where it was laid out, whether the page fits its width, and
# where each link points once resolved.  The report has no script of its own; this one, added
# to a copy of the page beside it, writes its findings into the DOM that Chromium dumps.
BROWSER_CHECK = """<script>
window.addEventListener("load", () => {
  const root = document.documentElement;
  const images = Array.from(document.images, (img) => {
    const box = img.getBoundingClientRect();
    const style = getComputedStyle(img);
    return {
      src: img.getAttribute("src"), complete: img.complete,
      natural: [img.naturalWidth, img.naturalHeight], shown: [box.width, box.height],
      room: parseFloat(getComputedStyle(img.parentElement).width),
      left: box.left, right: box.right, top: box.top + window.scrollY,
      visible: style.display !== "none" && style.visibility === "visible" && style.opacity !== "0",
    };
  });
  const found = {
    images, links: Array.from(document.links, (a) => a.href),
    scrollWidth: root.scrollWidth, clientWidth: root.clientWidth, title: document.title,
  };
  const out = document.createElement("pre");
  out.id = "browser-check";
  out.textContent = JSON.stringify(found);
  document.body.appendChild(out);
});
</script>"""
BROWSER_FINDINGS = re.compile(r'<pre id="browser-check">(.*?)</pre>', re.S)
WINDOW = (1280, 2000)


def _browser_findings(chromium: str, page: Path, profile: Path) -> tuple[dict, str]:
    """What ``BROWSER_CHECK`` found on ``page`` in headless Chromium, and Chromium's log."""
    result = _run_chromium(
        [
            chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-crash-reporter", f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
            f"--window-size={WINDOW[0]},{WINDOW[1]}", "--virtual-time-budget=15000", "--dump-dom",
            page.as_uri(),
        ]
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    match = BROWSER_FINDINGS.search(result.stdout)
    assert match, f"the check script left no findings:\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    return json.loads(html.unescape(match[1])), result.stderr


def _chromium_or_skip() -> str:
    chromium = _chromium()
    if chromium is None:
        pytest.skip(
            "Chromium is not installed (Debian package 'chromium'): the page was not opened in a browser"
        )
    return chromium


def _check_in_browser(chromium: str, report: Path, profile: Path) -> tuple[str, dict]:
    """Open ``report``'s page in headless Chromium: every image loads, decodes to its file's own size,
    is shown, and fits the page; the page has no horizontal scroll; every link resolves to a file
    that exists; nothing is logged as an error.  Returns the page and what the browser found."""
    page = (report / "index.html").read_text(encoding="utf-8")
    assert "<script" not in page  # the check below is the only script on the page
    checked = report / "browser-check.html"
    checked.write_text(page.replace("</body>", BROWSER_CHECK + "</body>"), encoding="utf-8")
    found, log = _browser_findings(chromium, checked, profile)

    images = found["images"]
    assert [image["src"] for image in images] == image_sources(page) and images
    for image in images:
        with Image.open(report / image["src"]) as file:
            size = list(file.size)
        assert image["complete"] and image["natural"] == size, image  # loaded and decoded whole
        width, height = image["shown"]
        assert image["visible"] and width > 0 and height > 0, image
        assert width == pytest.approx(min(size[0], image["room"]), abs=0.5), image  # full size, or the page's
        assert height == pytest.approx(width * size[1] / size[0], abs=1.0), image  # aspect kept
        assert 0 <= image["left"] and image["right"] <= found["clientWidth"], image  # within the page
    tops = [image["top"] for image in images]
    assert tops == sorted(tops)  # laid out in the page's order, one below another
    assert found["scrollWidth"] <= found["clientWidth"] <= WINDOW[0]  # no horizontal scrolling
    assert found["links"] == [urljoin(checked.as_uri(), link) for link in link_targets(page)]
    for link in found["links"]:  # the report is a folder to copy around: links stay inside it
        target = urlparse(link)
        assert target.scheme == "file" and Path(unquote(target.path)).is_relative_to(report), link
        assert Path(unquote(target.path)).exists(), link
    assert console_errors(log) == []
    return page, found


def test_report_page_in_headless_chromium(run: Run, tmp_path: Path) -> None:
    """The run's page in a browser (``_check_in_browser``).  (Which images the page lists and that
    they are real plots is checked without a browser above.)"""
    chromium = _chromium_or_skip()
    report = tmp_path / "report"
    solved = _solved_copy(run, tmp_path)
    assert poet("report", "--db", solved, "--out", report)[0] == 0
    page, found = _check_in_browser(chromium, report, tmp_path / "profile")
    images = found["images"]
    assert found["title"] == f"POET run report: {Path(solved).name}"
    # The report's parts: walks, the eval table, thresholds, every course whole.
    shown = {image["src"] for image in images}
    assert f"walk-{SOLVED_ENV}.gif" in shown and "scores.png" in shown
    for heading in ("Solved environments walking", "Solved environments on the eval suite", "Courses"):
        assert f"<h2>{heading}</h2>" in page, heading
    assert "<td>BipedalWalkerHardcore-v3</td>" in page and '<a href="eval.csv">' in page
    assert "reproduction threshold" in page and "minimal criterion [" in page
    (env_count,) = _query(run.db, "SELECT COUNT(*) FROM environments")[0]
    assert all(f'id="course-{i}"' in page and f"course-{i}.png" in shown for i in range(env_count))


def test_experiments_report_page_in_headless_chromium(run: Run, tmp_path: Path) -> None:
    """The page over several runs and experiments in a browser, with the paper's sections and figures."""
    chromium = _chromium_or_skip()
    target = EnvEncoding(roughness=5.0, gap_width=(0.0, 8.0))  # very challenging
    es = write_experiment(
        tmp_path / "es.sqlite", "es-alone", target, [ControlRunRow(s) for s in (1.0, 2.0, 4.0)]
    )
    closest = [ControlRunRow(50.0, EnvEncoding(roughness=1.0), d, False, 2) for d in (0.3, 0.4)]
    dp = write_experiment(tmp_path / "dp.sqlite", "direct-path", target, closest)
    report = tmp_path / "report"
    runs = ("--db", run.db, "--db", _solved_copy(run, tmp_path))
    assert poet("report", *runs, "--experiment", es, "--experiment", dp, "--out", report)[0] == 0
    page, found = _check_in_browser(chromium, report, tmp_path / "profile")
    assert found["title"] == "POET experiments report"
    assert {image["src"] for image in found["images"]} == {
        "classes.png", "es-alone.png", "control-roses.png", "distances.png"
    }  # fmt: skip
    for heading in (
        "POET runs",
        "Coverage and difficulty: POET against POET without transfer (Figure 10)",
        "ES alone against POET (Figures 3 and 4)",
        "Direct-path control against POET (Figure 6)",
    ):
        assert f"<h2>{heading}</h2>" in page, heading
    assert "<h3>Distances by the target's difficulty class (Figure 7)</h3>" in page


def test_a_reader_that_goes_away_ends_poet_quietly(full_run: tuple[Path, str]) -> None:
    """``poet status | head``: the pipe closed before poet writes is exit 141 (SIGPIPE's), no traceback."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from analysis.cli import main; sys.exit(main())", "status"]
        + ["--db", str(full_run[0])],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # long before the child has imported anything
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141 and err == b"", err.decode()
