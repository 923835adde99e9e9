"""Whole runs at the edges of their disk: a lost -wal, a backup while running, a second
coordinator, a full disk, a read-only mount, and start-up failures in one line.

Every run is the shared small run (``small_run``); a run that survives an accident must
end with the uninterrupted run's state digest. The tmpfs tests need root (mounts) and
skip elsewhere with that reason.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from poet_command import poet
from small_run import coordinator, digest, finish, finish_failing, next_iteration, next_line
from test_storage_integrity import as_version_1

from analysis.cli import main as poet_main
from coordinator.storage import RunStore
from coordinator.storage.files import companions


def _last_committed(db: Path) -> int | None:
    store = RunStore.open(db, readonly=True)
    try:
        return store.last_iteration()
    finally:
        store.close()


def test_a_killed_run_resumes_from_its_main_file_alone(full_run: tuple[Path, str], tmp_path: Path) -> None:
    db = tmp_path / "killed.sqlite"
    proc = coordinator(db, tmp_path / "cache")
    try:
        shown = next_iteration(proc, 4)  # printed once iteration `shown` is committed
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    for companion in companions(db):  # lost, or never copied
        companion.unlink(missing_ok=True)
    assert _last_committed(db) == shown
    finish(coordinator(db, tmp_path / "cache"))
    assert digest(db) == digest(full_run[0])


def test_a_running_run_is_backed_up_and_not_run_twice(full_run: tuple[Path, str], tmp_path: Path) -> None:
    db, copy = tmp_path / "live.sqlite", tmp_path / "copy.sqlite"
    proc = coordinator(db, tmp_path / "cache")
    try:
        next_iteration(proc, 3)
        second = finish_failing(coordinator(db, tmp_path / "cache"))
        assert "another coordinator is running this run" in second
        assert poet_main(["backup", "--db", str(db), "--out", str(copy)]) == 0
    finally:
        finish(proc)
    assert _last_committed(copy) >= 3
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".copy")] == []  # no temporary left
    finish(coordinator(copy, tmp_path / "cache"))  # the copy resumes to the same outcome
    assert digest(copy) == digest(db) == digest(full_run[0])


def test_a_damaged_database_is_refused_before_anything_starts(
    full_run: tuple[Path, str], tmp_path: Path
) -> None:
    db = tmp_path / "damaged.sqlite"
    data = bytearray(full_run[0].read_bytes())
    store = RunStore.open(full_run[0], readonly=True)
    theta = store.db.execute("SELECT theta FROM pairs ORDER BY env_id").fetchone()[0]
    store.close()
    at = data.index(theta[4000:4064])
    data[at : at + 64] = bytes(64)
    db.write_bytes(bytes(data))
    output = finish_failing(coordinator(db, tmp_path / "cache"))
    assert f"{db}: damaged: pairs.theta of the row with env_id 0 fails its checksum" in output
    assert "workers on other machines join" not in output  # refused before the endpoint opened
    assert db.read_bytes() == bytes(data)


def test_a_run_of_the_older_schema_is_upgraded_and_resumed(
    full_run: tuple[Path, str], tmp_path: Path
) -> None:
    db = tmp_path / "old.sqlite"
    proc = coordinator(db, tmp_path / "cache")
    try:
        next_iteration(proc, 3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    as_version_1(db)
    output = finish(coordinator(db, tmp_path / "cache"))
    assert "upgraded schema 1 -> 2; the old database is kept in" in output
    assert (tmp_path / "old.sqlite.schema-1.backup").exists()
    assert digest(db) == digest(full_run[0])


def test_a_missing_folder_is_one_line_before_anything_starts(tmp_path: Path) -> None:
    output = finish_failing(coordinator(tmp_path / "nowhere" / "run.sqlite", tmp_path / "cache"))
    assert f"the folder {tmp_path / 'nowhere'} does not exist" in output
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes read-only files (the tmpfs tests cover root)")
def test_an_unwritable_database_is_refused_before_any_work(
    full_run: tuple[Path, str], tmp_path: Path
) -> None:
    db = tmp_path / "readonly.sqlite"
    db.write_bytes(full_run[0].read_bytes())
    db.chmod(0o444)
    output = finish_failing(coordinator(db, tmp_path / "cache"))
    assert f"{db}: not writable by this user" in output and "iteration" not in output


def test_a_folder_given_as_the_database_is_named_so(tmp_path: Path) -> None:
    code, out, err = poet("status", "--db", tmp_path)
    assert (code, out, err) == (2, "", f"poet status: {tmp_path}: is a folder, not a database\n")


@contextmanager
def _in_a_folder_this_user_cannot_write(source: Path) -> Iterator[Path]:
    """A copy of ``source`` (its main file alone, as a checkpointed run leaves it) in a folder
    the test then cannot write: made read-only for a user, seen as another user for root."""
    folder = Path(tempfile.mkdtemp())  # pytest's folders are the owner's only: another user could not read
    db = folder / "run.sqlite"
    db.write_bytes(source.read_bytes())
    try:
        if os.geteuid() != 0:
            folder.chmod(0o555)
            yield db
        else:
            folder.chmod(0o755)
            os.seteuid(65534)
            try:
                yield db
            finally:
                os.seteuid(0)
    finally:
        folder.chmod(0o755)
        shutil.rmtree(folder)


def test_a_database_in_a_folder_this_user_cannot_write_is_named_so(full_run: tuple[Path, str]) -> None:
    """SQLite reads a WAL database only by writing its -shm beside it: say that, not "not a database"."""
    assert poet("status", "--db", full_run[0])[0] == 0  # the same file, where it is (imports done as root)
    with _in_a_folder_this_user_cannot_write(full_run[0]) as db:
        code, out, err = poet("status", "--db", db)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert f"{db}: cannot read it here: SQLite must write its run.sqlite-shm beside it" in err


@contextmanager
def _tmpfs(where: Path, size: str) -> Iterator[Path]:
    if os.geteuid() != 0:
        pytest.skip("needs root (mounts a tmpfs)")
    where.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=True)


def _fill(path: Path) -> None:
    """Write ``path`` until its file system has no space left."""
    with open(path, "wb", buffering=0) as file:
        block = bytes(64 * 1024)
        while True:
            try:
                file.write(block)
            except OSError as error:
                assert error.errno == errno.ENOSPC
                break
        for size in (4096, 512, 1):  # the last partial blocks
            try:
                while True:
                    file.write(bytes(size))
            except OSError:
                pass


def _filled_after_iteration_2(disk: Path, cache: Path) -> tuple[subprocess.Popen, str]:
    """A coordinator on ``disk``, the disk filled once iteration 2 is shown, and its "disk full" line."""
    proc = coordinator(disk / "run.sqlite", cache)
    try:
        next_iteration(proc, 2)
        _fill(disk / "filler")
        return proc, next_line(proc, "disk full: cannot write")
    except BaseException:
        proc.kill()
        proc.communicate()
        raise


def test_a_full_disk_pauses_the_run_until_space_returns(full_run: tuple[Path, str], tmp_path: Path) -> None:
    with _tmpfs(tmp_path / "small", "8m") as disk:
        db = disk / "run.sqlite"
        proc, waiting = _filled_after_iteration_2(disk, tmp_path / "cache")
        try:
            assert "MiB free" in waiting and "retried every 5 s" in waiting
            (disk / "filler").unlink()
            next_line(proc, "disk space again")
        finally:
            output = finish(proc)
        assert "Traceback" not in output
        assert digest(db) == digest(full_run[0])


def test_a_run_stopped_while_its_disk_is_full_names_what_it_keeps(
    full_run: tuple[Path, str], tmp_path: Path
) -> None:
    with _tmpfs(tmp_path / "small", "8m") as disk:
        db = disk / "run.sqlite"
        proc, _ = _filled_after_iteration_2(disk, tmp_path / "cache")
        proc.send_signal(signal.SIGTERM)  # stopped while it waits for space
        output, _ = proc.communicate(timeout=60)
        assert proc.returncode == 130, output
        kept = _last_committed(db)
        assert f"interrupted; {db} keeps iterations up to {kept}" in output and "Traceback" not in output
        (disk / "filler").unlink()
        finish(coordinator(db, tmp_path / "cache"))
        assert digest(db) == digest(full_run[0])


def test_a_run_that_cannot_start_on_a_full_disk_leaves_nothing_behind(tmp_path: Path) -> None:
    with _tmpfs(tmp_path / "full", "1m") as disk:
        _fill(disk / "filler")
        output = finish_failing(coordinator(disk / "run.sqlite", tmp_path / "cache"), code=1)
        assert "No space left on device" in output or "database or disk is full" in output
        assert sorted(p.name for p in disk.iterdir()) == ["filler"]


def test_a_read_only_mount_is_named_and_still_readable(full_run: tuple[Path, str], tmp_path: Path) -> None:
    with _tmpfs(tmp_path / "ro", "8m") as disk:
        db = disk / "run.sqlite"
        db.write_bytes(full_run[0].read_bytes())
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        output = finish_failing(coordinator(db, tmp_path / "cache"))
        assert f"{disk} is on a read-only file system" in output
        assert poet_main(["status", "--db", str(db)]) == 0
        assert poet_main(["backup", "--db", str(db), "--out", str(tmp_path / "copy.sqlite")]) == 0
        assert digest(db) == digest(tmp_path / "copy.sqlite") == digest(full_run[0])
