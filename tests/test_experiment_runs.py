"""The paper's control experiments as commands, through the real service (2 local workers).

The target is the last environment of the shared small POET run (``full_run``); the
experiments are tiny (population 8, 60-step episodes as in that run).  Each killed
experiment must resume to exactly the rows of an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from poet_command import poet
from small_run import copy_run, finish, finish_failing, next_line

from coordinator.experiments.lineage import lineage_budget
from coordinator.storage import RunStore
from coordinator.storage.reader import RunReader
from poet_zenoh.testing import free_endpoint

RESULT_TABLES = {
    "control_runs": "run_index",
    "control_scores": "run_index, es_step",
    "path_envs": "run_index, env_index",
    "run_state": "run_index",
}


def experiment(db: Path, cache: Path, *args: object) -> subprocess.Popen:
    command = [sys.executable, "-m", "coordinator", "--db", str(db), "--listen", free_endpoint()]
    command += ["--local-workers", "2", "--namespace", f"poet/test-{os.getpid()}-{db.stem}"]
    command += [str(arg) for arg in args]
    env = {**os.environ, "POET_CACHE_DIR": str(cache)}
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def rows(db: Path, table: str, order: str = "rowid") -> list[dict]:
    conn = sqlite3.connect(db)
    conn.row_factory = sqlite3.Row
    try:
        return [dict(row) for row in conn.execute(f"SELECT * FROM {table} ORDER BY {order}")]
    finally:
        conn.close()


def last_env(run_db: Path) -> int:
    return max(row["env_id"] for row in rows(run_db, "environments"))


def es_alone_args(run_db: Path) -> list[object]:
    """The small run solves nothing (60 steps never reach the end): its targets are unsolved."""
    return [
        "--experiment",
        "es-alone",
        "--target",
        run_db,
        "--target-env",
        last_env(run_db),
        "--unsolved-target",
    ]


def direct_path_args(run_db: Path) -> list[object]:
    target = ["--target", run_db, "--target-env", last_env(run_db), "--unsolved-target"]
    return ["--experiment", "direct-path", *target, "--runs", 2]


@pytest.fixture(scope="module")
def es_alone_run(full_run: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("es-alone")
    db = root / "es.sqlite"
    output = finish(experiment(db, root / "cache", *es_alone_args(full_run[0]), "--runs", 2, "--es-steps", 8))
    return db, output


@pytest.fixture(scope="module")
def direct_path_run(full_run: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("direct-path")
    db = root / "dp.sqlite"
    return db, finish(experiment(db, root / "cache", *direct_path_args(full_run[0])))


def test_poet_status_shows_an_experiment_and_each_run(
    full_run: tuple[Path, str], es_alone_run: tuple[Path, str]
) -> None:
    """Told apart from a run by its marker: the target, the budget, and each run's stored outcome."""
    db, _ = es_alone_run
    code, text, err = poet("status", "--db", db)
    assert code == 0, err
    head, target, *lines = text.splitlines()
    assert head == f"{db}: es-alone, 2 of 2 runs finished, budget 8 ES steps a run"
    assert target.startswith(f"target: env {last_env(full_run[0])} of {full_run[0]} (seed ")
    stored = rows(db, "control_runs", "run_index")
    assert [line.split(":")[0].strip() for line in lines] == [
        f"run {row['run_index']} (seed {row['seed']})" for row in stored
    ]
    assert all(
        f"{row['es_steps']} ES steps, best {row['best_score']:.1f}" in line
        for row, line in zip(stored, lines)
    )
    code, text, _ = poet("status", "--db", db, "--json")
    report = json.loads(text)
    assert code == 0 and [run["final_score"] for run in report["runs"]] == [
        row["final_score"] for row in stored
    ]


