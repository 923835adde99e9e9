"""``--smoke``: every benchmark's smallest run, seconds long, which the tests run so that none can rot.

Each benchmark module names the keys of the JSON line it prints in ``KEYS`` (dotted paths
into the line; ``*`` stands for every element of a list or every value of an object) and
passes its smallest arguments to ``parse_args``.  With ``--smoke`` those become the
defaults; arguments given beside it still win.  ``tests/test_benchmarks.py`` runs each
``python -m benchmarks.NAME --smoke`` and checks its line against its ``KEYS``; a smoke
run's figures mean nothing.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence


def parse_args(
    parser: argparse.ArgumentParser, smoke: Mapping[str, object], argv: Sequence[str] | None = None
) -> argparse.Namespace:
    """``parser``'s arguments, with ``smoke`` (destination -> value) as the defaults under ``--smoke``."""
    shown = ", ".join(f"{name}={value}" for name, value in smoke.items())
    text = f"the smallest run, for the tests; its figures mean nothing ({shown})"
    parser.add_argument("--smoke", action="store_true", help=text)
    args = parser.parse_args(argv)
    if args.smoke:
        unknown = set(smoke) - set(vars(args))
        if unknown:
            raise ValueError(f"smoke settings for arguments the parser lacks: {sorted(unknown)}")
        parser.set_defaults(**smoke)
        args = parser.parse_args(argv)
    return args
