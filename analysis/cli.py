"""``poet``: look at a run, running or finished (read-only access to its database)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from coordinator.status import format_status, status
from coordinator.store import StoreError


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poet", description=__doc__.splitlines()[0])
    commands = p.add_subparsers(dest="command", required=True)
    show = commands.add_parser("status", help="iteration, environments, scores, transfers, state digest")
    show.add_argument("--db", required=True, type=Path, help="the run's SQLite file")
    show.add_argument("--json", action="store_true", help="print JSON instead of text")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        report = status(args.db)
    except StoreError as error:
        print(f"poet {args.command}: {error}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2) if args.json else format_status(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
