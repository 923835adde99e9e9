"""Where POET's main thread spends its time: named phases that ``Poet`` opens around its work.

``Poet`` takes an optional ``phases`` object (``Phases``) and opens ``phases.phase(name)``
around each phase of an iteration: planning the jobs (drawing offsets, putting requests
on a plan), ES updates and proposals, novelty, commits, and waiting for a plan's
rollouts.  The default, ``NO_PHASES``, does nothing (one shared null context per
phase).  ``PhaseTimes`` adds up the main thread's CPU and wall seconds by phase; it is
how ``benchmarks.paper_scale`` measures the coordinator, through this interface rather
than by replacing the loop's functions.  A phase opened inside another is taken out of
the outer one, so each second counts in one phase only.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from typing import Any, Protocol

PLANNING = "planning"  # offsets drawn, parameters hashed and jobs made, for a plan
ES_UPDATES = "es_updates"  # ES steps' updates and the transfers' proposals
NOVELTY = "novelty"  # the children's novelty (MUTATE_ENVS)
COMMIT = "commit"  # an iteration written to the database
WAITING = "waiting_for_rollouts"  # a plan's jobs out with the workers
PHASES = (PLANNING, ES_UPDATES, NOVELTY, COMMIT, WAITING)


class Phases(Protocol):
    """What ``Poet`` calls around each phase of its work (``PHASES`` names them)."""

    def phase(self, name: str) -> AbstractContextManager[Any]: ...


class NoPhases:
    """The default: phases cost one method call and a shared null context."""

    _NULL = nullcontext()

    def phase(self, name: str) -> AbstractContextManager[Any]:
        return self._NULL


NO_PHASES = NoPhases()


class PhaseTimes:
    """One thread's CPU seconds (``time.thread_time``) and wall seconds by phase, each phase's own.

    Use it from the thread that runs the loop: CPU time is that thread's.  ``reset``
    starts a new count (e.g. at each iteration, from ``on_iteration``).
    """

    def __init__(self) -> None:
        self.cpu: dict[str, float] = defaultdict(float)
        self.wall: dict[str, float] = defaultdict(float)
        self._open: list[str] = []
        self._cpu = self._wall = 0.0

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        self._charge()
        self._open.append(name)
        try:
            yield
        finally:
            self._charge()
            self._open.pop()

    def _charge(self) -> None:
        """The time since the last switch goes to the innermost open phase."""
        cpu, wall = time.thread_time(), time.perf_counter()
        if self._open:
            self.cpu[self._open[-1]] += cpu - self._cpu
            self.wall[self._open[-1]] += wall - self._wall
        self._cpu, self._wall = cpu, wall

    def reset(self) -> None:
        self.cpu.clear()
        self.wall.clear()


class TimedStore:
    """A store (``commits.Store``) whose ``commit_iteration`` is the ``COMMIT`` phase."""

    def __init__(self, store: Any, phases: Phases) -> None:
        self.store, self.phases = store, phases

    def commit_iteration(self, record: Any, contributors: frozenset[str] = frozenset()) -> None:
        with self.phases.phase(COMMIT):
            self.store.commit_iteration(record, contributors)

    def __getattr__(self, name: str) -> Any:  # the rest of the store, untimed
        return getattr(self.store, name)
