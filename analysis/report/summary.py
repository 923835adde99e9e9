"""What a report shows, read from a run's database (``RunReader``) in one consistent snapshot.

Of the large transfer table the report needs counts (``TransferCounts``) and the few
thousand accepted candidates, not the million or so a paper-sized run records.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coordinator.algorithm.environments import DIFFICULTY_CLASSES, difficulty, difficulty_class
from coordinator.algorithm.state import TransferCandidate
from coordinator.storage.reader import LoggedIteration, RunReader, TransferCounts
from protocol.encoding import EnvEncoding


@dataclass
class EnvSummary:
    """One environment with its pair's recorded scores."""

    env_id: int
    encoding: EnvEncoding
    seed: int
    parent_id: int | None
    created: int
    archived: int | None
    novelty: float | None
    scores: list[tuple[int, float]] = field(default_factory=list)
    first_solved: int | None = None  # the first iteration whose recorded score solved it

    @property
    def solved(self) -> bool:
        return self.first_solved is not None

    @property
    def difficulty_class(self) -> str | None:
        return difficulty_class(self.encoding)

    @property
    def difficulty(self) -> int:
        return difficulty(self.encoding)

    @property
    def latest_score(self) -> float | None:
        return self.scores[-1][1] if self.scores else None

    @property
    def best_score(self) -> float | None:
        return max(score for _, score in self.scores) if self.scores else None


@dataclass
class RunSummary:
    """Everything the report page shows."""

    db: Path
    iteration: int | None
    config: dict[str, Any]
    live_updated_at: float | None  # None: no coordinator runs the run now
    environments: list[EnvSummary]
    accepted_transfers: list[TransferCandidate]  # onto active pairs
    transfers: TransferCounts
    fates: dict[str, int]
    log: list[LoggedIteration]

    @property
    def solved(self) -> list[EnvSummary]:
        return [env for env in self.environments if env.solved]


def _environments(run: RunReader) -> list[EnvSummary]:
    envs = {
        env.env_id: EnvSummary(
            env.env_id,
            env.encoding,
            env.seed,
            env.parent_id,
            env.created_iteration,
            env.archived_iteration,
            env.novelty,
        )
        for env in run.environments()
    }
    for score in run.scores():
        env = envs[score.env_id]
        env.scores.append((score.iteration, score.score))
        if env.first_solved is None and score.solved:
            env.first_solved = score.iteration
    return list(envs.values())


def summarize(run: RunReader) -> RunSummary:
    """The report's data; read inside ``RunReader.open`` so every part sees the same iteration."""
    live = run.coordinator_state().live
    return RunSummary(
        db=run.path,
        iteration=run.last_iteration(),
        config=json.loads(run.config.to_json()),
        live_updated_at=None if live is None else live.updated_at,
        environments=_environments(run),
        accepted_transfers=[c for c in run.candidates(accepted_only=True) if c.target_id is not None],
        transfers=run.transfer_totals(),
        fates=run.fate_totals(),
        log=run.iteration_log(),
    )


def difficulty_counts(envs: list[EnvSummary]) -> dict[str | None, int]:
    """How many of ``envs`` fall in each Table 2 class (None: no condition holds)."""
    counts: dict[str | None, int] = dict.fromkeys(DIFFICULTY_CLASSES, 0)
    for env in envs:
        counts[env.difficulty_class] += 1
    return counts


def genes_text(encoding: EnvEncoding) -> str:
    """An encoding in words, e.g. ``roughness 0.52, gap 0.0-0.8``; ``flat`` when no gene is set."""
    parts = [f"roughness {encoding.roughness:.2f}"] if encoding.roughness else []
    for gene, name in (("stump_height", "stump"), ("gap_width", "gap"), ("step_height", "stairs")):
        interval = getattr(encoding, gene)
        if interval:
            parts.append(f"{name} {interval[0]:.1f}-{interval[1]:.1f}")
    if encoding.step_height is not None:
        parts[-1] += f" x{encoding.step_number} steps"
    return ", ".join(parts) or "flat"
