"""Per-iteration metrics: CSV rows against the database, live files against an export, TensorBoard.

One small run in two legs (stopped after iteration 3, then resumed to the end), both
with ``--metrics-dir`` (and ``--tensorboard`` where the extra is installed): the live
folder must then hold every iteration, as ``poet export-metrics`` writes them.
"""

from __future__ import annotations

import importlib.util
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from poet_command import csv_rows, poet
from small_run import ITERATIONS, coordinator, finish, finish_failing

from coordinator import metrics as metrics_module
from coordinator.algorithm.environments import CHILD_FATES
from coordinator.metrics import EVENT_FILES, METRICS_COLUMNS, MetricsError, check_options
from coordinator.storage.reader import RunReader
from protocol.encoding import SOLVED_SCORE

FIRST_LEG = 4  # iterations of the first leg; the second resumes to ITERATIONS
HAS_WRITER = importlib.util.find_spec("tensorboardX") is not None
HAS_READER = importlib.util.find_spec("tensorboard") is not None
NO_TENSORBOARD = (
    "the tensorboard extra is not installed (pip install -e '.[tensorboard]' tensorboard): "
    "TensorBoard event files were not written and read back"
)


@dataclass
class Run:
    db: Path
    live: Path
    root: Path


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    root = tmp_path_factory.mktemp("metrics")
    db, live = root / "run.sqlite", root / "live"
    tracking = ["--metrics-dir", str(live), *(["--tensorboard"] if HAS_WRITER else [])]
    finish(coordinator(db, root / "cache", "--iterations", str(FIRST_LEG), *tracking))
    assert len(csv_rows(live / "metrics.csv")) == FIRST_LEG
    finish(coordinator(db, root / "cache", *tracking))
    return Run(db, live, root)


def _rows(db: Path, sql: str) -> list[tuple]:
    with RunReader.open(db) as run:
        return [tuple(row) for row in run.store.db.execute(sql)]


def _expected(db: Path, t: int) -> dict[str, object]:
    """Iteration ``t``'s metrics computed here from the raw rows (no SQL aggregates)."""
    scores = [(s, r) for it, s, r in _rows(db, "SELECT iteration, score, reached_end FROM scores") if it == t]
    fates = Counter(fate for it, fate in _rows(db, "SELECT iteration, fate FROM children") if it == t)
    transfers = [row[1:] for row in _rows(db, "SELECT * FROM transfers") if row[0] == t]
    columns = [c[1] for c in _rows(db, "PRAGMA table_info(transfers)")][1:]
    transfers = [dict(zip(columns, row)) for row in transfers]
    paired = [x for x in transfers if x["target_id"] is not None]
    replaced = {x["target_id"] for x in paired if x["accepted"]}
    lifetimes = _rows(db, "SELECT created_iteration, archived_iteration FROM environments")
    (log,) = [row for row in _rows(db, "SELECT * FROM iteration_log") if row[0] == t]
    _, finished_at, seconds, episodes, env_steps, workers, _ = log
    return {
        "finished_at": finished_at,
        "seconds": seconds,
        "episodes": episodes,
        "env_steps": env_steps,
        "episodes_per_s": episodes / seconds,
        "env_steps_per_s": env_steps / seconds,
        "workers": workers,
        "active": len(scores),
        "solved": sum(1 for s, r in scores if r and s >= SOLVED_SCORE),
        "score_min": min(s for s, _ in scores),
        "score_max": max(s for s, _ in scores),
        "environments": sum(1 for created, _ in lifetimes if created <= t),
        "archived": sum(1 for _, archived in lifetimes if archived is not None and archived <= t),
        **{f"children_{fate}": fates[fate] for fate in CHILD_FATES},
        "transfer_targets": len({x["target_id"] for x in paired}),
        "transfer_replacements": len(replaced),
        "transfer_direct": sum(1 for x in paired if x["kind"] == "direct"),
        "transfer_proposal": sum(1 for x in paired if x["kind"] == "proposal"),
        "transfer_accepted_direct": sum(x["accepted"] for x in paired if x["kind"] == "direct"),
        "transfer_accepted_proposal": sum(x["accepted"] for x in paired if x["kind"] == "proposal"),
        "child_transfer_tests": len({x["child"] for x in transfers if x["target_id"] is None}),
    }


