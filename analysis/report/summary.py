"""What a report shows, read from a run's database in one consistent snapshot.

Large tables (transfers, children) are aggregated in SQL rather than loaded: a
paper-sized run records close to a million transfer attempts, of which the report
needs counts and the few thousand accepted ones.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coordinator.algorithm.environments import DIFFICULTY_CLASSES, difficulty, difficulty_class
from coordinator.status import coordinator_state, replacements
from coordinator.storage import RunStore
from protocol.encoding import SOLVED_SCORE, EnvEncoding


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


@dataclass(frozen=True)
class PairTransfer:
    """An accepted transfer onto an active pair."""

    iteration: int
    source_id: int
    target_id: int
    kind: str


@dataclass
class TransferStats:
    """§4.3's counts: replacement attempts (one per target per transfer round) and their outcomes."""

    replacement_attempts: int = 0
    replacements: int = 0
    accepted_by_kind: dict[str, int] = field(default_factory=dict)
    candidates_by_kind: dict[str, int] = field(default_factory=dict)
    child_tests: int = 0
    children_given_an_agent: int = 0
    children_agent_from_other_env: int = 0


@dataclass
class RunSummary:
    """Everything the report page shows."""

    db: Path
    iteration: int | None
    config: dict[str, Any]
    live_updated_at: float | None
    environments: list[EnvSummary]
    accepted_transfers: list[PairTransfer]
    transfers: TransferStats
    fates: dict[str, int]
    log: list[dict[str, Any]]

    @property
    def solved(self) -> list[EnvSummary]:
        return [env for env in self.environments if env.solved]


def _environments(store: RunStore) -> list[EnvSummary]:
    envs = {
        row["env_id"]: EnvSummary(
            env_id=row["env_id"],
            encoding=EnvEncoding.from_dict(json.loads(row["encoding"])),
            seed=row["seed"],
            parent_id=row["parent_id"],
            created=row["created_iteration"],
            archived=row["archived_iteration"],
            novelty=row["novelty"],
        )
        for row in store.db.query("SELECT * FROM environments ORDER BY env_id")
    }
    for row in store.db.execute(
        "SELECT env_id, iteration, score, reached_end FROM scores ORDER BY env_id, iteration"
    ):
        env_id, iteration, score, reached_end = row
        env = envs[env_id]
        env.scores.append((iteration, score))
        if env.first_solved is None and reached_end and score >= SOLVED_SCORE:
            env.first_solved = iteration
    return list(envs.values())


def _one(store: RunStore, sql: str) -> tuple:
    return tuple(store.db.execute(sql).fetchone())


def _transfer_stats(store: RunStore) -> TransferStats:
    stats = TransferStats()
    counted = replacements(store)  # the counts poet status shows too
    stats.replacement_attempts, stats.replacements = counted.attempts, counted.successful
    stats.candidates_by_kind = counted.candidates_by_kind
    stats.accepted_by_kind = counted.successful_by_kind
    stats.child_tests, stats.children_given_an_agent = _one(
        store,
        "SELECT COUNT(*), COALESCE(SUM(ok), 0) FROM (SELECT MAX(accepted) AS ok FROM transfers "
        "WHERE target_id IS NULL GROUP BY iteration, child)",
    )
    (stats.children_agent_from_other_env,) = _one(
        store,
        "SELECT COUNT(*) FROM transfers t JOIN children c ON t.iteration = c.iteration AND t.child = c.child "
        "WHERE t.target_id IS NULL AND t.accepted = 1 AND t.source_id != c.parent_id",
    )
    return stats


def _accepted_transfers(store: RunStore) -> list[PairTransfer]:
    return [
        PairTransfer(*row)
        for row in store.db.execute(
            "SELECT iteration, source_id, target_id, kind FROM transfers "
            "WHERE target_id IS NOT NULL AND accepted = 1 ORDER BY iteration, attempt"
        )
    ]


def _live_updated_at(store: RunStore) -> float | None:
    """When a running coordinator last said how it runs (None: none runs the run now)."""
    live = coordinator_state(store)["live"]
    return None if live is None else live["updated_at"]


def summarize(store: RunStore) -> RunSummary:
    """The report's data; call inside ``read_run`` so every query sees the same iteration."""
    return RunSummary(
        db=store.path,
        iteration=store.last_iteration(),
        config=json.loads(store.config.to_json()),
        live_updated_at=_live_updated_at(store),
        environments=_environments(store),
        accepted_transfers=_accepted_transfers(store),
        transfers=_transfer_stats(store),
        fates={
            row["fate"]: row["n"]
            for row in store.db.query("SELECT fate, COUNT(*) AS n FROM children GROUP BY fate")
        },
        log=list(store.db.query("SELECT * FROM iteration_log ORDER BY iteration")),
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
