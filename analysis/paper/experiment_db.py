"""An experiment database as the report sees it: ES alone, or the direct-path control, on one target.

``poet-coordinator --experiment es-alone|direct-path`` writes one database per target
environment; it is read here through the experiment command's own store
(``coordinator.experiments.store``), which checks the file and every value read, so the
command, ``poet status`` and the report read one schema one way.  The file is opened
read-only, so an experiment still being written is read as its last commit and never
blocked.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from coordinator.experiments.store import Definition, ExperimentStore, RunOutcome
from protocol.encoding import EnvEncoding


@dataclass(frozen=True)
class Experiment:
    """An experiment database: the target, POET's score on it, and every control run."""

    path: Path
    definition: Definition
    runs: tuple[RunOutcome, ...]

    @property
    def kind(self) -> str:
        return self.definition.kind

    @property
    def target(self) -> EnvEncoding:
        return self.definition.target.encoding

    @property
    def target_seed(self) -> int:
        return self.definition.target.seed

    @property
    def poet_score(self) -> float | None:
        return self.definition.poet_score

    @property
    def budget_es_steps(self) -> int:
        return self.definition.budget_es_steps

    @property
    def finished(self) -> tuple[RunOutcome, ...]:
        """The runs that are done (target solved or budget spent): the ones the statistics count."""
        return tuple(run for run in self.runs if run.finished)

    @property
    def label(self) -> str:
        """The target as the report names it, e.g. ``run.sqlite env 12``, or the file's name."""
        if self.definition.target_env_id is None:
            return self.path.name
        source = Path(self.definition.target_db).name if self.definition.target_db else "target"
        return f"{source} env {self.definition.target_env_id}"


def read_experiment(path: Path) -> Experiment:
    """The experiment in ``path``, checked by its store (a ``StoreError`` in one line if it is not one)."""
    path = Path(path)
    store = ExperimentStore.open(path, readonly=True)
    try:
        definition, runs = store.read()
    finally:
        store.close()
    return Experiment(path, definition, tuple(runs))
