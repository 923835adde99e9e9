"""``poet status`` of an experiment database: what the experiment is and where each run stands.

Read-only, like a run's status: a running experiment is not disturbed, and what is shown
is its last committed round.  Each run's line is the one the command logs when it ends.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from coordinator.experiments.store import ExperimentStore, RunOutcome
from coordinator.status import genes
from protocol.encoding import EnvEncoding


def outcome(run: RunOutcome) -> str:
    """A run in one line (a direct-path run that just moved on has no best score yet: n/a): for the
    direct path the closest environment reached (what the report's tests use), then the closest solved."""
    reached = (
        ""
        if run.closest_reached_encoding is None
        else f"closest reached {_closest(run.closest_reached_encoding, run.closest_reached_distance)}, "
    )
    return (
        f"run {run.index} (seed {run.seed}): {run.es_steps} ES steps, best {_score(run.best_score)}, "
        f"final {_score(run.final_score)}, target {'solved' if run.reached_target else 'not solved'}, "
        f"{reached}closest solved {_closest(run.closest_encoding, run.closest_distance)}"
    )


def _closest(encoding: EnvEncoding | None, distance: float | None) -> str:
    where = "none" if encoding is None else genes(encoding.to_dict())
    return f"{where} (distance {'n/a' if distance is None else f'{distance:.3f}'})"


def _score(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def _dict(encoding: EnvEncoding | None) -> dict[str, Any] | None:
    return None if encoding is None else encoding.to_dict()


def _run(run: RunOutcome) -> dict[str, Any]:
    return {
        "run": run.index,
        "seed": run.seed,
        "es_steps": run.es_steps,
        "finished": run.finished,
        "best_score": run.best_score,
        "final_score": run.final_score,
        "reached_target": run.reached_target,
        "closest_encoding": _dict(run.closest_encoding),
        "closest_distance": run.closest_distance,
        "closest_reached_encoding": _dict(run.closest_reached_encoding),
        "closest_reached_distance": run.closest_reached_distance,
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
