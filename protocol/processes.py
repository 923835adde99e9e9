"""Process plumbing both programs need: the package version and parent-death signals."""

from __future__ import annotations

import ctypes
import signal
import sys
from importlib.metadata import PackageNotFoundError, version

PACKAGE = "poet-zenoh"
_PR_SET_PDEATHSIG = 1


def package_version() -> str:
    """This installation's version; hello compares it so both sides run the same code."""
    try:
        return version(PACKAGE)
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown"


def die_with_parent() -> None:
    """On Linux, have the kernel SIGTERM this process when its parent dies, even by SIGKILL.

    Child processes (local workers, rollout processes) must not outlive the program that
    started them; elsewhere the callers' own parent checks have to do.
    """
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):
            pass
