"""``poet status``: a run's state read from its database, coordinator running or not.

The database is opened read-only, so this never blocks or disturbs a running
coordinator (WAL readers see the last committed iteration).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from coordinator.storage.reader import Environment, RunReader, Score

TRANSFER_KINDS = ("direct", "proposal")


def _environment(env: Environment, score: Score | None) -> dict[str, Any]:
    return {
        "env_id": env.env_id,
        "status": "active" if env.active else "archived",
        "encoding": dict(sorted(env.encoding.to_dict().items())),  # as stored
        "seed": env.seed,
        "parent_id": env.parent_id,
        "created_iteration": env.created_iteration,
        "archived_iteration": env.archived_iteration,
        "novelty": env.novelty,
        "score": None if score is None else score.score,
        "score_iteration": None if score is None else score.iteration,
        "reached_end": score is not None and score.reached_end,
        "solved": score is not None and score.solved,
    }


def _transfers(run: RunReader) -> dict[str, Any]:
    counted = run.transfer_totals()
    return {
        "replacement_attempts": counted.replacement_attempts,
        "successful_replacements": counted.replacements,
        **{f"{kind}_transfers": counted.accepted_by_kind.get(kind, 0) for kind in TRANSFER_KINDS},
        "candidates_evaluated": counted.candidates,
    }


def status(path: Path) -> dict[str, Any]:
    """Everything ``poet status`` shows, as a JSON-ready dict, read from one snapshot."""
    with RunReader.open(path) as run:
        scores = run.latest_scores()
        state = run.coordinator_state()
        return {
            "db": str(path),
            "iteration": run.last_iteration(),
            "config": json.loads(run.config.to_json()),
            "environments": [_environment(env, scores.get(env.env_id)) for env in run.environments()],
            "transfers": _transfers(run),
            "children": run.fate_totals(),
            "running": state.running,
            "live": None if state.live is None else asdict(state.live),
            "rollout_fingerprint": run.rollout_fingerprint(),
            "bans": [asdict(ban) for ban in run.bans()],
            "state_digest": run.state_digest(),
        }


def genes(encoding: dict[str, Any]) -> str:
    """An encoding's obstacles in one short phrase, as ``poet status`` shows them (``flat`` for none)."""
    return ", ".join(f"{k}={v}" for k, v in encoding.items() if v not in (None, 0.0)) or "flat"


def _coordinator_line(running: bool | None, live: dict[str, Any] | None, db: str) -> str:
    if running is None:
        return f"coordinator: unknown (its lock file {db}.lock cannot be read here)"
    if not running:
        return "coordinator: not running"
    if live is None:
        return "coordinator: running (starting: no live status yet)"
    seen = time.strftime("%H:%M:%S", time.localtime(live["updated_at"]))
    where = f"{live['listen']} ({live['security']})"
    return f"coordinator: running on {where}, {live['workers']} workers at {seen}"


def format_status(report: dict[str, Any]) -> str:
    """The human-readable form of ``status``."""
    iteration = report["iteration"]
    progress = "no iteration committed yet" if iteration is None else f"iteration {iteration}"
    lines = [f"{report['db']}: {progress}"]
    live = report["live"]
    lines.append(_coordinator_line(report["running"], live, report["db"]))
    if report["rollout_fingerprint"]:
        lines.append(f"rollout fingerprint: {report['rollout_fingerprint']} (every worker must show it)")
    if live and live["counters"]:
        counts = ", ".join(f"{reason.replace('_', ' ')} {n}" for reason, n in live["counters"].items())
        lines.append(f"service: {counts}")
    for ban in report["bans"]:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ban["at"]))
        lines.append(f"banned: worker {ban['worker_id']} (host {ban['host']}) at {when}: {ban['reason']}")
    lines.append("environments:")
    for env in report["environments"]:
        score = "   -   " if env["score"] is None else f"{env['score']:7.1f}"
        solved = "solved" if env["solved"] else "      "
        parent = "-" if env["parent_id"] is None else env["parent_id"]
        lines.append(
            f"  {env['env_id']:4d} {env['status']:8s} score {score} {solved} "
            f"seed {env['seed']} parent {parent} created {env['created_iteration']}  "
            f"{genes(env['encoding'])}"
        )
    t = report["transfers"]
    share = (
        f" ({100.0 * t['successful_replacements'] / t['replacement_attempts']:.1f}%)"
        if t["replacement_attempts"]
        else ""
    )
    lines.append(
        f"transfers: {t['replacement_attempts']} replacement attempts, {t['successful_replacements']} "
        f"successful{share}: {t['direct_transfers']} by a direct transfer, {t['proposal_transfers']} by a "
        f"proposal transfer; {t['candidates_evaluated']} candidates evaluated"
    )
    children = ", ".join(f"{n} {fate}" for fate, n in sorted(report["children"].items())) or "none yet"
    lines.append(f"children: {children}")
    lines.append(f"state_digest: {report['state_digest']}")
    return "\n".join(lines)
