"""``poet ARGS`` run in the test's own process, and its CSV files read, for the analysis command's tests."""

from __future__ import annotations

import contextlib
import csv
import io
from pathlib import Path

from analysis.cli import main


def poet(*args: object) -> tuple[int, str, str]:
    """``poet ARGS`` in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(arg) for arg in args])
        except SystemExit as exit:  # argparse's usage errors
            code = exit.code
    return code, out.getvalue(), err.getvalue()


def csv_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file ``poet`` wrote, by column name."""
    with path.open(newline="", encoding="utf-8") as file:
        return list(csv.DictReader(file))
