"""Hand-made inputs for the paper's analyses: experiment databases and run summaries.

``write_experiment`` writes an experiment database with the experiment command's own
store, its runs' outcomes chosen by hand, so that the report and the statistics are
tested on known values.  ``summary`` builds a ``RunSummary`` from a few environments,
solved or not, with a transfer setting.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from analysis.report.summary import EnvSummary, RunSummary
from coordinator.algorithm.es import fresh_state
from coordinator.config import PoetConfig
from coordinator.experiments.store import PATH_KIND, ControlRun, Definition, ExperimentStore, PathEnv
from coordinator.storage import WriterLock
from coordinator.storage.reader import TransferCounts
from protocol.controller import initial_parameters
from protocol.encoding import EnvEncoding
from protocol.messages import EnvSpec
from protocol.stable_random import StableRandom

FLAT = EnvEncoding()


@dataclass(frozen=True)
class ControlRunRow:
    """One control run as the test chooses it."""

    final_score: float
    closest: EnvEncoding | None = None  # solved
    closest_distance: float | None = None
    reached_target: bool = False
    path_solved: int = 0  # direct-path: curriculum environments solved (one more is started, unsolved)
    finished: bool = True
    closest_reached: EnvEncoding | None = None  # direct-path
    closest_reached_distance: float | None = None


def write_experiment(
    path: Path,
    kind: str,
    target: EnvEncoding,
    runs: list[ControlRunRow],
    poet_score: float | None = 300.0,
    target_env_id: int | None = 7,
) -> Path:
    """An experiment database at ``path`` written by the experiment command's store, its runs'
    outcomes set to ``runs`` (their agents are initial ones: the report never reads them)."""
    definition = Definition(
        kind, EnvSpec(target, 5), "poet-run.sqlite", target_env_id, poet_score, 1000, len(runs), PoetConfig()
    )
    made = [_control_run(kind, index, run) for index, run in enumerate(runs)]
    ExperimentStore.create(path, definition, made, WriterLock.acquire(path)).close()
    return path


def _control_run(kind: str, index: int, row: ControlRunRow) -> ControlRun:
    if kind == PATH_KIND:  # path_solved solved environments, then the one it is on
        path = [PathEnv(FLAT, env, env * 10, env * 10 + 5) for env in range(row.path_solved)]
        path.append(PathEnv(FLAT, row.path_solved, row.path_solved * 10))
    else:
        path = [PathEnv(FLAT, 0, 0)]
    return ControlRun(
        index=index,
        seed=100 + index,
        theta=initial_parameters(index),
        optimizer=fresh_state(PoetConfig().es),
        rng_state=StableRandom(index).get_state(),
        path=path,
        es_steps=1000,
        finished=row.finished,
        best_score=row.final_score + 1.0,
        final_score=row.final_score,
        closest_encoding=row.closest,
        closest_distance=row.closest_distance,
        closest_reached_encoding=row.closest_reached,
        closest_reached_distance=row.closest_reached_distance,
        reached_target=row.reached_target,
    )


def env(env_id: int, encoding: EnvEncoding, solved: bool) -> EnvSummary:
    """An environment whose one recorded score solved it (at iteration 3) or did not."""
    return EnvSummary(
        env_id=env_id,
        encoding=encoding,
        seed=env_id,
        parent_id=None,
        created=0,
        archived=None,
        novelty=None,
        scores=[(3, 300.0 if solved else 10.0)],
        first_solved=3 if solved else None,
    )


def summary(name: str, envs: list[EnvSummary], transfer: str | None = "on") -> RunSummary:
    """A finished run of ``envs``; ``transfer`` None is a config from before the setting."""
    config = {} if transfer is None else {"transfer": transfer}
    return RunSummary(Path(name), 9, config, None, envs, [], TransferCounts(), {}, [])
