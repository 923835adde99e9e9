"""The database's files on disk: can they be written, who holds them, and waiting out a full disk.

A coordinator checks all of this before it hands out any work, so that a run that
cannot be stored fails in its first second with one line, not after an iteration of
rollouts (or, for an unwritable ``-shm``, with SIGBUS inside SQLite).
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

from coordinator.storage.errors import StoreError

log = logging.getLogger("poet.storage")

FULL_RETRY_S = 5.0  # a full disk: seconds between attempts to commit
LOCK_TRIES = 10  # ... and a lock someone holds: attempts 0.1 s apart (a reader's probe is brief)
FULL_LOG_PERIOD_S = 60.0  # ... and between lines saying so


def companions(path: Path) -> list[Path]:
    """SQLite's files beside a WAL database: the log and its shared-memory index."""
    return [path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")]


FileState = tuple[tuple[int, int, int] | None, tuple[int, int, int] | None]


def file_state(path: Path) -> FileState:
    """The database's and its -wal's identity, size and modification time (None: absent or,
    for the -wal, empty: a reader makes an empty one where there was none).

    Equal states mean nothing wrote to either in between (readers touch only the -shm),
    so what was checked then holds now.
    """

    def one(file: Path) -> tuple[int, int, int] | None:
        try:
            status = file.stat()
        except FileNotFoundError:
            return None
        return (status.st_ino, status.st_size, status.st_mtime_ns)

    wal = one(companions(path)[0])
    return one(path), wal if wal and wal[1] else None


def on_read_only_mount(folder: Path) -> bool:
    """Whether ``folder`` is on a file system mounted read-only."""
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def check_writable(path: Path) -> None:
    """StoreError naming the problem if a coordinator could not write the run at ``path``."""
    folder = path.parent
    if not folder.exists():
        raise StoreError(f"{path}: the folder {folder} does not exist (create it first)")
    if not folder.is_dir():
        raise StoreError(f"{path}: {folder} is not a folder")
    if path.exists() and not path.is_file():
        raise StoreError(f"{path}: is not a file")
    if on_read_only_mount(folder):
        raise StoreError(
            f"{path}: {folder} is on a read-only file system; the coordinator writes the run there "
            "(poet status, report and backup can read it where it is)"
        )
    if not os.access(folder, os.W_OK | os.X_OK):
        raise StoreError(
            f"{path}: cannot write in {folder} (permission denied; SQLite keeps its log beside the database)"
        )
    for file in [path, *companions(path)]:
        if file.exists() and not os.access(file, os.R_OK | os.W_OK):
            raise StoreError(f"{file}: not writable by this user (permission denied)")


def lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


class WriterLock:
    """Exclusive use of a run by one coordinator: a second one is refused, never corrupting it.

    Whether a coordinator runs a run is whether its lock is held (``held``): unlike the
    age of its last live update, this is true the moment it stops, and while it is too
    busy to write.
    """

    def __init__(self, path: Path, file: IO, created: bool) -> None:
        self.path = path
        self._file: IO | None = file
        self._created = created

    @classmethod
    def acquire(cls, path: Path) -> WriterLock:
        lock = lock_path(path)
        created = not lock.exists()
        try:
            file = open(lock, "a")
        except OSError as error:
            raise StoreError(f"{lock}: cannot create the run's lock file ({error.strerror})") from None
        for attempt in range(LOCK_TRIES):
            try:
                fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return cls(path, file, created)
            except BlockingIOError:
                if attempt + 1 < LOCK_TRIES:
                    time.sleep(0.1)
        file.close()
        raise StoreError(
            f"{path}: another coordinator is running this run (it holds {lock}); "
            "stop it first, or watch it with `poet status`"
        )

    @staticmethod
    def held(path: Path) -> bool | None:
        """Whether a coordinator holds the run's lock now (None: its lock file cannot be read); a
        reader's probe, creating nothing and holding a shared lock for an instant."""
        try:
            file = open(lock_path(path))
        except FileNotFoundError:
            return False
        except OSError:
            return None
        with file:
            try:
                fcntl.flock(file, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(file, fcntl.LOCK_UN)
            return False

    def release(self) -> None:
        """Let go; a lock file made for a run that was never created is removed again."""
        if self._file is None:
            return
        if self._created and not self.path.exists():
            Path(self._file.name).unlink(missing_ok=True)
        self._file.close()
        self._file = None


def free_space(folder: Path) -> str:
    """Free space on ``folder``'s file system, for messages."""
    try:
        return f"{shutil.disk_usage(folder).free / 2**20:.1f} MiB free"
    except OSError:
        return "free space unknown"


class DiskFullWait:
    """Waits between attempts at a write that found the disk full, saying so once a minute."""

    def __init__(
        self,
        path: Path,
        what: str,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path, self.what = path, what
        self._sleep, self._clock = sleep, clock
        self._started: float | None = None
        self._logged_at = -FULL_LOG_PERIOD_S

    def __call__(self) -> None:
        now = self._clock()
        if self._started is None:
            self._started = now
        if now - self._logged_at >= FULL_LOG_PERIOD_S:
            self._logged_at = now
            log.warning(
                "disk full: cannot write %s to %s (%s, waiting %.0f s so far); kept in memory and "
                "retried every %g s until there is space (Ctrl-C stops, keeping what is committed)",
                self.what,
                self.path,
                free_space(self.path.parent),
                now - self._started,
                FULL_RETRY_S,
            )
        self._sleep(FULL_RETRY_S)

    def done(self) -> None:
        """Say that the write went through, if it had to wait."""
        if self._started is not None:
            log.warning(
                "disk space again: wrote %s to %s after %.0f s",
                self.what,
                self.path,
                self._clock() - self._started,
            )
