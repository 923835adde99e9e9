"""The loop POET and the paper's control experiments share: step, commit once vouched for, undo a ban.

A ``Stepper`` computes one step at a time (a POET iteration, or a round of ES steps of
every control run) from the state its store holds; the ``Driver`` queues each step's
record for commit (``commits.PendingCommits``) and, when the rollouts say that workers
were banned (``ResultsRevoked``), undoes every step that used their results, has the
stepper reload its state from the store and goes on: the run ends as an honest run would.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from coordinator.algorithm.commits import PendingCommits, Store
from coordinator.service import ResultsRevoked, Rollouts

log = logging.getLogger("poet.loop")


@dataclass(frozen=True)
class Stepped:
    """One computed step: the record its store commits, and how many jobs it ran."""

    record: Any
    jobs: int


class Stepper(Protocol):
    """What the driver steps."""

    def finished(self) -> bool:
        """Whether no step is left to compute."""

    def step(self) -> Stepped:
        """Compute the next step from the current state (and move the state on)."""

    def reload(self) -> None:
        """Take the state again from the store (after a rewind)."""


class Driver:
    """Steps a stepper to its end, every step committed once its results are vouched for."""

    def __init__(
        self,
        stepper: Stepper,
        store: Store,
        rollouts: Rollouts,
        on_step: Callable[[Any, int], None] | None = None,
    ) -> None:
        """``on_step(record, uncommitted)`` after each step is queued (``uncommitted``: how many wait)."""
        self.stepper = stepper
        self.rollouts = rollouts
        self.commits = PendingCommits(store, rollouts)
        self.on_step = on_step
        self.rewinds = 0  # times a ban made the loop go back

    def run(self) -> None:
        """Step until the stepper is finished, every step committed."""
        self.resume()
        while True:
            try:
                while not self.stepper.finished():
                    self._step()
                self.commits.flush()
                return
            except ResultsRevoked as revoked:
                self._rewind(revoked.workers)

    def resume(self) -> None:
        """Undo what banned workers left in the store (a coordinator stopped between a ban and its rewind)."""
        if self.commits.undo_banned() is not None:
            self.stepper.reload()
            log.warning("results of banned workers were in the store: recomputing from before the first")

    def step(self) -> Any | None:
        """One step, queued for commit: its record, or None if a ban sent the run back instead."""
        try:
            return self._step()
        except ResultsRevoked as revoked:
            self._rewind(revoked.workers)
            return None

    def _step(self) -> Any:
        stepped = self.stepper.step()
        self.commits.add(stepped.record, self.rollouts.result_mark, stepped.jobs)
        if self.on_step is not None:
            self.on_step(stepped.record, len(self.commits))
        return stepped.record

    def _rewind(self, banned: frozenset[str]) -> None:
        """Drop everything the banned workers' results reached, and go on from before it."""
        dropped, kept = self.commits.undo(banned)
        self.rewinds += 1
        self.stepper.reload()
        self.rollouts.rewound(banned)
        back = "the last commit" if kept is None else f"before step {kept + 1}"
        log.warning(
            "a banned worker's results were in use: %d computed steps dropped; recomputing from %s",
            dropped,
            back,
        )
