"""Iterations computed but not committed yet: each waits until the results it used are vouched for.

With verification on, a remote worker's result is only trusted once a later job of
that worker has been checked on another worker (``coordinator.service.verification``).
The loop goes on computing meanwhile; an iteration is written to the database only
when every result up to its *mark* (the service's result count when it ended) is
vouched for, so a committed iteration never holds a result that may still turn out
to be a lie.  If a worker is caught, the service raises ``ResultsRevoked``, the
uncommitted iterations are dropped and recomputed from the last commit, and the run
ends as an honest run would.  With only trusted workers, or verification off, every
iteration is committed at once, as without this queue.

The queue is short: with ``SOFT_LAG`` iterations waiting, the results holding the
oldest back are checked at once; at ``MAX_LAG`` the loop waits for them.  So a
killed coordinator recomputes at most ``MAX_LAG`` iterations more than it would
without verification.
"""

from __future__ import annotations

from collections import deque

from coordinator.service import RolloutService
from coordinator.store import IterationRecord, RunStore

SOFT_LAG = 2
MAX_LAG = 4


class PendingCommits:
    """Computed iterations in order, each with its mark, committed once vouched for."""

    def __init__(self, store: RunStore, service: RolloutService) -> None:
        self.store = store
        self.service = service
        self._records: deque[tuple[IterationRecord, int]] = deque()

    def __len__(self) -> int:
        return len(self._records)

    def add(self, record: IterationRecord, mark: int) -> None:
        """Queue a computed iteration and commit what can be; may block at ``MAX_LAG``."""
        self._records.append((record, mark))
        self.commit_ready()
        if len(self._records) >= SOFT_LAG:
            self.service.request_vouch(self._records[0][1])
        if len(self._records) >= MAX_LAG:
            self.service.wait_vouched(self._records[0][1])
            self.commit_ready()

    def commit_ready(self) -> None:
        """Commit, oldest first, every queued iteration whose results are all vouched for."""
        while self._records and self.service.vouched_through(self._records[0][1]):
            self.store.commit_iteration(self._records.popleft()[0])

    def flush(self) -> None:
        """Wait until every queued iteration is vouched for and committed."""
        if self._records:
            self.service.wait_vouched(self._records[-1][1])
            self.commit_ready()

    def drop(self) -> int:
        """Forget the queued iterations (their results were revoked); returns how many."""
        dropped = len(self._records)
        self._records.clear()
        return dropped
