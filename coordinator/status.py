"""``poet status``: a run's state read from its database, coordinator running or not.

The database is opened read-only, so this never blocks or disturbs a running
coordinator (WAL readers see the last committed iteration).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coordinator.storage import RunStore, WriterLock
from protocol.encoding import SOLVED_SCORE


def _latest_scores(store: RunStore) -> dict[int, dict[str, Any]]:
    rows = store.db.query(
        "SELECT s.* FROM scores s JOIN (SELECT env_id, MAX(iteration) AS last FROM scores GROUP BY env_id) m "
        "ON s.env_id = m.env_id AND s.iteration = m.last"
    )
    return {row["env_id"]: row for row in rows}


def _environments(store: RunStore) -> list[dict[str, Any]]:
    scores = _latest_scores(store)
    environments = []
    for env in store.db.query("SELECT * FROM environments ORDER BY env_id"):
        score = scores.get(env["env_id"])
        environments.append(
            {
                "env_id": env["env_id"],
                "status": "active" if env["archived_iteration"] is None else "archived",
                "encoding": json.loads(env["encoding"]),
                "seed": env["seed"],
                "parent_id": env["parent_id"],
                "created_iteration": env["created_iteration"],
                "archived_iteration": env["archived_iteration"],
                "novelty": env["novelty"],
                "score": None if score is None else score["score"],
                "score_iteration": None if score is None else score["iteration"],
                "reached_end": bool(score and score["reached_end"]),
                "solved": bool(score and score["reached_end"] and score["score"] >= SOLVED_SCORE),
            }
        )
    return environments


TRANSFER_KINDS = ("direct", "proposal")


@dataclass
class Replacements:
    """The paper's counts of transfer (§4.3): a *replacement attempt* is one environment taking, in
    one transfer round, the incoming transfer attempts from all the other active environments (each
    agent and its proposal: the candidates); it is *successful* when the best of them beats the
    environment's own agent, by a *direct* or a *proposal transfer*.  Child tests are not counted."""

    attempts: int = 0
    successful: int = 0
    successful_by_kind: dict[str, int] = field(default_factory=dict)
    candidates_by_kind: dict[str, int] = field(default_factory=dict)  # candidates evaluated

    @property
    def candidates(self) -> int:
        return sum(self.candidates_by_kind.values())


def replacements(store: RunStore) -> Replacements:
    """A run's ``Replacements``, counted in SQL (a paper-sized run records about a million candidates)."""
    counted = Replacements()
    counted.attempts, counted.successful = store.db.execute(
        "SELECT COUNT(*), COALESCE(SUM(ok), 0) FROM (SELECT MAX(accepted) AS ok FROM transfers "
        "WHERE target_id IS NOT NULL GROUP BY iteration, target_id)"
    ).fetchone()
    for kind, candidates, accepted in store.db.execute(
        "SELECT kind, COUNT(*), SUM(accepted) FROM transfers WHERE target_id IS NOT NULL GROUP BY kind"
    ):
        counted.candidates_by_kind[kind] = candidates
        counted.successful_by_kind[kind] = accepted or 0
    return counted


def _transfer_stats(store: RunStore) -> dict[str, Any]:
    counted = replacements(store)
    return {
        "replacement_attempts": counted.attempts,
        "successful_replacements": counted.successful,
        **{f"{kind}_transfers": counted.successful_by_kind.get(kind, 0) for kind in TRANSFER_KINDS},
        "candidates_evaluated": counted.candidates,
    }


def _children_stats(store: RunStore) -> dict[str, int]:
    rows = store.db.query("SELECT fate, COUNT(*) AS n FROM children GROUP BY fate")
    return {row["fate"]: row["n"] for row in rows}


def coordinator_state(store: RunStore) -> dict[str, Any]:
    """Whether a coordinator runs the run (it holds the run's lock), and its latest live update.

    The update (written per iteration, and every few seconds while one takes long) is shown
    only while the lock is held: a stopped or killed coordinator's last one says nothing now.
    """
    running = WriterLock.held(store.path)
    rows = list(store.db.query("SELECT * FROM live WHERE id = 0")) if running is not False else []
    if not rows:
        return {"running": running, "live": None}
    row = rows[0]
    live = {
        "workers": row["workers"],
        "listen": row["listen"],
        "security": row.get("security") or "unknown",
        "counters": json.loads(row.get("counters") or "{}"),
        "updated_at": row["updated_at"],
    }
    return {"running": running, "live": live}


def status(path: Path) -> dict[str, Any]:
    """Everything ``poet status`` shows, as a JSON-ready dict."""
    store = RunStore.open(path, readonly=True)
    try:
        return {
            "db": str(path),
            "iteration": store.last_iteration(),
            "config": json.loads(store.config.to_json()),
            "environments": _environments(store),
            "transfers": _transfer_stats(store),
            "children": _children_stats(store),
            **coordinator_state(store),
            "rollout_fingerprint": store.rollout_fingerprint(),
            "bans": store.bans(),
            "state_digest": store.state_digest(),
        }
    finally:
        store.close()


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
