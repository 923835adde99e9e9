"""The checks a coordinator makes on its database's files before it hands out any work."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from coordinator.storage import StoreError, WriterLock, check_writable
from coordinator.storage.files import companions

not_as_root = pytest.mark.skipif(os.geteuid() == 0, reason="root may write files without write permission")


def test_a_missing_or_wrong_folder_is_named(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match=f"the folder {tmp_path / 'nope'} does not exist"):
        check_writable(tmp_path / "nope" / "run.sqlite")
    (tmp_path / "file").write_text("")
    with pytest.raises(StoreError, match="is not a folder"):
        check_writable(tmp_path / "file" / "run.sqlite")
    (tmp_path / "run.sqlite").mkdir()
    with pytest.raises(StoreError, match="is not a file"):
        check_writable(tmp_path / "run.sqlite")


@not_as_root
@pytest.mark.parametrize("which", [0, 1, 2], ids=["database", "wal", "shm"])
def test_each_unwritable_file_of_the_database_is_named(tmp_path: Path, which: int) -> None:
    db = tmp_path / "run.sqlite"
    files = [db, *companions(db)]
    for file in files:
        file.write_bytes(b"")
    files[which].chmod(0o444)  # an unwritable -shm once ended in SIGBUS inside SQLite
    with pytest.raises(StoreError, match=f"{files[which]}: not writable by this user"):
        check_writable(db)


@not_as_root
def test_an_unwritable_folder_is_named(tmp_path: Path) -> None:
    folder = tmp_path / "locked"
    folder.mkdir(mode=0o555)
    with pytest.raises(StoreError, match=f"cannot write in {folder}"):
        check_writable(folder / "run.sqlite")


def test_the_lock_refuses_a_second_writer_and_tidies_up_after_a_run_never_made(tmp_path: Path) -> None:
    db = tmp_path / "run.sqlite"
    first = WriterLock.acquire(db)
    with pytest.raises(StoreError, match="another coordinator is running this run"):
        WriterLock.acquire(db)
    first.release()
    assert not (tmp_path / "run.sqlite.lock").exists()  # no database was created: no litter
    db.write_bytes(b"")  # now the run exists
    WriterLock.acquire(db).release()
    assert (tmp_path / "run.sqlite.lock").exists()  # beside an existing run the lock file stays
