"""Counting what the service drops or refuses, and saying so at most once a minute per reason.

A peer can send thousands of bad messages a second; logging each would let it fill the
disk (35 messages once wrote 8.4 MB of log).  Every event is counted by reason (the
counts reach ``poet status``), and each reason is logged at most once per
``LOG_PERIOD_S`` with the number seen since its last line and the latest example.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

LOG_PERIOD_S = 60.0


class Tally:
    """Counters by reason, each logged at most once per period."""

    def __init__(
        self, log: logging.Logger, period_s: float = LOG_PERIOD_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.log = log
        self.period_s = period_s
        self.counts: Counter[str] = Counter()
        self._clock = clock
        self._logged_at: dict[str, float] = {}
        self._unlogged: Counter[str] = Counter()
        self.lock = threading.Lock()  # the dispatcher and the params callback both count

    def count(self, reason: str, detail: str = "", n: int = 1, level: int = logging.WARNING) -> None:
        """Count ``n`` events of ``reason``; log a line if this reason was not logged this period."""
        with self.lock:
            seen = self._note(reason, n)
        if seen:
            self._log(reason, detail, seen, level)

    def _note(self, reason: str, n: int) -> int:
        """Count; the events to report now (0: this reason was reported within the period)."""
        self.counts[reason] += n
        self._unlogged[reason] += n
        now = self._clock()
        last = self._logged_at.get(reason)
        if last is not None and now - last < self.period_s:
            return 0
        self._logged_at[reason] = now
        seen, self._unlogged[reason] = self._unlogged[reason], 0
        return seen

    def _log(self, reason: str, detail: str, seen: int, level: int) -> None:
        first = seen == self.counts[reason]
        quiet = f"; more within {self.period_s:g} s are only counted" if first else ""
        self.log.log(
            level,
            "%s: %d since the last report, %d in all%s%s",
            reason.replace("_", " "),
            seen,
            self.counts[reason],
            f" (latest: {detail})" if detail else "",
            quiet,
        )
