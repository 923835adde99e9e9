"""The small POET run that process-level tests share: every part of POET within a few seconds.

``coordinator`` starts ``poet-coordinator`` on it (2 local workers, a free loopback
port, its own namespace); ``finish`` waits for a clean exit; ``next_iteration`` reads
its progress lines, so a test acts at a known point of the run without sleeping.
"""

from __future__ import annotations

import contextlib
import os
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.status import status
from poet_zenoh.testing import free_endpoint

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


def coordinator(db: Path, cache: Path, *extra: str) -> subprocess.Popen:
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


def finish(proc: subprocess.Popen, timeout: float = 240) -> str:
    try:
        output, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        output, _ = proc.communicate()
        pytest.fail(f"coordinator did not finish:\n{output[-3000:]}")
    assert proc.returncode == 0, output[-3000:]
    return output


def finish_failing(proc: subprocess.Popen, code: int = 2) -> str:
    """The output of a coordinator that must exit with ``code`` at start-up."""
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == code, output
    assert "Traceback" not in output, output
    return output


PROGRESS_LINE = re.compile(r"^iteration (\d+) \|")


def next_line(proc: subprocess.Popen, pattern: str) -> str:
    """Read the coordinator's output up to the first line containing ``pattern`` (fails at its end)."""
    for line in proc.stdout:
        if pattern in line:
            return line
    pytest.fail(f"the coordinator ended (exit {proc.wait()}) without printing {pattern!r}")


def next_iteration(proc: subprocess.Popen, at_least: int) -> int:
    """Read the coordinator's output up to the progress line of an iteration >= ``at_least``."""
    for line in proc.stdout:
        match = PROGRESS_LINE.match(line)
        if match and int(match.group(1)) >= at_least:
            return int(match.group(1))
    pytest.fail(f"the coordinator ended (exit {proc.wait()}) before iteration {at_least}")


def copy_run(db: Path, copy: Path, change: str | None = None) -> Path:
    """A consistent copy of a run (SQLite's backup), with the SQL ``change`` (statements) applied."""
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as source:
        with contextlib.closing(sqlite3.connect(copy)) as target:
            source.backup(target)
            if change:
                target.executescript(change)
    return copy


def digest(db: Path) -> str:
    return status(db)["state_digest"]
