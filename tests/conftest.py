"""Lets tests import their helpers (``gym_reference``, ``small_run``) by module name; shared fixtures."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from small_run import coordinator, finish  # noqa: E402  (needs the path above)


@pytest.fixture(scope="session")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The small run, uninterrupted, to its end: the reference that interrupted runs must equal."""
    root = tmp_path_factory.mktemp("poet")
    db = root / "full.sqlite"
    return db, finish(coordinator(db, root / "cache"))


@pytest.fixture(scope="session")
def transfer_off_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small run with ``--transfer off`` (POET without transfer), to its end."""
    root = tmp_path_factory.mktemp("poet-off")
    db = root / "off.sqlite"
    finish(coordinator(db, root / "cache", "--transfer", "off"))
    return db