def test_poet_report_reads_the_databases_the_experiments_wrote(
    full_run: tuple[Path, str],
    es_alone_run: tuple[Path, str],
    direct_path_run: tuple[Path, str],
    tmp_path: Path,
) -> None:
    """The report's reader against the writer's own files, not a copy of the schema."""
    (es, _), (dp, _) = es_alone_run, direct_path_run
    out = tmp_path / "report"
    code, _, err = poet("report", "--db", full_run[0], "--experiment", es, "--experiment", dp, "--out", out)
    assert code == 0, err
    text = (out / "index.html").read_text(encoding="utf-8")
    for db in (es, dp):
        assert f"{len(rows(db, 'control_runs'))} ({len(rows(db, 'control_runs'))} finished)" in text
    finals = [run["final_score"] for run in rows(es, "control_runs")]
    mean = sum(finals) / len(finals)
    assert f"{mean:.1f} (sd " in text  # the ES runs' final scores, as stored
    assert "No es-alone experiment given" not in text and "No direct-path experiment given" not in text


def test_es_alone_stores_what_the_contract_says(
    full_run: tuple[Path, str], es_alone_run: tuple[Path, str]
) -> None:
    run_db, (db, output) = full_run[0], es_alone_run
    target = last_env(run_db)
    (row,) = rows(db, "experiment")
    env = next(e for e in rows(run_db, "environments") if e["env_id"] == target)
    scores = [s for s in rows(run_db, "scores") if s["env_id"] == target]
    assert not any(s["reached_end"] for s in scores)  # never solved: POET's score is its latest
    latest = max(scores, key=lambda s: s["iteration"])
    store = RunStore.open(run_db, readonly=True)
    run_config = json.loads(store.config.to_json())
    store.close()
    assert (row["kind"], row["target_db"], row["target_env_id"]) == ("es-alone", str(run_db), target)
    assert json.loads(row["target_encoding"]) == json.loads(env["encoding"])
    assert (row["target_seed"], row["poet_score"], row["budget_es_steps"]) == (
        env["seed"],
        latest["score"],
        8,
    )
    assert json.loads(row["config"]) == run_config  # the run's ES settings, unchanged
    scores = rows(db, "control_scores", "run_index, es_step")
    assert [(s["run_index"], s["es_step"], s["env_index"]) for s in scores] == [
        (run, step, 0)
        for run in (0, 1)
        for step in range(9)  # 8 steps, then the agent they made
    ]
    runs = rows(db, "control_runs", "run_index")
    assert len({run["seed"] for run in runs}) == 2
    for run in runs:
        mine = [s["score"] for s in scores if s["run_index"] == run["run_index"]]
        assert (run["es_steps"], run["finished"], run["reached_target"]) == (8, 1, 0)
        assert (run["best_score"], run["final_score"]) == (max(mine), mine[-1])
        assert (run["closest_encoding"], run["closest_distance"]) == (
            None,
            None,
        )  # 60 steps never reach the end
    assert rows(db, "path_envs") == []
    assert scores[0]["score"] != scores[9]["score"]  # different initial agents
    assert "step 8 | 0 running, 2 finished" in output
    assert "every run is finished; the experiment is complete in" in output


def _kill_after_first_round(proc: subprocess.Popen) -> None:
    try:
        next_line(proc, "step 0 |")
        assert proc.poll() is None, "the experiment ended before it could be killed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()


def _same_results(db: Path, reference: Path) -> None:
    for table, order in RESULT_TABLES.items():
        assert rows(db, table, order) == rows(reference, table, order), table
    first, second = (rows(path, "experiment")[0] for path in (db, reference))
    first.pop("created_at"), second.pop("created_at")
    assert first == second


def test_a_killed_es_alone_experiment_resumes_to_the_same_rows(
    full_run: tuple[Path, str], es_alone_run: tuple[Path, str], tmp_path: Path
) -> None:
    db = tmp_path / "es.sqlite"
    args = [*es_alone_args(full_run[0]), "--runs", 2, "--es-steps", 8]
    _kill_after_first_round(experiment(db, tmp_path / "cache", *args))
    assert len(rows(db, "control_scores")) < 16, "nothing was left to resume"
    finish(experiment(db, tmp_path / "cache", *args))
    _same_results(db, es_alone_run[0])


