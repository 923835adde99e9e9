"""Whole POET runs through the real service: 2 local workers, short episodes, low thresholds."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks.loopback import free_endpoint
from coordinator.status import status
from coordinator.storage import STATE_TABLES, RunStore

# Thresholds low enough that random agents reproduce, and an MC window that the
# parents of this seed meet on some children and not on others (scores near -2.1).
SMALL_RUN = [
    "--population",
    "8",
    "--max-steps",
    "60",
    "--capacity",
    "3",
    "--max-children",
    "6",
    "--max-admitted",
    "2",
    "--repro-threshold",
    "-200",
    "--mc-lower",
    "-2.15",
    "--mc-upper",
    "50",
    "--mutate-interval",
    "2",
    "--transfer-interval",
    "2",
    "--noise-size",
    "262144",
    "--seed",
    "3",
    "--snapshot-interval",
    "3",
]
ITERATIONS = 9


def _coordinator(db: Path, cache: Path, *extra: str) -> subprocess.Popen:
    command = [
        sys.executable,
        "-m",
        "coordinator",
        "--db",
        str(db),
        "--listen",
        free_endpoint(),
        "--local-workers",
        "2",
        "--namespace",
        f"poet/test-{os.getpid()}-{db.stem}",
        "--iterations",
        str(ITERATIONS),
        *SMALL_RUN,
        *extra,
    ]
    env = {**os.environ, "POET_CACHE_DIR": str(cache)}
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 240) -> str:
    try:
        output, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        output, _ = proc.communicate()
        pytest.fail(f"coordinator did not finish:\n{output[-3000:]}")
    assert proc.returncode == 0, output[-3000:]
    return output


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("poet")
    db = root / "full.sqlite"
    output = _finish(_coordinator(db, root / "cache"))
    return db, output


def test_small_run_goes_through_every_part_of_poet(full_run: tuple[Path, str]) -> None:
    db, output = full_run
    report = status(db)
    assert report["iteration"] == ITERATIONS - 1
    store = RunStore.open(db, readonly=True)
    rows = {
        name: list(store.db.query(f"SELECT * FROM {name}"))
        for name in ("environments", "children", "transfers", "scores")
    }
    store.close()
    fates = {row["fate"] for row in rows["children"]}
    assert {"admitted", "failed_mc"} <= fates, fates
    assert any(row["novelty"] is not None for row in rows["children"])
    assert any(env["archived_iteration"] is not None for env in rows["environments"]), "nothing archived"
    assert {row["kind"] for row in rows["transfers"]} == {"direct", "proposal"}
    # Invariants: capacity never exceeded, admitted children passed the MC, archive only grows.
    for t in range(ITERATIONS):
        active = [
            e
            for e in rows["environments"]
            if e["created_iteration"] <= t
            and (e["archived_iteration"] is None or e["archived_iteration"] > t)
        ]
        assert len(active) <= 3
        assert {s["env_id"] for s in rows["scores"] if s["iteration"] == t} == {e["env_id"] for e in active}
    for child in rows["children"]:
        if child["fate"] == "admitted":
            assert -2.15 <= child["transfer_score"] <= 50
            assert child["env_id"] is not None
    archived = [e["archived_iteration"] for e in rows["environments"] if e["archived_iteration"] is not None]
    assert all(a <= ITERATIONS - 1 for a in archived)
    # Every transfer attempt is recorded: each pair transfer round tries every ordered pair twice.
    for t in range(0, ITERATIONS, 2):
        pair_attempts = [r for r in rows["transfers"] if r["iteration"] == t and r["target_id"] is not None]
        active = {s["env_id"] for s in rows["scores"] if s["iteration"] == t}
        assert len(pair_attempts) == (2 * len(active) * (len(active) - 1) if len(active) > 1 else 0)
    assert "iteration 8" in output


def test_status_command(full_run: tuple[Path, str]) -> None:
    db, _ = full_run
    out = subprocess.run(
        [sys.executable, "-m", "analysis.cli", "status", "--db", str(db), "--json"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    report = json.loads(out)
    assert report["iteration"] == ITERATIONS - 1
    assert report["state_digest"] == status(db)["state_digest"]
    assert {"env_id", "encoding", "seed", "score", "solved", "status"} <= set(report["environments"][0])
    assert report["live"] is None, "a coordinator that has exited is not shown as running"
    text = subprocess.run(
        [sys.executable, "-m", "analysis.cli", "status", "--db", str(db)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert f"iteration {ITERATIONS - 1}" in text and "state_digest" in text


def test_killed_and_resumed_run_has_the_same_state_digest(full_run: tuple[Path, str], tmp_path: Path) -> None:
    db = tmp_path / "killed.sqlite"
    proc = _coordinator(db, tmp_path / "cache")
    deadline = time.monotonic() + 180
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if db.exists():
                try:
                    store = RunStore.open(db, readonly=True)
                    committed = store.last_iteration()
                    store.close()
                except Exception:  # the file is being created
                    committed = None
                if committed is not None and committed >= 1:
                    break
            try:  # a bounded wait on the process while the database is polled
                proc.wait(timeout=0.05)
            except subprocess.TimeoutExpired:
                pass
        assert proc.poll() is None, "the run ended before it could be killed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    resumed = _finish(_coordinator(db, tmp_path / "cache"))
    assert _differing_tables(db, full_run[0]) == []
    assert status(db)["state_digest"] == status(full_run[0])["state_digest"], resumed[-2000:]


def _differing_tables(a: Path, b: Path) -> list[str]:
    """Names of the POET state tables whose rows differ between two runs (for a readable failure)."""
    first, second = RunStore.open(a, readonly=True), RunStore.open(b, readonly=True)
    try:
        differing = []
        for table, order in STATE_TABLES.items():
            rows = [
                list(store.db.execute(f"SELECT * FROM {table} ORDER BY {order}")) for store in (first, second)
            ]
            if rows[0] != rows[1]:
                pairs = [(x, y) for x, y in zip(*rows) if x != y]
                differing.append((table, len(rows[0]), len(rows[1]), str(pairs[:1])[:300]))
        return differing
    finally:
        first.close()
        second.close()


def test_different_config_is_refused_and_the_database_left_untouched(full_run: tuple[Path, str]) -> None:
    db, _ = full_run
    before = db.read_bytes()
    proc = _coordinator(db, db.parent / "cache", "--population", "16")
    output = _finish_failing(proc)
    assert "different config" in output and "--population: 8 -> 16" in output
    assert db.read_bytes() == before


def _finish_failing(proc: subprocess.Popen) -> str:
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, output
    return output


def test_not_a_poet_database_is_refused(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.sqlite"
    bogus.write_bytes(b"just some text, not SQLite at all" * 10)
    output = _finish_failing(_coordinator(bogus, tmp_path / "cache"))
    assert "not a POET run database" in output
    assert bogus.read_bytes() == b"just some text, not SQLite at all" * 10


def test_status_says_while_it_runs_that_a_run_is_insecure(tmp_path: Path) -> None:
    db = tmp_path / "insecure.sqlite"
    proc = _coordinator(db, tmp_path / "cache", "--insecure")
    try:
        live = None
        deadline = time.monotonic() + 120
        while live is None and proc.poll() is None and time.monotonic() < deadline:
            try:  # a bounded wait on the process while the database is polled
                proc.wait(timeout=0.05)
            except subprocess.TimeoutExpired:
                pass
            if db.exists():
                try:
                    live = status(db)["live"]
                except Exception:  # the file is being created
                    live = None
        assert live is not None, "no live status while the run was running"
        assert live["security"].startswith("INSECURE: no authentication")
    finally:
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=60)
    assert "--insecure: no authentication" in output and "poet-worker --connect" in output
    assert "--insecure" in output.split("join with:")[1].splitlines()[0]
