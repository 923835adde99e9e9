"""Whole POET runs through the real service: 2 local workers, short episodes, low thresholds."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from small_run import ITERATIONS, coordinator, finish, finish_failing

from coordinator.status import status
from coordinator.storage import STATE_TABLES, RunStore
from coordinator.storage.store import STATE_ROWS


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
    assert f"reached --iterations {ITERATIONS}; the run is complete in {db}" in output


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
    proc = coordinator(db, tmp_path / "cache")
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
    resumed = finish(coordinator(db, tmp_path / "cache"))
    assert _differing_tables(db, full_run[0]) == []
    assert status(db)["state_digest"] == status(full_run[0])["state_digest"], resumed[-2000:]


def _differing_tables(a: Path, b: Path) -> list[str]:
    """Names of the POET state tables whose rows differ between two runs (for a readable failure)."""
    first, second = RunStore.open(a, readonly=True), RunStore.open(b, readonly=True)
    try:
        differing = []
        for table, order in STATE_TABLES.items():
            query = f"SELECT * FROM {table} WHERE {STATE_ROWS.get(table, '1')} ORDER BY {order}"
            rows = [list(store.db.execute(query)) for store in (first, second)]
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
    proc = coordinator(db, db.parent / "cache", "--population", "16")
    output = finish_failing(proc)
    assert "different config" in output and "--population: 8 -> 16" in output
    assert db.read_bytes() == before


def test_not_a_poet_database_is_refused(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.sqlite"
    bogus.write_bytes(b"just some text, not SQLite at all" * 10)
    output = finish_failing(coordinator(bogus, tmp_path / "cache"))
    assert "not a POET run database" in output
    assert bogus.read_bytes() == b"just some text, not SQLite at all" * 10


def test_status_says_while_it_runs_that_a_run_is_insecure(tmp_path: Path) -> None:
    db = tmp_path / "insecure.sqlite"
    proc = coordinator(db, tmp_path / "cache", "--insecure")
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


def test_a_run_without_transfer_never_records_one(transfer_off_run: Path) -> None:
    """--transfer off through the real service: children are still admitted (each with its
    parent's test score), but no transfer of any kind is ever attempted."""
    store = RunStore.open(transfer_off_run, readonly=True)
    try:
        assert store.config.transfer is False
        assert list(store.db.query("SELECT * FROM transfers")) == []
        admitted = list(store.db.query("SELECT * FROM children WHERE fate = 'admitted'"))
        assert admitted, "no child admitted: the run does not show the rule"
        assert all(row["transfer_score"] == row["parent_score"] for row in admitted)
    finally:
        store.close()
