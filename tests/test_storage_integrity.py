"""The database's defences: the main file holds every commit, damage is refused, schemas upgrade.

Each test damages or ages a real database the way a disk or an old release would, and
checks that the store refuses it in one line and leaves its bytes as they were.
"""

from __future__ import annotations

import logging
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from analysis.cli import main as poet_main
from coordinator import cli as coordinator_cli
from coordinator.algorithm.poet import initial_state
from coordinator.algorithm.state import IterationRecord, Score
from coordinator.config import PoetConfig
from coordinator.storage import SCHEMA_VERSION, DamagedDatabase, RunStore, StoreError, schema
from coordinator.storage import store as store_module
from coordinator.storage.files import FULL_RETRY_S
from coordinator.storage.integrity import CHECKSUMMED
from coordinator.storage.reader import RunReader

CONFIG = PoetConfig.of(population=8, noise_size=2**18)


def _record(state, iteration: int) -> IterationRecord:
    state.iteration = iteration + 1
    return IterationRecord(
        iteration,
        state,
        changed_pairs=list(state.pairs),
        scores=[Score(iteration, 0, float(iteration), 10, False)],
        snapshots=list(state.pairs),
    )


def _run(path: Path, iterations: int = 3) -> RunStore:
    """An open store with ``iterations`` committed iterations, the pair's theta changed by each."""
    store = RunStore.create(path, CONFIG)
    state = initial_state(CONFIG)
    for iteration in range(iterations):
        state.pairs[0].theta = state.pairs[0].theta + 0.5
        store.commit_iteration(_record(state, iteration))
    return store


def _closed_run(path: Path, iterations: int = 3) -> Path:
    _run(path, iterations).close()
    return path


def test_the_main_file_alone_holds_every_committed_iteration(tmp_path: Path) -> None:
    store = _run(tmp_path / "run.sqlite")  # still open: as if the coordinator had been killed now
    try:
        copy = tmp_path / "copy.sqlite"
        shutil.copy(store.path, copy)  # the -wal is not copied
        reader = RunStore.open(copy, readonly=True)
        try:
            assert reader.last_iteration() == 2
            np.testing.assert_array_equal(
                reader.load_state().pairs[0].theta, store.load_state().pairs[0].theta
            )
        finally:
            reader.close()
    finally:
        store.close()


def test_a_clean_close_empties_the_wal_even_with_a_reader_attached(tmp_path: Path) -> None:
    store = _run(tmp_path / "run.sqlite")
    reader = sqlite3.connect(store.path)  # keeps SQLite from deleting the -wal at the writer's close
    try:
        reader.execute("SELECT count(*) FROM scores").fetchall()
        store.close()
        wal = tmp_path / "run.sqlite-wal"
        assert not wal.exists() or wal.stat().st_size == 0
    finally:
        reader.close()


def _overwrite_first(path: Path, value: bytes, at: int, length: int = 64, fill: int = 0) -> None:
    """Overwrite with ``fill`` ``length`` bytes of the file, ``at`` bytes into where ``value`` is stored.

    The stored value is found by its 32 bytes from ``at`` on (random floats or a header:
    nowhere else in the file).
    """
    data = bytearray(path.read_bytes())
    where = data.index(value[at : at + 32])
    data[where : where + length] = bytes([fill]) * length
    path.write_bytes(bytes(data))


def _latest_theta(path: Path) -> bytes:
    conn = sqlite3.connect(path)
    try:
        return conn.execute("SELECT theta FROM pairs WHERE env_id = 0").fetchone()[0]
    finally:
        conn.close()


def test_zeroed_bytes_inside_a_theta_are_refused_and_nothing_is_written(tmp_path: Path) -> None:
    path = _closed_run(tmp_path / "run.sqlite")
    _overwrite_first(
        path, _latest_theta(path), at=8000
    )  # the pair's theta (its latest snapshot holds other bytes)
    before = path.read_bytes()
    with pytest.raises(
        DamagedDatabase, match=r"damaged: pairs\.theta of the row with env_id 0 fails its checksum"
    ):
        RunStore.open(path)
    assert path.read_bytes() == before
    reader = RunStore.open(path, readonly=True)  # readers check each blob they read
    try:
        with pytest.raises(DamagedDatabase, match="pairs.theta"):
            reader.load_state()
        with pytest.raises(DamagedDatabase, match="pairs.theta"):
            RunReader(reader).agent(0)
    finally:
        reader.close()


def test_a_damaged_snapshot_is_refused_when_read(tmp_path: Path) -> None:
    path = tmp_path / "run.sqlite"
    store = _run(path)
    first = store.db.execute("SELECT theta FROM snapshots WHERE iteration = 0").fetchone()[0]
    store.close()
    _overwrite_first(path, first, at=8000)
    reader = RunStore.open(path, readonly=True)
    try:
        with pytest.raises(DamagedDatabase, match=r"snapshots\.theta of the row with env_id 0, iteration 0"):
            RunReader(reader).agent(0, iteration=0)
        assert RunReader(reader).agent(0, iteration=1).iteration == 1  # the others are whole
    finally:
        reader.close()
    with pytest.raises(DamagedDatabase, match="snapshots.theta"):
        RunStore.open(path)  # a coordinator checks every blob before it resumes