def test_direct_path_walks_towards_the_target_within_the_lineage_budget(
    full_run: tuple[Path, str], direct_path_run: tuple[Path, str]
) -> None:
    run_db, db = full_run[0], direct_path_run[0]
    with RunReader.open(run_db) as run:
        budget = lineage_budget(run, last_env(run_db)).es_steps
    (row,) = rows(db, "experiment")
    assert row["kind"] == "direct-path" and row["budget_es_steps"] == budget
    scores = rows(db, "control_scores", "run_index, es_step")
    for run in rows(db, "control_runs", "run_index"):
        path = [
            p for p in rows(db, "path_envs", "run_index, env_index") if p["run_index"] == run["run_index"]
        ]
        mine = [s for s in scores if s["run_index"] == run["run_index"]]
        assert json.loads(path[0]["encoding"]) == json.loads(rows(db, "path_envs")[0]["encoding"])
        assert json.loads(path[0]["encoding"])["roughness"] == 0.0 and path[0]["started_es_step"] == 0
        # Each score is on the environment the run was on at that step.
        starts = [p["started_es_step"] for p in path]
        assert [s["env_index"] for s in mine] == [
            sum(1 for start in starts if start <= s["es_step"]) - 1 for s in mine
        ]
        # The small run's threshold (-200) moves a run on after every step until the target.
        assert starts == list(range(len(path)))
        assert (run["es_steps"], run["finished"]) == (budget, 1) or run["reached_target"] == 1
        assert run["closest_distance"] is not None and run["closest_encoding"] is not None
        # Every environment it moved on from was reached (-200), and every solved one too: none is closer.
        assert run["closest_reached_distance"] <= run["closest_distance"]


def test_a_killed_direct_path_experiment_resumes_to_the_same_outcome(
    full_run: tuple[Path, str], direct_path_run: tuple[Path, str], tmp_path: Path
) -> None:
    db = tmp_path / "dp.sqlite"
    _kill_after_first_round(experiment(db, tmp_path / "cache", *direct_path_args(full_run[0])))
    assert len(rows(db, "control_scores")) < len(rows(direct_path_run[0], "control_scores")), (
        "nothing to resume"
    )
    finish(experiment(db, tmp_path / "cache", "--experiment", "direct-path"))  # --db alone goes on
    _same_results(db, direct_path_run[0])


def test_a_direct_path_run_scores_the_agent_its_last_step_made_and_stops_there(
    full_run: tuple[Path, str], tmp_path: Path
) -> None:
    """The small run's threshold moves a run on after each step, so a budget of 2 steps takes it
    to its third environment; the agent made by the last step is scored there (that is the
    agent with the budget's steps behind it), and nothing moves on after it."""
    db = tmp_path / "short.sqlite"
    args = [*direct_path_args(full_run[0])[:-2], "--runs", 1, "--budget", 2]
    output = finish(experiment(db, tmp_path / "cache", *args))
    ((run),) = rows(db, "control_runs")
    scores = rows(db, "control_scores", "es_step")
    assert [(s["es_step"], s["env_index"]) for s in scores] == [(0, 0), (1, 1), (2, 2)]
    assert (run["es_steps"], run["finished"]) == (2, 1)
    assert run["best_score"] == run["final_score"] == scores[-1]["score"]  # the only score on env 2
    assert [p["started_es_step"] for p in rows(db, "path_envs", "env_index")] == [0, 1, 2]
    assert f"2 ES steps, best {scores[-1]['score']:.1f}, final" in output


def test_another_experiment_on_the_same_database_is_refused(
    full_run: tuple[Path, str], es_alone_run: tuple[Path, str]
) -> None:
    db = es_alone_run[0]
    before = db.read_bytes()
    proc = experiment(db, db.parent / "cache", *es_alone_args(full_run[0]), "--runs", 3, "--es-steps", 8)
    output = finish_failing(proc)
    assert "holds another experiment: runs: 2 -> 3" in output
    assert db.read_bytes() == before


