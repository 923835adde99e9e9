"""``python -m worker``: the same as ``poet-worker``."""

from worker.cli import main

if __name__ == "__main__":  # spawned worker processes import this module under another name
    raise SystemExit(main())