def test_a_bad_optimizer_state_is_one_line_not_a_traceback(tmp_path: Path) -> None:
    path = _closed_run(tmp_path / "run.sqlite")
    conn = sqlite3.connect(path)
    optimizer = conn.execute("SELECT optimizer FROM pairs").fetchone()[0]
    conn.close()
    _overwrite_first(path, optimizer, at=0, length=16, fill=0xFF)  # its header
    with pytest.raises(DamagedDatabase, match=r"pairs\.optimizer of the row with env_id 0"):
        RunStore.open(path)


def test_a_truncated_database_is_refused_by_every_reader(tmp_path: Path, capsys) -> None:
    path = _closed_run(tmp_path / "run.sqlite", iterations=6)
    with open(path, "r+b") as file:
        file.truncate(path.stat().st_size - 1000)
    before = path.read_bytes()
    with pytest.raises(DamagedDatabase, match="not a whole number of its 4096-byte pages"):
        RunStore.open(path)
    with pytest.raises(DamagedDatabase, match="restore a copy made by `poet backup`"):
        RunStore.open(path, readonly=True)
    assert poet_main(["status", "--db", str(path)]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"poet status: {path}: damaged") and error.count("\n") == 1
    assert path.read_bytes() == before


def test_a_page_check_failure_is_refused(tmp_path: Path) -> None:
    path = _closed_run(tmp_path / "run.sqlite", iterations=6)
    conn = sqlite3.connect(path)
    root = conn.execute("SELECT rootpage FROM sqlite_master WHERE name = 'scores'").fetchone()[0]
    conn.close()
    data = bytearray(path.read_bytes())
    page = (root - 1) * 4096
    data[page + 8 : page + 12] = b"\xff\xff\xff\xff"  # the scores table's root page: a bad cell pointer
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedDatabase, match="damaged: SQLite"):
        RunStore.open(path, readonly=True)


def as_version_1(path: Path) -> None:
    """Turn a database into what release 1 wrote: no checksum columns, no bans table."""
    conn = sqlite3.connect(path)
    for table, (_, columns) in CHECKSUMMED.items():
        for _, checksum_column in columns:
            conn.execute(f"ALTER TABLE {table} DROP COLUMN {checksum_column}")
    conn.execute("DROP TABLE bans")
    conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()


def _dump(path: Path) -> list[str]:
    conn = sqlite3.connect(path)
    try:
        return list(conn.iterdump())
    finally:
        conn.close()


def test_an_older_schema_is_upgraded_after_a_backup(tmp_path: Path) -> None:
    path = tmp_path / "run.sqlite"
    store = _run(path)
    digest, state = store.state_digest(), store.load_state()
    store.close()
    as_version_1(path)
    old = _dump(path)
    with pytest.raises(StoreError, match="schema version 1 is from an older release; resume it once"):
        RunStore.open(path, readonly=True)
    upgraded = RunStore.open(path)
    try:
        assert upgraded.state_digest() == digest  # the same state, the same checksums
        np.testing.assert_array_equal(upgraded.load_state().pairs[0].theta, state.pairs[0].theta)
        assert upgraded.db["meta"].get("schema_version")["value"] == str(SCHEMA_VERSION)
        assert upgraded.bans() == []
    finally:
        upgraded.close()
    assert _dump(tmp_path / "run.sqlite.schema-1.backup") == old


def test_a_failed_upgrade_leaves_the_database_as_it_was(tmp_path: Path, monkeypatch) -> None:
    path = _closed_run(tmp_path / "run.sqlite")
    as_version_1(path)
    old = _dump(path)

    real_upgrade = schema.UPGRADES[1]

    def half_done(db) -> None:
        real_upgrade(db)
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setitem(schema.UPGRADES, 1, half_done)
    with pytest.raises(StoreError, match="cannot write the schema upgrade"):
        RunStore.open(path)
    assert _dump(path) == old
    monkeypatch.undo()
    second = RunStore.open(path)  # the lock went with the failed open; the upgrade now succeeds
    second.close()
    assert (tmp_path / "run.sqlite.schema-1.backup.2").exists()  # the first backup is never overwritten


