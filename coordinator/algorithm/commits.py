"""Iterations computed but not committed yet: each waits until the results it used are vouched for.

With verification on, a remote worker's result is only trusted once a later job of
that worker has been checked on another worker (``coordinator.service.verification``).
The loop goes on computing meanwhile; an iteration is written to the database only
when every result up to its *mark* (the service's result count when it ended) is
vouched for, so a committed iteration never holds a result that may still turn out
to be a lie.  If a worker is caught, the service raises ``ResultsRevoked``: the
uncommitted iterations are dropped, and so is every committed one from the first
that used a result of the banned worker on (each commit records the remote workers
whose results it used: ``coordinator.storage.history``); the loop recomputes from
there and the run ends as an honest run would.  With only trusted workers, or
verification off, every iteration is committed at once, as without this queue.

The queue is short.  With ``lag`` iterations waiting, the results holding the oldest
back are checked at once (one *forced* check per worker that has any); at twice that
the loop waits for them.  A forced check vouches for everything its worker did in
those iterations, so they cost about (remote workers) / (lag x jobs per iteration)
more jobs: ``lag`` is chosen so that this is about the verify fraction itself,
``remote workers / (fraction x jobs per iteration)``, between ``MIN_LAG`` and
``MAX_LAG``.  A killed coordinator recomputes at most ``2 x lag`` iterations more than
it would without verification.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Protocol

from coordinator.service import Rollouts

MIN_LAG = 2
MAX_LAG = 32


class Store(Protocol):
    """Where committed iterations go: a POET run's ``RunStore``, or a control experiment's store,
    whose iterations are rounds of ES steps."""

    def commit_iteration(self, record: Any, contributors: frozenset[str]) -> None: ...

    def rewind_before(self, workers: frozenset[str]) -> int | None: ...

    def bans(self) -> list[dict[str, Any]]: ...


class PendingCommits:
    """Computed iterations in order, each with its mark, committed once vouched for."""

    def __init__(self, store: Store, service: Rollouts) -> None:
        self.store = store
        self.service = service
        self._records: deque[tuple[Any, int, frozenset[str]]] = deque()

    def __len__(self) -> int:
        return len(self._records)

    def add(self, record: Any, mark: int, jobs: int) -> None:
        """Queue a computed iteration (that ran ``jobs`` jobs) and commit what can be; may block.

        The remote workers whose results it used are those that returned any since the last one."""
        self._records.append((record, mark, self.service.take_contributors()))
        self.commit_ready()
        lag = self.lag(jobs)
        if len(self._records) >= lag:
            self.service.request_vouch(self._records[0][1])
        if len(self._records) >= 2 * lag:
            self.service.wait_vouched(self._records[0][1])
            self.commit_ready()

    def lag(self, jobs: int) -> int:
        """Iterations allowed to wait before their results are checked at once (module docstring)."""
        fraction, remote = self.service.verify_fraction, self.service.remote_workers
        if fraction == 0 or remote == 0:
            return MIN_LAG
        return min(MAX_LAG, max(MIN_LAG, math.ceil(remote / (fraction * max(jobs, 1)))))

    def commit_ready(self) -> None:
        """Commit, oldest first, every queued iteration whose results are all vouched for."""
        while self._records and self.service.vouched_through(self._records[0][1]):
            record, _, contributors = self._records.popleft()
            self.store.commit_iteration(record, contributors)

    def flush(self) -> None:
        """Wait until every queued iteration is vouched for and committed."""
        if self._records:
            self.service.wait_vouched(self._records[-1][1])
            self.commit_ready()

    def undo(self, workers: frozenset[str]) -> tuple[int, int | None]:
        """Forget the queued iterations, and every committed one from the first that used results
        of ``workers`` (banned) on; returns how many were queued, and the last iteration the store
        keeps (-1: none) or None if no commit held their results (the last commit stays)."""
        dropped = len(self._records)
        self._records.clear()
        self.service.take_contributors()  # those of the iteration the revocation cut short
        return dropped, self.store.rewind_before(workers)

    def undo_banned(self) -> int | None:
        """At start-up: undo what workers the store lists as banned left in it (a coordinator stopped
        between a ban and its rewind); returns the last iteration kept, or None if nothing changed."""
        return self.store.rewind_before(frozenset(ban["worker_id"] for ban in self.store.bans()))
