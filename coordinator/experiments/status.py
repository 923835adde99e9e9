"""``poet status`` of an experiment database: what the experiment is and where each run stands.

Read-only, like a run's status: a running experiment is not disturbed, and what is shown
is its last committed round.  Each run's line is the one the command logs when it ends.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from coordinator.experiments.store import ExperimentStore, RunOutcome
from coordinator.status import genes


def outcome(run: RunOutcome) -> str:
    """A run in one line (a direct-path run that just moved on has no best score yet: n/a)."""
    closest = "none" if run.closest_encoding is None else genes(run.closest_encoding.to_dict())
    distance = "n/a" if run.closest_distance is None else f"{run.closest_distance:.3f}"
    return (
        f"run {run.index} (seed {run.seed}): {run.es_steps} ES steps, best {_score(run.best_score)}, "
        f"final {_score(run.final_score)}, target {'solved' if run.reached_target else 'not solved'}, "
        f"closest solved {closest} (distance {distance})"
    )


def _score(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def _run(run: RunOutcome) -> dict[str, Any]:
    return {
        "run": run.index,
        "seed": run.seed,
        "es_steps": run.es_steps,
        "finished": run.finished,
        "best_score": run.best_score,
        "final_score": run.final_score,
        "reached_target": run.reached_target,
        "closest_encoding": None if run.closest_encoding is None else run.closest_encoding.to_dict(),
        "closest_distance": run.closest_distance,
        "environments": len(run.path),
        "line": outcome(run),
    }


def experiment_status(path: Path) -> dict[str, Any]:
    """Everything ``poet status`` shows of an experiment, as a JSON-ready dict."""
    store = ExperimentStore.open(path, readonly=True)
    try:
        definition, runs = store.read()
    finally:
        store.close()
    return {
        "db": str(path),
        "experiment": definition.kind,
        "target": {
            "db": definition.target_db,
            "env_id": definition.target_env_id,
            "encoding": definition.target.encoding.to_dict(),
            "seed": definition.target.seed,
            "poet_score": definition.poet_score,
        },
        "budget_es_steps": definition.budget_es_steps,
        "runs": [_run(run) for run in runs],
    }


def format_experiment_status(report: dict[str, Any]) -> str:
    """The human-readable form of ``experiment_status``."""
    target = report["target"]
    where = f"env {target['env_id']} of {target['db']}" if target["db"] else "given by --target-encoding"
    poet = "-" if target["poet_score"] is None else f"{target['poet_score']:.1f}"
    finished = sum(run["finished"] for run in report["runs"])
    lines = [
        f"{report['db']}: {report['experiment']}, {finished} of {len(report['runs'])} runs finished, "
        f"budget {report['budget_es_steps']} ES steps a run",
        f"target: {where} (seed {target['seed']}, POET's score {poet}): {genes(target['encoding'])}",
    ]
    lines += [f"  {run['line']}" for run in report["runs"]]
    return "\n".join(lines)
