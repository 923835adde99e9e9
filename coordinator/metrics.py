"""A run's per-iteration metrics, read from its database, as CSV files and TensorBoard event files.

One writer serves both uses: ``poet export-metrics`` (after the fact, from a
read-only copy of the database) and ``poet-coordinator --metrics-dir`` (live: after
each iteration it appends the iterations committed since the last call).  Both read
only committed iterations from the database, so the live files hold exactly what an
export of the same iterations holds.  A folder is started afresh when a writer opens
it (its CSV files and TensorBoard event files replaced), and every committed
iteration from 0 on is written, so a resumed run's folder is whole again.

``metrics.csv`` has one row per iteration, columns ``METRICS_COLUMNS``: wall time
(``finished_at``, unix seconds) and throughput from the iteration log; active and
solved pairs and their score's mean, min and max (scores of the agents at the start
of the iteration); environments created and archived so far; children by fate;
transfers (targets tried, targets replaced, candidates and acceptances by kind, child
transfer tests).  ``scores.csv`` has every pair's score: ``iteration``, ``env_id``,
``score``, ``steps``, ``reached_end``, ``solved``.  Numbers are written in full
precision; a value the database lacks (an iteration logged by no timing) is empty.

TensorBoard event files (the ``tensorboard`` extra: tensorboardX) get the same
numbers as scalars, tagged ``group/name`` (``TENSORBOARD_TAGS``, plus
``score/env_<id>`` per pair), at step = iteration and the iteration's wall time.
"""

from __future__ import annotations

import csv
import importlib.util
import logging
import math
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from coordinator.algorithm.environments import CHILD_FATES
from coordinator.storage import RunStore
from coordinator.storage.reader import LoggedIteration, RunReader, TransferCounts
from protocol.errors import PoetError

log = logging.getLogger("poet.metrics")

METRICS_CSV = "metrics.csv"
SCORES_CSV = "scores.csv"
EVENT_FILES = "events.out.tfevents.*"
TENSORBOARD_EXTRA = "pip install 'poet-zenoh[tensorboard]' (tensorboardX)"

_THROUGHPUT = (
    "finished_at",
    "seconds",
    "episodes",
    "env_steps",
    "episodes_per_s",
    "env_steps_per_s",
    "workers",
)
_PAIRS = ("active", "solved", "score_mean", "score_min", "score_max", "environments", "archived")
_CHILDREN = tuple(f"children_{fate}" for fate in CHILD_FATES)
_TRANSFERS = (
    "transfer_targets",
    "transfer_replacements",
    "transfer_direct",
    "transfer_proposal",
    "transfer_accepted_direct",
    "transfer_accepted_proposal",
    "child_transfer_tests",
)
METRICS_COLUMNS = ("iteration", *_THROUGHPUT, *_PAIRS, *_CHILDREN, *_TRANSFERS)
SCORES_COLUMNS = ("iteration", "env_id", "score", "steps", "reached_end", "solved")
TENSORBOARD_TAGS = {
    **{name: f"throughput/{name}" for name in _THROUGHPUT[1:]},
    **{name: f"pairs/{name}" for name in ("active", "solved", "environments", "archived")},
    **{name: f"score/{name[6:]}" for name in ("score_mean", "score_min", "score_max")},
    **{name: f"children/{name[9:]}" for name in _CHILDREN},
    **{name: f"transfers/{name[9:]}" for name in _TRANSFERS[:-1]},
    "child_transfer_tests": "transfers/child_tests",
}


class MetricsError(PoetError, ValueError):
    """A metrics folder or option that cannot be used; the message says why."""


def check_options(folder: Path | None, tensorboard: bool) -> None:
    """Refuse, before a run starts, what would make its metrics fail: a bad folder, a missing extra."""
    if folder is None:
        if tensorboard:
            raise MetricsError("--tensorboard: give --metrics-dir too (the folder for the event files)")
        return
    if folder.exists() and not folder.is_dir():
        raise MetricsError(f"{folder}: exists and is not a folder")
    if not folder.exists() and not folder.parent.is_dir():
        raise MetricsError(f"{folder}: {folder.parent} is not an existing folder")
    if tensorboard and importlib.util.find_spec("tensorboardX") is None:
        raise MetricsError(f"--tensorboard needs the tensorboard extra: {TENSORBOARD_EXTRA}")


# ------------------------------------------------------------------ reading


def score_rows(run: RunReader, first: int, last: int) -> list[dict[str, Any]]:
    """``scores.csv``'s rows of iterations ``first`` to ``last``, by iteration and env id."""
    return [
        {**asdict(score), "reached_end": int(score.reached_end), "solved": int(score.solved)}
        for score in run.scores(first=first, last=last)
    ]


