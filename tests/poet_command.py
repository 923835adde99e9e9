"""``poet ARGS`` run in the test's own process, for the analysis command's tests."""

from __future__ import annotations

import contextlib
import io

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