def test_a_newer_schema_is_refused_naming_both_versions(tmp_path: Path) -> None:
    path = _closed_run(tmp_path / "run.sqlite")
    conn = sqlite3.connect(path)
    conn.execute("UPDATE meta SET value = '7' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    before = path.read_bytes()
    for readonly in (False, True):
        with pytest.raises(
            StoreError,
            match=f"schema version 7 was written by a newer release; this one reads version {SCHEMA_VERSION}",
        ):
            RunStore.open(path, readonly=readonly)
    assert path.read_bytes() == before


def test_a_full_disk_waits_for_space_and_loses_nothing(tmp_path: Path, caplog) -> None:
    store = _run(tmp_path / "run.sqlite", iterations=1)
    pages = store.db.execute("PRAGMA page_count").fetchone()[0]
    store.db.execute(f"PRAGMA max_page_count = {pages}")  # SQLite's own "disk full" (SQLITE_FULL)
    waits: list[float] = []

    def space_returns_on_the_third_wait(seconds: float) -> None:
        waits.append(seconds)
        if len(waits) == 3:
            store.db.execute("PRAGMA max_page_count = 1073741823")

    store.full_disk_sleep = space_returns_on_the_third_wait
    state = store.load_state()
    state.pairs[0].theta = state.pairs[0].theta + 1.0
    with caplog.at_level(logging.WARNING, logger="poet.storage"):
        store.commit_iteration(_record(state, 1))
    assert waits == [FULL_RETRY_S] * 3
    messages = [record.getMessage() for record in caplog.records]
    assert sum("disk full: cannot write iteration 1" in m for m in messages) == 1  # once a minute at most
    assert any("disk space again: wrote iteration 1" in m for m in messages)
    np.testing.assert_array_equal(store.load_state().pairs[0].theta, state.pairs[0].theta)
    store.close()


def test_a_full_disk_while_stopping_fails_at_once(tmp_path: Path) -> None:
    store = _run(tmp_path / "run.sqlite", iterations=1)
    pages = store.db.execute("PRAGMA page_count").fetchone()[0]
    store.db.execute(f"PRAGMA max_page_count = {pages}")
    store.wait_for_space = False
    store.full_disk_sleep = lambda seconds: pytest.fail("waited while stopping")
    state = store.load_state()
    with pytest.raises(StoreError, match="cannot write iteration 1 .database or disk is full"):
        store.commit_iteration(_record(state, 1))
    assert store.last_iteration() == 0
    store.close()


def _counting_checks(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Every structural check and checksum pass the store runs, in order."""
    calls: list[str] = []
    for name in ("quick_check", "verify_checksums"):
        real = getattr(store_module, name)
        monkeypatch.setattr(
            store_module, name, lambda *a, name=name, real=real: (calls.append(name), real(*a))[1]
        )
    return calls


def test_a_resume_checks_its_database_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The coordinator's first look checks the file whole; its writer's open, the file unchanged
    since, does not check it again (1.3 s a GiB)."""
    db = _closed_run(tmp_path / "run.sqlite")
    calls = _counting_checks(monkeypatch)
    stored = coordinator_cli._stored_run(db)
    assert calls == ["quick_check", "verify_checksums"]
    RunStore.open(db, checked_as=stored.checked_as).close()
    assert calls == ["quick_check", "verify_checksums"]


def test_a_database_written_after_the_first_look_is_checked_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = _closed_run(tmp_path / "run.sqlite")
    stored = coordinator_cli._stored_run(db)
    with sqlite3.connect(db) as conn:  # someone else's write between the look and the lock
        conn.execute("UPDATE pairs SET theta_crc = theta_crc + 1")
    conn.close()
    calls = _counting_checks(monkeypatch)
    with pytest.raises(DamagedDatabase, match="theta"):
        RunStore.open(db, checked_as=stored.checked_as)
    assert calls == ["quick_check", "verify_checksums"]


def test_status_and_backup_of_a_damaged_blob_name_the_damaged_file(tmp_path: Path, capsys) -> None:
    """``poet status`` printed a digest of a run whose theta failed its checksum, and ``poet backup``
    named its own temporary file: both refuse, naming the run's file."""
    path = _closed_run(tmp_path / "run.sqlite")
    _overwrite_first(path, _latest_theta(path), at=8000)
    assert poet_main(["status", "--db", str(path)]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"poet status: {path}: damaged: pairs.theta") and error.count("\n") == 1
    assert poet_main(["backup", "--db", str(path), "--out", str(tmp_path / "copy.sqlite")]) == 2
    error = capsys.readouterr().err
    assert f"{path}: damaged: pairs.theta" in error and ".tmp" not in error
    assert not (tmp_path / "copy.sqlite").exists()


def test_a_run_killed_before_its_first_commit_is_named_so(tmp_path: Path, capsys) -> None:
    """Its first transaction was in the -wal, which went: the 4 KiB left is no run, but not foreign."""
    path = tmp_path / "run.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.close()  # the file's header page, in WAL mode, and not a table
    assert path.stat().st_size == 4096
    for reader in (lambda: RunStore.open(path, readonly=True), lambda: RunStore.open(path)):
        with pytest.raises(StoreError, match="killed before its first commit"):
            reader()
    assert poet_main(["status", "--db", str(path)]) == 2
    assert f"remove {path} and start the run again" in capsys.readouterr().err