def metric_rows(run: RunReader, first: int, last: int, scores: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``metrics.csv``'s rows of iterations ``first`` to ``last`` (``scores``: their ``score_rows``)."""
    by_iteration: dict[int, list[dict[str, Any]]] = {}
    for row in scores:
        by_iteration.setdefault(row["iteration"], []).append(row)
    logs = {log.iteration: log for log in run.iteration_log(first, last)}
    fates = run.fates(first, last)
    transfers = run.transfer_counts(first, last)
    lifetimes = [(env.created_iteration, env.archived_iteration) for env in run.environments()]
    rows = []
    for t in range(first, last + 1):
        row: dict[str, Any] = {"iteration": t}
        row.update(_throughput(logs.get(t)))
        row.update(_pairs(by_iteration.get(t, []), lifetimes, t))
        counts = fates.get(t, {})
        row.update({f"children_{fate}": counts.get(fate, 0) for fate in CHILD_FATES})
        row.update(_transfers(transfers.get(t, TransferCounts())))
        rows.append(row)
    return rows


def _throughput(log: LoggedIteration | None) -> dict[str, Any]:
    if log is None:
        return dict.fromkeys(_THROUGHPUT)
    seconds = log.seconds
    rates = (log.episodes / seconds, log.env_steps / seconds) if seconds > 0 else (None, None)
    values = (log.finished_at, seconds, log.episodes, log.env_steps, *rates, log.workers)
    return dict(zip(_THROUGHPUT, values))


def _pairs(scores: list[dict[str, Any]], lifetimes: list[tuple], t: int) -> dict[str, Any]:
    values = [row["score"] for row in scores]
    return {
        "active": len(values),
        "solved": sum(row["solved"] for row in scores),
        "score_mean": math.fsum(values) / len(values) if values else None,  # exactly rounded, any order
        "score_min": min(values, default=None),
        "score_max": max(values, default=None),
        "environments": sum(1 for created, _ in lifetimes if created <= t),
        "archived": sum(1 for _, archived in lifetimes if archived is not None and archived <= t),
    }


def _transfers(counted: TransferCounts) -> dict[str, Any]:
    return {
        "transfer_targets": counted.replacement_attempts,
        "transfer_replacements": counted.replacements,
        "transfer_direct": counted.candidates_by_kind.get("direct", 0),
        "transfer_proposal": counted.candidates_by_kind.get("proposal", 0),
        "transfer_accepted_direct": counted.accepted_by_kind.get("direct", 0),
        "transfer_accepted_proposal": counted.accepted_by_kind.get("proposal", 0),
        "child_transfer_tests": counted.child_tests,
    }


# ------------------------------------------------------------------ writing


def _text(value: Any) -> str:
    """A CSV cell: floats in full precision (``repr``), missing values empty."""
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


class MetricsLog:
    """The metrics folder of one run: CSV files, and event files with ``tensorboard``.

    Opening it starts the folder afresh (see the module docstring); ``update`` then
    writes every committed iteration not yet written.
    """

    def __init__(self, folder: Path, tensorboard: bool = False) -> None:
        check_options(folder, tensorboard)
        try:
            folder.mkdir(exist_ok=True)
            for old in folder.glob(EVENT_FILES):
                old.unlink()
            for name, columns in ((METRICS_CSV, METRICS_COLUMNS), (SCORES_CSV, SCORES_COLUMNS)):
                (folder / name).write_text(",".join(columns) + "\n", encoding="utf-8")
        except OSError as error:
            raise MetricsError(f"{folder}: cannot write the metrics ({error.strerror or error})") from None
        self.folder = folder
        self.written = -1  # the last iteration written
        self._events = _event_writer(folder) if tensorboard else None

    def update(self, run: RunReader) -> int:
        """Write the iterations committed since the last call; returns how many."""
        last = run.last_iteration()
        if last is None or last <= self.written:
            return 0
        first = self.written + 1
        scores = score_rows(run, first, last)
        metrics = metric_rows(run, first, last, scores)
        self._append(SCORES_CSV, SCORES_COLUMNS, scores)
        self._append(METRICS_CSV, METRICS_COLUMNS, metrics)
        if self._events is not None:
            self._write_events(metrics, scores)
        self.written = last
        return last - first + 1

    def _append(self, name: str, columns: tuple[str, ...], rows: Iterable[dict[str, Any]]) -> None:
        with (self.folder / name).open("a", newline="", encoding="utf-8") as file:
            writer = csv.writer(file)
            writer.writerows([_text(row[column]) for column in columns] for row in rows)

    def _write_events(self, metrics: list[dict[str, Any]], scores: list[dict[str, Any]]) -> None:
        wall = {row["iteration"]: row["finished_at"] for row in metrics}
        for row in metrics:
            for column, tag in TENSORBOARD_TAGS.items():
                if row[column] is not None:
                    self._events.add_scalar(tag, row[column], row["iteration"], walltime=row["finished_at"])
        for row in scores:
            t = row["iteration"]
            self._events.add_scalar(f"score/env_{row['env_id']}", row["score"], t, walltime=wall[t])
        self._events.flush()

    def close(self) -> None:
        if self._events is not None:
            self._events.close()


def _event_writer(folder: Path) -> Any:
    """tensorboardX's writer into ``folder`` (imported here: the extra is optional)."""
    from tensorboardX import SummaryWriter

    return SummaryWriter(logdir=str(folder), flush_secs=3600)  # flushed by ``update`` itself


def export_metrics(run: RunReader, folder: Path, tensorboard: bool = False) -> int:
    """Write every committed iteration of ``run`` into ``folder`` afresh; returns how many."""
    metrics = MetricsLog(folder, tensorboard)
    try:
        return metrics.update(run)
    finally:
        metrics.close()


class LiveMetrics:
    """The coordinator's ``--metrics-dir``: a ``MetricsLog`` brought up to date after each iteration.

    A failure to write (a full disk) never stops the run: it is logged once, the live
    log stops there, and ``poet export-metrics`` can write the folder later.
    """

    def __init__(self, folder: Path, tensorboard: bool, store: RunStore) -> None:
        self.metrics = MetricsLog(folder, tensorboard)
        self.run = RunReader(store)  # the coordinator's own store: it sees each commit at once
        self.failed = False
        self.update()

    def update(self) -> None:
        if self.failed:
            return
        try:
            self.metrics.update(self.run)
        except OSError as error:
            self.failed = True
            log.warning(
                "metrics: cannot write to %s (%s); live metrics stop here, the run goes on "
                "(poet export-metrics writes them from the database)",
                self.metrics.folder,
                error.strerror or error,
            )

    def close(self) -> None:
        """The last update (iterations committed since the last one), then the files are closed."""
        self.update()
        self.metrics.close()