def test_csv_rows_match_the_database(run: Run, tmp_path: Path) -> None:
    code, out, err = poet("export-metrics", "--db", run.db, "--out", tmp_path / "m")
    assert code == 0, err
    assert f"wrote {tmp_path / 'm'}: {ITERATIONS} iterations" in out
    rows = csv_rows(tmp_path / "m" / "metrics.csv")
    assert tuple(rows[0]) == METRICS_COLUMNS and [int(r["iteration"]) for r in rows] == list(
        range(ITERATIONS)
    )
    for row in rows:
        t = int(row["iteration"])
        expected = _expected(run.db, t)
        got = {
            key: (float(row[key]) if isinstance(value, float) else int(row[key]))
            for key, value in expected.items()
        }
        assert got == expected, f"iteration {t}"
        scores = [s for it, s in _rows(run.db, "SELECT iteration, score FROM scores") if it == t]
        assert float(row["score_mean"]) == pytest.approx(np.mean(scores), rel=1e-12)
    totals = {
        key: sum(int(r[key]) for r in rows) for key in ("children_admitted", "transfer_accepted_proposal")
    }
    assert all(totals.values()), f"nothing admitted or transferred: the counts are untested ({totals})"
    db_scores = _rows(run.db, "SELECT iteration, env_id, score, steps, reached_end FROM scores ORDER BY 1, 2")
    written = csv_rows(tmp_path / "m" / "scores.csv")
    assert [(int(r["iteration"]), int(r["env_id"]), float(r["score"]), int(r["steps"]), int(r["reached_end"]))
            for r in written] == db_scores  # fmt: skip


def test_the_live_folder_of_a_resumed_run_equals_an_export(run: Run, tmp_path: Path) -> None:
    assert poet("export-metrics", "--db", run.db, "--out", tmp_path / "m")[0] == 0
    for name in ("metrics.csv", "scores.csv"):
        assert (run.live / name).read_bytes() == (tmp_path / "m" / name).read_bytes(), name


def _scalars(folder: Path) -> dict[str, list[tuple[float, int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    return {
        tag: [(e.wall_time, e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]
    }


@pytest.mark.skipif(not (HAS_WRITER and HAS_READER), reason=NO_TENSORBOARD)
def test_tensorboard_event_files_read_back_as_thecsv_rows(run: Run, tmp_path: Path) -> None:
    code, out, err = poet("export-metrics", "--db", run.db, "--out", tmp_path / "m", "--tensorboard")
    assert code == 0 and "TensorBoard event files" in out, err
    scalars = _scalars(tmp_path / "m")
    rows = csv_rows(tmp_path / "m" / "metrics.csv")
    for column, tag in metrics_module.TENSORBOARD_TAGS.items():
        expected = [
            (float(r["finished_at"]), int(r["iteration"]), float(np.float32(float(r[column])))) for r in rows
        ]
        assert scalars[tag] == expected, tag
    for r in csv_rows(tmp_path / "m" / "scores.csv"):
        point = (int(r["iteration"]), float(np.float32(float(r["score"]))))
        assert point in [(step, value) for _, step, value in scalars[f"score/env_{r['env_id']}"]]
    assert _scalars(run.live) == scalars  # what the coordinator wrote live, across its restart
    assert len(list(run.live.glob(EVENT_FILES))) == 1, (
        "the first leg's event file was left beside the new one"
    )


def test_the_extra_is_named_when_missing(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(MetricsError, match=r"pip install 'poet-zenoh\[tensorboard\]'"):
        check_options(tmp_path, tensorboard=True)
    code, out, err = poet("export-metrics", "--db", tmp_path / "x.sqlite", "--out", tmp_path, "--tensorboard")
    assert code == 2 and "needs the tensorboard extra" in err and out == ""


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--tensorboard"], "--tensorboard: give --metrics-dir too"),
        (["--metrics-dir", "{root}/missing/m"], "is not an existing folder"),
        (["--metrics-dir", "{root}/run.sqlite"], "exists and is not a folder"),
    ],
)
def test_the_coordinator_refuses_bad_tracking_flags_before_starting(
    run: Run, flags: list, message: str
) -> None:
    before = json.dumps(_rows(run.db, "SELECT iteration FROM state"))
    proc = coordinator(
        run.root / "other.sqlite", run.root / "cache", *[f.format(root=run.root) for f in flags]
    )
    output = finish_failing(proc, 2)
    assert message in output and not (run.root / "other.sqlite").exists()
    assert json.dumps(_rows(run.db, "SELECT iteration FROM state")) == before


def test_export_metrics_refuses_a_file_as_its_folder(run: Run) -> None:
    code, out, err = poet("export-metrics", "--db", run.db, "--out", run.db)
    assert code == 2 and "exists and is not a folder" in err and out == ""
