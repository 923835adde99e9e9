"""The target of a control experiment: an environment of a POET run (by env id), or one given outright.

From a run's database come the environment's encoding and course seed, the run's config
(the ES settings the control uses, as the paper's controls use POET's), the POET agent's
score on it (that of the agent that first solved it, the one whose lineage the direct-path
budget counts; the latest if none did), and, for the direct-path control, the lineage budget.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from coordinator.config import ConfigError, PoetConfig
from coordinator.experiments.lineage import LineageBudget, lineage_budget, solving_score
from coordinator.storage.reader import NotInRun, RunReader
from protocol.encoding import EncodingError, EnvEncoding
from protocol.messages import EnvSpec


@dataclass(frozen=True)
class RunTarget:
    """An environment of a POET run and what the run says about it."""

    env: EnvSpec
    poet_score: float | None  # of the agent that first solved it, else the latest
    solved: bool  # whether POET solved it (230 and the far end)
    config: PoetConfig
    budget: LineageBudget | None  # when asked for


def read_run_target(db: Path, env_id: int, with_budget: bool) -> RunTarget:
    """Env ``env_id`` of the run in ``db`` (read only); ConfigError if the run has no such env."""
    with RunReader.open(db) as run:
        try:
            env = run.environment(env_id)
        except NotInRun as error:
            raise ConfigError(f"--target-env {env_id}: {error}") from None
        scored = bool(run.scores(env_id))
        solving = solving_score(run, env_id) if scored else None
        if with_budget and solving is None:
            raise ConfigError(
                f"--target-env {env_id}: env {env_id} of {db} has no score yet: no budget to read"
            )
        budget = lineage_budget(run, env_id) if with_budget else None
        poet_score = solving.score if solving else None
        solved = solving.solved if solving else False
        return RunTarget(EnvSpec(env.encoding, env.seed), poet_score, solved, run.config, budget)


def parse_target(encoding_json: str, seed: int | None) -> EnvSpec:
    """``--target-encoding JSON --target-seed S``; ConfigError naming what is wrong."""
    try:
        encoding = EnvEncoding.from_dict(json.loads(encoding_json))
    except json.JSONDecodeError as error:
        raise ConfigError(f"--target-encoding: not valid JSON ({error})") from None
    except RecursionError:
        raise ConfigError("--target-encoding: nested too deeply to be an encoding") from None
    except EncodingError as error:
        raise ConfigError(f"--target-encoding: {error}") from None
    if seed is None:
        raise ConfigError("--target-encoding needs --target-seed (the course's seed)")
    if not 0 <= seed < 2**63:
        raise ConfigError(f"--target-seed: must be in [0, 2**63), got {seed}")
    return EnvSpec(encoding, seed)
