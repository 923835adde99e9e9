"""The paper's analyses: coverage, the significance tests, experiment databases, the report over runs.

Distances and coverages are checked against values worked out by hand (in the comments);
the statistics against closed forms and textbook values, so a wrong call of scipy (the
wrong alternative, the wrong sample) shows.  Experiment databases are written by hand
(``paper_inputs``), as the experiment commands write them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from paper_inputs import ControlRunRow, env, summary, write_experiment
from poet_command import poet
from small_run import copy_run
from test_analysis import assert_real_png

from analysis.paper import coverage as coverage_module
from analysis.paper.coverage import (
    COVERED_CLASSES,
    class_samples,
    coverage,
    covering,
    nearest_distances,
    solved_percentages,
)
from analysis.paper.experiment_db import read_experiment
from analysis.paper.report import page, reported_run
from analysis.paper.statistics import mann_whitney, one_sample_t, spread
from analysis.report.summary import summarize
from coordinator.algorithm.environments import difficulty_class, normalized_distance
from coordinator.experiments.store import is_experiment_database
from coordinator.storage import StoreError, is_run_database
from coordinator.storage.reader import RunReader
from protocol.encoding import EnvEncoding

SQRT5 = math.sqrt(5.0)
FLAT = EnvEncoding()
# One course per class: roughness 5 meets one condition (>= 4.5); a gap up to 8 a second (>= 6);
# a stump up to 3 the third (>= 2.4).  Their distance vectors (over E_Max 8, 8, 8, 3, 3):
A = EnvEncoding(roughness=5.0)  # challenging:            (0.625, 0, 0, 0, 0)
B = EnvEncoding(roughness=5.0, gap_width=(0.0, 8.0))  # very:  (0.625, 0, 1, 0, 0)
C = EnvEncoding(
    roughness=5.0, gap_width=(0.0, 8.0), stump_height=(0.0, 3.0)
)  # extremely: (0.625, 0, 1, 0, 1)
HAND_SAMPLES = {"challenging": [A], "very challenging": [B], "extremely challenging": [C]}


# ------------------------------------------------------------------ distance and coverage


def test_the_hand_courses_are_in_their_classes() -> None:
    assert [difficulty_class(e) for e in (FLAT, A, B, C)] == [None, *COVERED_CLASSES]


def test_nearest_distance_is_zero_at_a_solved_course_and_the_normalized_distance_elsewhere() -> None:
    p = EnvEncoding(roughness=4.0, gap_width=(2.0, 4.0), stump_height=(1.0, 2.0))
    # p's vector: (0.5, 0.25, 0.5, 1/3, 2/3); from flat: sqrt(0.25 + 0.0625 + 0.25 + 1/9 + 4/9) / sqrt(5)
    from_flat = math.sqrt(0.25 + 0.0625 + 0.25 + 1 / 9 + 4 / 9) / SQRT5  # = 0.47288
    assert nearest_distances([p], [FLAT])[0] == pytest.approx(from_flat) == pytest.approx(0.47288, abs=1e-5)
    assert nearest_distances([p], [FLAT, p])[0] == 0.0
    # the nearest of several: B is 1/sqrt(5) from A and from C, sqrt(2/5) from... itself 0
    np.testing.assert_allclose(nearest_distances([A, B, C], [A, C]), [0.0, 1 / SQRT5, 0.0])
    assert nearest_distances([C], [A])[0] == pytest.approx(normalized_distance(C, A))
    with pytest.raises(ValueError, match="no environment"):
        nearest_distances([p], [])


def test_coverage_sums_each_samples_distance_to_the_nearest_solved_challenging_env() -> None:
    # Solved: A (challenging) and flat ground (below challenging: does not count); B unsolved.
    envs = [env(0, FLAT, True), env(1, A, True), env(2, B, False)]
    cov = coverage(envs, HAND_SAMPLES)
    assert cov.covering == 1 and [e.env_id for e in covering(envs)] == [1]
    # A -> A: 0; B -> A: only the gap's top differs by 8/8: 1/sqrt(5) = 0.44721;
    # C -> A: gap top and stump top, each 1: sqrt(2)/sqrt(5) = 0.63246.  Sum 1.07967.
    np.testing.assert_allclose(cov.per_sample, [0.0, 1 / SQRT5, math.sqrt(2) / SQRT5])
    assert cov.total == pytest.approx(1.07967, abs=1e-5)
    # Once B is solved too: A 0, B 0, C -> B: the stump's top, 1/sqrt(5).  Better covered: lower.
    solved_b = coverage([*envs[:2], env(2, B, True)], HAND_SAMPLES)
    assert solved_b.total == pytest.approx(1 / SQRT5) and solved_b.total < cov.total


def test_a_run_that_solved_no_challenging_env_has_no_coverage() -> None:
    cov = coverage([env(0, FLAT, True), env(1, C, False)], HAND_SAMPLES)
    assert cov.covering == 0 and cov.total is None and cov.per_sample is None


def test_solved_percentages_are_shares_of_the_solved_envs() -> None:
    envs = [env(0, FLAT, True), env(1, A, True), env(2, B, False), env(3, C, True), env(4, C, True)]
    # 4 solved: 1 below challenging, 1 challenging, 0 very (B is unsolved), 2 extremely.
    assert solved_percentages(envs) == {
        None: 25.0,
        "challenging": 25.0,
        "very challenging": 0.0,
        "extremely challenging": 50.0,
    }
    assert solved_percentages([env(0, A, False)]) is None  # nothing solved: no shares, not 0% of each


def test_class_samples_are_uniform_in_each_class_and_reproducible() -> None:
    samples = class_samples()
    assert {name: len(s) for name, s in samples.items()} == dict.fromkeys(COVERED_CLASSES, 1000)
    for name, courses in samples.items():
        assert {difficulty_class(e) for e in courses} == {name}
        for e in courses:  # inside the E_Max box, every type present
            assert e.roughness <= 8 and e.gap_width[0] <= e.gap_width[1] <= 8
            assert e.stump_height[0] <= e.stump_height[1] <= 3 and e.step_height is None
    # Uniform over the box: P(roughness >= 4.5) = 3.5/8 = 0.4375, P(gap top >= 6) = 1 - (6/8)^2 = 0.4375,
    # P(stump top >= 2.4) = 1 - 0.8^2 = 0.36.  Of the challenging (exactly one condition), the share
    # through roughness is 0.4375*0.5625*0.64 / (2*0.1575 + 0.36*0.5625^2) = 0.1575/0.42891 = 0.3672;
    # 1,000 draws have a standard error of 0.015.
    rough = np.mean([e.roughness >= 4.5 for e in samples["challenging"]])
    assert rough == pytest.approx(0.3672, abs=0.05)
    # Extremely challenging roughness is uniform on [4.5, 8]: mean 6.25, standard error 1.01/sqrt(1000).
    assert np.mean([e.roughness for e in samples["extremely challenging"]]) == pytest.approx(6.25, abs=0.1)
    fresh = coverage_module.class_samples.__wrapped__(1000, coverage_module.COVERAGE_SEED)
    assert fresh == samples  # the same points every time (a fixed seed, StableRandom)
    assert coverage_module.class_samples.__wrapped__(10, 7)["challenging"] != samples["challenging"][:10]


# ------------------------------------------------------------------ statistics


def test_one_sample_t_test_against_the_closed_form_with_two_degrees_of_freedom() -> None:
    # [1, 2, 3] against 4: mean 2, sd 1, t = (2 - 4) / (1 / sqrt(3)) = -2 sqrt(3).  With 2 degrees of
    # freedom the t distribution's CDF is 1/2 + t / (2 sqrt(2 + t^2)): P(T < -2 sqrt 3) = 1/2 - sqrt(3/14).
    one_sided = 0.5 - math.sqrt(3 / 14)  # 0.037089
    less = one_sample_t([1.0, 2.0, 3.0], 4.0, "less")
    assert less.statistic == pytest.approx(-2 * math.sqrt(3)) and less.p == pytest.approx(one_sided)
    assert one_sample_t([1.0, 2.0, 3.0], 4.0, "two-sided").p == pytest.approx(2 * one_sided)
    assert one_sample_t([1.0, 2.0, 3.0], 4.0, "greater").p == pytest.approx(1 - one_sided)
    assert less.text() == "t = -3.46, one-sided p = 0.03709 (less, n = 3)"
    two_sided = one_sample_t([1.0, 2.0, 3.0], 4.0, "two-sided")
    assert two_sided.text() == "t = -3.46, two-sided p = 0.07418 (n = 3)"  # 2 x 0.037089


def test_mann_whitney_u_against_its_exact_distribution() -> None:
    # Three against three with no ties: 20 equally likely rankings under H0; [1,2,3] below all of
    # [4,5,6] is the one with U = 0, so one-sided p = 1/20, two-sided 2/20.
    low, high = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]
    less = mann_whitney(low, high, "less")
    assert (less.statistic, less.p) == (0.0, pytest.approx(0.05))
    assert mann_whitney(low, high, "two-sided").p == pytest.approx(0.1)
    assert mann_whitney(low, high, "greater").p == pytest.approx(1.0)
    greater = mann_whitney(high, low, "greater")
    assert (greater.statistic, greater.p) == (9.0, pytest.approx(0.05))
    # One interleaving, [1,3,5] against [2,4,6]: U = 0 + 1 + 2 = 3; P(U <= 3) = (1+1+2+3)/20 = 0.35.
    assert mann_whitney([1.0, 3.0, 5.0], [2.0, 4.0, 6.0], "less").p == pytest.approx(0.35)


@pytest.mark.parametrize(
    ("result", "reason"),
    [
        (one_sample_t([5.0], 10.0, "less"), "n too small for a t-test (n = 1)"),
        (one_sample_t([], 10.0, "less"), "n too small for a t-test (n = 0)"),
        (one_sample_t([2.0, 2.0, 2.0], 10.0, "less"), "zero variance: the t-test is undefined (n = 3)"),
        (one_sample_t([1.0, 2.0], None, "less"), "no score to compare with (n = 2)"),
        (mann_whitney([], [1.0, 2.0], "less"), "n too small: a group is empty (n = 0 and 2)"),
        (mann_whitney([0.5], [0.5, 0.5], "greater"), "every value equal: nothing to rank (n = 1 and 2)"),
    ],
    ids=["one value", "no value", "zero variance", "no POET score", "empty group", "all tied"],
)
def test_tests_on_tiny_or_degenerate_samples_say_why_not(result, reason: str) -> None:
    assert not result.computed and math.isnan(result.p) and math.isnan(result.statistic)
    assert result.text() == reason


def test_an_unknown_alternative_is_refused() -> None:
    with pytest.raises(ValueError, match="alternative must be one of"):
        one_sample_t([1.0, 2.0], 0.0, "lower")


def test_spread_of_runs() -> None:
    two = spread([1.0, 3.0])  # sample sd of [1, 3]: sqrt(2) = 1.414
    assert (two.mean, two.sd, two.low, two.high) == (2.0, pytest.approx(math.sqrt(2)), 1.0, 3.0)
    assert two.text() == "2.0 (sd 1.4, 1.0-3.0, n = 2)"
    assert spread([5.0]).text() == "5.0 (sd -, 5.0-5.0, n = 1)" and spread([]).text() == "-"


# ------------------------------------------------------------------ experiment databases

TARGET = C


def _es_alone(folder: Path, **options) -> Path:
    # The fourth run is still within its budget: listed, but in no statistic.
    runs = [ControlRunRow(1.0), ControlRunRow(2.0), ControlRunRow(3.0), ControlRunRow(500.0, finished=False)]
    return write_experiment(folder / "es.sqlite", "es-alone", TARGET, runs, poet_score=4.0, **options)


def _direct_path(folder: Path, name: str, target: EnvEncoding, distances: list[float], **options) -> Path:
    """Runs whose closest reached environment is A at ``distances`` from the target (as the test
    says, not worked out) and whose closest solved one is flat ground at 0.9 + each distance."""
    unfinished = ControlRunRow(50.0, FLAT, 0.9, False, 1, False, FLAT, 0.9)  # listed, in no statistic
    runs = [*(ControlRunRow(50.0, FLAT, 0.9 + d, False, 2, True, A, d) for d in distances), unfinished]
    return write_experiment(folder / name, "direct-path", target, runs, **options)


def test_an_experiment_database_reads_as_written(tmp_path: Path) -> None:
    es = read_experiment(_es_alone(tmp_path))
    assert (es.kind, es.target, es.poet_score, es.budget_es_steps, es.label) == (
        "es-alone", C, 4.0, 1000, "poet-run.sqlite env 7",
    )  # fmt: skip
    assert [run.final_score for run in es.runs] == [1.0, 2.0, 3.0, 500.0] and es.runs[0].best_score == 2.0
    assert [run.final_score for run in es.finished] == [1.0, 2.0, 3.0]
    dp = read_experiment(_direct_path(tmp_path, "dp.sqlite", B, [0.1, 0.2]))
    outcomes = [
        (run.closest_reached_encoding, run.closest_reached_distance, run.closest_encoding,
         run.closest_distance, run.path_solved, run.finished)
        for run in dp.runs
    ]  # fmt: skip
    assert outcomes == [
        (A, 0.1, FLAT, 1.0, 2, True),
        (A, 0.2, FLAT, 1.1, 2, True),
        (FLAT, 0.9, FLAT, 0.9, 1, False),
    ]
    assert is_experiment_database(tmp_path / "es.sqlite")
    assert not is_experiment_database(tmp_path / "none.sqlite")


def test_runs_and_experiments_are_told_apart_by_their_marker(
    full_run: tuple[Path, str], tmp_path: Path
) -> None:
    es, run, text = _es_alone(tmp_path), full_run[0], _text_file(tmp_path)
    assert [is_experiment_database(path) for path in (es, run, text)] == [True, False, False]
    assert [is_run_database(path) for path in (es, run, text)] == [False, True, False]


def _damage(path: Path, sql: str) -> Path:
    with contextlib.closing(sqlite3.connect(path)) as conn:
        conn.execute(sql)
        conn.commit()
    return path


BAD_EXPERIMENTS = {
    "missing table": (
        lambda d: _damage(_es_alone(d), "DROP TABLE control_runs"),
        "damaged: it lacks its table control_runs",
    ),
    "no curriculum": (
        lambda d: _damage(_direct_path(d, "dp.sqlite", B, [0.1]), "DROP TABLE path_envs"),
        "damaged: it lacks its table path_envs",
    ),
    "missing column": (
        lambda d: _damage(_es_alone(d), "ALTER TABLE control_runs DROP COLUMN final_score"),
        "damaged: table control_runs lacks column(s) final_score",
    ),
    "unknown kind": (
        lambda d: _damage(_es_alone(d), "UPDATE experiment SET kind = 'es'"),
        "unknown experiment kind 'es'",
    ),
    "two rows": (
        lambda d: _damage(_es_alone(d), "INSERT INTO experiment SELECT * FROM experiment"),
        "table experiment has 2 rows, not 1",
    ),
    "bad encoding": (
        lambda d: _damage(_es_alone(d), "UPDATE experiment SET target_encoding = '{\"roughness\": -1}'"),
        "experiment.target_encoding is not an environment encoding (roughness: must not be negative",
    ),
    "no target": (
        lambda d: _damage(_es_alone(d), "UPDATE experiment SET target_encoding = NULL"),
        "experiment.target_encoding is empty: the experiment has no target",
    ),
    "bad closest": (
        lambda d: _damage(
            _es_alone(d), "UPDATE control_runs SET closest_encoding = '[1' WHERE run_index = 2"
        ),
        "control run 2's closest_encoding is not an environment encoding",
    ),
    "unknown config key": (
        lambda d: _damage(_es_alone(d), "UPDATE experiment SET config = '{\"sigmas\": 1}'"),
        "experiment.config is not a POET config",
    ),
    "config of another type": (
        lambda d: _damage(_es_alone(d), "UPDATE experiment SET config = '[1, 2]'"),
        "experiment.config is not a POET config",
    ),
    "a score as text": (
        lambda d: _damage(_es_alone(d), "UPDATE control_runs SET final_score = 'high' WHERE run_index = 1"),
        "control_runs.final_score of run 1 is 'high', not a number",
    ),
    "no target seed": (
        lambda d: _damage(_es_alone(d), "UPDATE experiment SET target_seed = NULL"),
        "experiment.target_seed of its row is None, not a whole number",
    ),
    "a curriculum step without its environment": (
        lambda d: _damage(_direct_path(d, "dp.sqlite", B, [0.1]), "UPDATE path_envs SET encoding = NULL"),
        "path_envs.encoding of row (0, 0) is None, not text",
    ),
    "not sqlite": (lambda d: _text_file(d), "not a control experiment database (file is not a database)"),
    "no marker": (
        lambda d: _damage(_es_alone(d), "DELETE FROM meta WHERE key = 'magic'"),
        "not a control experiment database (no marker)",
    ),
    "missing file": (lambda d: d / "none.sqlite", "no such database"),
}


def _text_file(folder: Path) -> Path:
    path = folder / "notes.sqlite"
    path.write_text("not a database\n")
    return path


@pytest.mark.parametrize("case", BAD_EXPERIMENTS, ids=list(BAD_EXPERIMENTS))
def test_a_bad_experiment_database_is_refused_in_one_line(tmp_path: Path, case: str) -> None:
    make, message = BAD_EXPERIMENTS[case]
    path = make(tmp_path)
    with pytest.raises(StoreError, match=re.escape(message)):
        read_experiment(path)
    code, out, err = poet("report", "--experiment", path, "--out", tmp_path / "report")
    assert code == 2 and out == "" and err.count("\n") == 1 and message in err, err
    assert err.startswith(f"poet report: {path}: ")
    if case not in ("no marker", "not sqlite"):  # status takes a file without the marker for a run
        code, out, err = poet("status", "--db", path)
        assert code == 2 and out == "" and err.count("\n") == 1 and message in err, err


@pytest.mark.parametrize(
    "damage",
    ["UPDATE run_state SET theta = x'00' WHERE run_index = 1", "DELETE FROM run_state WHERE run_index = 1"],
    ids=["agent fails its checksum", "no agent"],
)
def test_a_damaged_agent_does_not_hide_the_runs_results(tmp_path: Path, damage: str) -> None:
    """The report and ``poet status`` read what each run reached, never its agent (only the
    experiment command, going on from it, refuses the file)."""
    path = _damage(_es_alone(tmp_path), damage)
    assert [run.final_score for run in read_experiment(path).runs] == [1.0, 2.0, 3.0, 500.0]
    code, _, err = poet("report", "--experiment", path, "--out", tmp_path / "report")
    assert code == 0, err
    code, out, err = poet("status", "--db", path)
    assert code == 0 and "run 1 (seed 101)" in out, err


# ------------------------------------------------------------------ the report over runs and experiments


def _cells(page_html: str, first: str, table: int = 0) -> list[str]:
    """The other cells of the row whose first cell is ``first``, in the ``table``-th table having one."""
    rows = re.findall(rf"<tr><td>{re.escape(first)}</td>(.*?)</tr>", page_html)
    assert len(rows) > table, first
    return re.findall(r"<td[^>]*>(.*?)</td>", rows[table])


def _experiments(folder: Path) -> list:
    return [
        read_experiment(_es_alone(folder)),
        # challenging targets: distances 0.1, 0.2, 0.3; very challenging: 0.4, 0.5, 0.6
        read_experiment(_direct_path(folder, "dp-a.sqlite", A, [0.1, 0.2, 0.3], target_env_id=1)),
        read_experiment(_direct_path(folder, "dp-b.sqlite", B, [0.4, 0.5, 0.6], target_env_id=2)),
    ]


def test_iterations_to_solve_a_child_is_the_mean_wait_of_the_solved_children(tmp_path: Path) -> None:
    """A child made at 1 and solved at 9 waited 8, one made at 2 and solved at 4 waited 2: 5.0;
    the first environment (no parent) and an unsolved child count nowhere."""
    first = env(0, FLAT, True)
    late = dataclasses.replace(env(1, A, True), parent_id=0, created=1, first_solved=9)
    soon = dataclasses.replace(env(2, B, True), parent_id=0, created=2, first_solved=4)
    unsolved = dataclasses.replace(env(3, C, False), parent_id=1, created=5)
    run = reported_run(summary("poet.sqlite", [first, late, soon, unsolved]))
    alone = reported_run(summary("alone.sqlite", [first, unsolved], "off"))
    assert (run.iterations_to_solve, alone.iterations_to_solve) == (5.0, None)
    text = page([run, alone], [], tmp_path)
    assert (_cells(text, "poet.sqlite")[-2], _cells(text, "alone.sqlite")[-2]) == ("5.0", "-")
    assert _cells(text, "iterations to solve a child") == ["5.0 (sd -, 5.0-5.0, n = 1)", "-"]


def test_the_report_shows_each_run_the_groups_spread_and_the_tests(tmp_path: Path) -> None:
    runs = [
        reported_run(summary("poet-1.sqlite", [env(0, FLAT, True), env(1, A, True)])),
        reported_run(summary("poet-2.sqlite", [env(0, A, True), env(1, B, True), env(2, C, True)], None)),
        reported_run(summary("off-1.sqlite", [env(0, FLAT, True), env(1, B, False)], "off")),
    ]
    text = page(runs, _experiments(tmp_path), tmp_path)
    # Each run: environments, solved, solved per class; poet-2 predates the setting: POET.
    assert _cells(text, "poet-1.sqlite")[:6] == ["POET", "9", "2", "2", "1", "0"]
    assert _cells(text, "poet-2.sqlite")[:7] == ["POET", "9", "3", "3", "1", "1", "1"]
    assert _cells(text, "off-1.sqlite")[-1] == "undefined: no challenging env solved"
    # Spread over POET's two runs: solved 2 and 3, sample sd 0.707; POET without transfer: one run.
    assert _cells(text, "solved")[:2] == ["2.5 (sd 0.7, 2.0-3.0, n = 2)", "1.0 (sd -, 1.0-1.0, n = 1)"]
    assert _cells(text, "coverage")[1] == "-"  # no run without transfer has a coverage
    # Class shares: poet-1 solved flat and A (50% below challenging, 50% challenging), poet-2 a third each.
    assert _cells(text, "challenging")[0] == "41.7 (sd 11.8, 33.3-50.0, n = 2)"
    assert "n too small: a group is empty (n = 6000 and 0)" in text  # 2 POET runs x 3,000 samples
    # ES alone: final scores [1, 2, 3] against POET's 4 (the closed form above) and against 230.
    es = _cells(text, "poet-run.sqlite env 7")
    assert es[2:6] == ["4.0", "4 (3 finished)", "1,000", "0"]  # the unfinished run's 500 counts nowhere
    assert es[6:8] == ["2.0 (sd 1.0, 1.0-3.0, n = 3)", "4.0"]
    assert es[8] == "t = -3.46, one-sided p = 0.03709 (less, n = 3)"
    t = (2.0 - 230.0) * math.sqrt(3)  # -394.9; the CDF with 2 degrees of freedom as above: 3.21e-6
    p_230 = 0.5 + t / (2 * math.sqrt(2 + t * t))
    assert es[9] == f"t = -395, one-sided p = {p_230:.2e} (less, n = 3)"
    assert es[9] == "t = -395, one-sided p = 3.21e-06 (less, n = 3)"
    # Direct path: distances by the target's class, tests against 0 and between classes (exact U).
    # The tests are on the closest reached (0.1, 0.2, 0.3); the closest solved (0.9 more) only beside.
    assert _cells(text, "challenging", table=1) == ["3", "0.200 (sd 0.100, 0.100-0.300, n = 3)",
                                                _t_text([0.1, 0.2, 0.3]),
                                                "1.100 (sd 0.100, 1.000-1.200, n = 3)"]  # fmt: skip
    assert (
        "<td>very challenging greater than challenging</td>"
        "<td>U = 9, one-sided p = 0.05 (greater, n = 3 and 3)</td>" in text
    )
    assert "extremely challenging greater than very challenging</td><td>n too small: a group is empty" in text
    for heading in (
        "POET runs",
        "ES alone against POET (Figures 3 and 4)",
        "Direct-path control against POET (Figure 6)",
    ):
        assert f"<h2>{heading}</h2>" in text
    for image in ("classes.png", "es-alone.png", "control-roses.png", "distances.png"):
        assert f'src="{image}"' in text and (tmp_path / image).stat().st_size > 0


def _t_text(values: list[float]) -> str:
    # mean 0.2, sd 0.1, t = 0.2 / (0.1 / sqrt 3) = 3.46; P(T > 2 sqrt 3) with 2 df = 0.03709, as above.
    assert one_sample_t(values, 0.0, "greater").p == pytest.approx(0.5 - math.sqrt(3 / 14))
    return "t = 3.46, one-sided p = 0.03709 (greater, n = 3)"


def test_poet_covers_better_than_a_run_without_transfer_that_solved_less(tmp_path: Path) -> None:
    # POET solved A, B and C, the run without transfer only A: every sample is at least as near to
    # POET's envs, and the ones near B and C nearer, so the one-sided test rejects clearly.
    runs = [
        reported_run(summary("poet.sqlite", [env(0, A, True), env(1, B, True), env(2, C, True)])),
        reported_run(summary("off.sqlite", [env(0, A, True)], "off")),
    ]
    assert np.all(runs[0].coverage.per_sample <= runs[1].coverage.per_sample)
    text = page(runs, [], tmp_path)
    (result,) = re.findall(r"smaller than without transfer&#x27;s</td><td>(.*?)</td>", text)
    found = re.fullmatch(r"U = (\S+), one-sided p = (\S+) \(less, n = 3000 and 3000\)", result)
    statistic, p = found.groups()
    assert float(p) < 1e-6 and float(statistic) < 3000 * 3000 / 2
    assert "No es-alone experiment given (--experiment)." in text


# ------------------------------------------------------------------ poet report over real runs


def _challenging_copy(db: Path, folder: Path) -> Path:
    """A copy of the small run in which env 0 is course A (challenging), solved at every iteration."""
    return copy_run(
        db,
        folder / "challenging.sqlite",
        f"UPDATE environments SET encoding = '{json.dumps(A.to_dict())}' WHERE env_id = 0; "
        "UPDATE scores SET score = 300.0, reached_end = 1 WHERE env_id = 0",
    )


def test_poet_report_over_two_runs_and_two_experiments(full_run: tuple[Path, str], tmp_path: Path) -> None:
    db, _ = full_run
    copy = _challenging_copy(db, tmp_path)
    es, dp = _es_alone(tmp_path), _direct_path(tmp_path, "dp.sqlite", B, [0.4, 0.5])
    out = tmp_path / "report"
    code, printed, err = poet(
        "report", "--db", db, "--db", copy, "--experiment", es, "--experiment", dp, "--out", out
    )
    assert code == 0 and printed == f"wrote {out / 'index.html'}\n", err
    text = (out / "index.html").read_text(encoding="utf-8")
    with RunReader.open(db) as reader:
        run = summarize(reader)
    # The small run solves nothing challenging: no coverage.  Its copy solved A (env 0) and what the
    # run solved; its coverage is every sample's distance to A, the only covering env.
    assert not covering(run.environments)
    assert _cells(text, db.name)[2:4] == [str(len(run.environments)), str(len(run.solved))]
    assert _cells(text, db.name)[-1] == "undefined: no challenging env solved"
    samples = class_samples()
    to_a = sum(float(np.sum(nearest_distances(samples[name], [A]))) for name in COVERED_CLASSES)
    assert _cells(text, copy.name)[-1] == f"{to_a:.1f}"
    assert _cells(text, copy.name)[4] == "1"  # one challenging env solved
    assert _cells(text, "coverage")[0] == f"{to_a:.1f} (sd -, {to_a:.1f}-{to_a:.1f}, n = 1)"
    assert "t = -3.46, one-sided p = 0.03709 (less, n = 3)" in text  # ES alone [1, 2, 3] against POET's 4
    for image in ("classes.png", "es-alone.png", "control-roses.png", "distances.png"):
        assert f'src="{image}"' in text
        assert_real_png(out / image)


def test_poet_report_puts_a_run_without_transfer_in_its_own_group(
    full_run: tuple[Path, str], transfer_off_run: Path, tmp_path: Path
) -> None:
    """The group comes from the stored config: the small run is POET, its --transfer off twin
    POET without transfer, each with its own spread column."""
    db, _ = full_run
    out = tmp_path / "report"
    code, _, err = poet("report", "--db", db, "--db", transfer_off_run, "--out", out)
    assert code == 0, err
    text = (out / "index.html").read_text(encoding="utf-8")
    assert _cells(text, db.name)[0] == "POET"
    assert _cells(text, transfer_off_run.name)[0] == "POET without transfer"
    assert "POET: mean (sd, min-max, n)" in text and "POET without transfer: mean (sd, min-max, n)" in text


REPORT_USAGE = {
    "experiment as a run": (
        ("--db", "{es}"),
        "{es}: is an experiment database: give it with --experiment, not --db",
    ),
    "run as an experiment": (
        ("--experiment", "{db}"),
        "{db}: is a POET run database: give it with --db, not --experiment",
    ),
    "nothing to report": ((), "give --db (a POET run) or --experiment (an experiment database)"),
    "one run's options": (
        ("--db", "{db}", "--db", "{db}", "--max-solved", "2"),
        "belong to the report of one run",
    ),
    "not a run among runs": (("--db", "{db}", "--db", "{text}"), "not a POET run database"),
}


@pytest.mark.parametrize("case", REPORT_USAGE, ids=list(REPORT_USAGE))
def test_poet_report_refuses_a_wrong_database_in_one_line(
    full_run: tuple[Path, str], tmp_path: Path, case: str
) -> None:
    places = {"db": full_run[0], "es": _es_alone(tmp_path), "text": _text_file(tmp_path)}
    arguments, message = REPORT_USAGE[case]
    code, out, err = poet("report", *(a.format(**places) for a in arguments), "--out", tmp_path / "report")
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert err.startswith("poet report: ") and message.format(**places) in err, err
    assert not (tmp_path / "report").exists()