def test_a_poet_run_given_as_the_experiments_database_is_refused_untouched(
    full_run: tuple[Path, str], tmp_path: Path
) -> None:
    run = copy_run(full_run[0], tmp_path / "run.sqlite")
    before = run.read_bytes()
    args = ("--experiment", "es-alone", "--target", full_run[0], "--target-env", "0", "--unsolved-target")
    output = finish_failing(experiment(run, tmp_path / "cache", *args))
    assert f"{run}: is a POET run database: give a new --db for the experiment" in output
    assert run.read_bytes() == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--experiment", "es-only", "--target", "{run}", "--target-env", "0"],
            "--experiment: must be one of",
        ),
        (["--experiment", "es-alone", "--target", "{run}", "--target-env", "999"], "no environment 999"),
        (["--experiment", "es-alone", "--target", "{run}", "--target-env", "0"], "POET never solved env 0"),
        (
            [
                "--experiment",
                "es-alone",
                "--target-encoding",
                "{}",
                "--target-seed",
                "3",
                "--unsolved-target",
            ],
            "--unsolved-target goes with --target",
        ),
        (["--experiment", "es-alone", "--target", "missing.sqlite", "--target-env", "0"], "no such database"),
        (
            ["--experiment", "es-alone", "--target-encoding", "{roughness: 1", "--target-seed", "3"],
            "not valid JSON",
        ),
        (
            ["--experiment", "es-alone", "--target-encoding", '{"gap": 1}', "--target-seed", "3"],
            "unknown key",
        ),
        (
            ["--experiment", "es-alone", "--target", "{run}", "--target-env", "0", "--es-steps", "0"],
            "--es-steps: must be in [1, 2,147,483,647], got 0",
        ),
        (
            [
                "--experiment",
                "direct-path",
                "--target-encoding",
                "{}",
                "--target-seed",
                "3",
                "--budget",
                "9" * 23,
            ],
            "--budget: must be in [1, 2,147,483,647], got 99,999",
        ),
        (
            ["--experiment", "es-alone", "--target-encoding", "{}", "--target-seed", "3", "--runs", "1001"],
            "--runs: must be in [1, 1,000], got 1,001",
        ),
        (
            [
                "--experiment",
                "es-alone",
                "--target-encoding",
                "{}",
                "--target-seed",
                "3",
                "--population",
                "1" + "0" * 23,
            ],
            "--population: must be in [2, 1,048,576]",
        ),
        (
            ["--experiment", "es-alone", "--target-encoding", "[" * 100_000, "--target-seed", "3"],
            "--target-encoding: nested too deeply",
        ),
        (
            ["--experiment", "es-alone", "--target-encoding", "{}", "--target-seed", str(2**63)],
            "--target-seed: must be in [0, 2**63), got 9223372036854775808",
        ),
        (
            ["--experiment", "direct-path", "--target", "{run}", "--target-env", "0", "--es-steps", "5"],
            "use --budget",
        ),
        (["--experiment", "direct-path", "--target-encoding", "{}", "--target-seed", "3"], "needs --budget"),
        (["--target", "{run}", "--target-env", "0"], "--target is for --experiment runs"),
        (["--unsolved-target"], "--unsolved-target is for --experiment runs"),
        (["--target-env", "0"], "--target-env is for --experiment runs"),
        (["--runs", "0"], "--runs is for --experiment runs"),
    ],
)
def test_bad_experiment_arguments_exit_2_in_one_line(
    full_run: tuple[Path, str], tmp_path: Path, args: list[str], message: str
) -> None:
    db = tmp_path / "x.sqlite"
    proc = experiment(db, tmp_path / "cache", *(arg.replace("{run}", str(full_run[0])) for arg in args))
    output = finish_failing(proc)
    (line,) = [line for line in output.splitlines() if line.startswith("poet-coordinator:")]
    assert message in line, output
    assert not db.exists()
