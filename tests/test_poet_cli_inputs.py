"""``poet`` given wrong input on its command line: one line on stderr, exit status 2, nothing lost.

The runs here are written by the store itself (a few iterations of one pair, no
rollouts), so every case takes a fraction of a second; ``test_analysis`` covers the
same commands on a real run.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
import stat
import subprocess
import sys
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from paper_inputs import FLAT, ControlRunRow, write_experiment
from poet_command import poet
from small_run import copy_run

from analysis.export import load_agent
from coordinator.algorithm.poet import initial_state
from coordinator.algorithm.state import IterationLog, IterationRecord, Score
from coordinator.config import PoetConfig
from coordinator.storage import RunStore

CONFIG = PoetConfig.of(population=8, noise_size=2**18)
SQLITE_INTEGER_MAX = 2**63 - 1
TOO_BIG = str(SQLITE_INTEGER_MAX + 1)


@dataclass
class Run:
    """A run being written, one iteration at a time, as its coordinator would."""

    store: RunStore
    state: Any
    started: float  # the wall-clock time its iteration log starts at: what tells two runs apart
    logged: bool = True

    @classmethod
    def create(cls, path: Path, started: float = 1_700_000_000.25, logged: bool = True) -> Run:
        return cls(RunStore.create(path, CONFIG), initial_state(CONFIG), started, logged)

    def iterate(self, count: int) -> Run:
        for _ in range(count):
            iteration = self.state.iteration
            self.state.iteration = iteration + 1
            self.state.pairs[0].theta = self.state.pairs[0].theta + 0.5
            log = IterationLog(self.started + 7.5 * iteration, 7.5, 8, 800, 1)
            score = Score(iteration, 0, -50.0, 10, False)
            self.store.commit_iteration(
                IterationRecord(
                    iteration,
                    self.state,
                    changed_pairs=list(self.state.pairs),
                    scores=[score],
                    snapshots=list(self.state.pairs),
                    log=log if self.logged else None,
                )
            )
        return self


def closed_run(path: Path, iterations: int = 3, **options) -> Path:
    Run.create(path, **options).iterate(iterations).store.close()
    return path


def last_iteration(db: Path) -> int | None:
    store = RunStore.open(db, readonly=True)
    try:
        return store.last_iteration()
    finally:
        store.close()


def assert_one_line(code: int, out: str, err: str, command: str, message: str) -> None:
    assert code == 2, (code, out, err)
    assert out == "" and "Traceback" not in err, err
    assert err.startswith(f"poet {command}: ") and err.count("\n") == 1 and message in err, err


def usage_error(code: int, out: str, err: str, command: str, message: str) -> None:
    """argparse's refusal: its usage, then one line naming the flag."""
    assert code == 2 and out == "" and "Traceback" not in err, err
    assert err.splitlines()[-1].startswith(f"poet {command}: error: argument ") and message in err, err


# ------------------------------------------------------------------ backup: what --out may name


def _other_run(tmp_path: Path, run: Path) -> tuple[Path, Path]:
    return run, closed_run(tmp_path / "other.sqlite", started=1_800_000_000.5)


def _diverged_copy(tmp_path: Path, run: Path) -> tuple[Path, Path]:
    """An earlier backup that a coordinator then went on running by itself (an iteration the run lacks)."""
    copy = tmp_path / "diverged.sqlite"
    assert poet("backup", "--db", run, "--out", tmp_path / "backup.sqlite")[0] == 0
    copy_run(
        tmp_path / "backup.sqlite",
        copy,
        "INSERT INTO iteration_log VALUES (3, 1900000000.0, 7.5, 8, 800, 1, 1); "
        "UPDATE state SET iteration = 4 WHERE id = 0;",
    )
    return run, copy


def _without_run_id(path: Path) -> Path:
    """``path`` as a run made before run ids reads."""
    with contextlib.closing(sqlite3.connect(path)) as conn:
        conn.execute("DELETE FROM meta WHERE key = 'run_id'")
        conn.commit()
    return path


def _unlogged_old_backup(tmp_path: Path, run: Path) -> tuple[Path, Path]:
    """A run older than run ids with no iteration log: no telling whose a copy is, so its own
    backup is not replaced."""
    unlogged = _without_run_id(closed_run(tmp_path / "unlogged.sqlite", logged=False))
    assert poet("backup", "--db", unlogged, "--out", tmp_path / "unlogged-copy.sqlite")[0] == 0
    return unlogged, tmp_path / "unlogged-copy.sqlite"


def _other_old_run(tmp_path: Path, run: Path) -> tuple[Path, Path]:
    other = _without_run_id(closed_run(tmp_path / "other.sqlite", started=1_800_000_000.5))
    return _without_run_id(run), other


def _plain_file(tmp_path: Path, run: Path) -> tuple[Path, Path]:
    (tmp_path / "notes.txt").write_text("not a database\n")
    return run, tmp_path / "notes.txt"


def _experiment(tmp_path: Path, run: Path) -> tuple[Path, Path]:
    return run, write_experiment(tmp_path / "es.sqlite", "es-alone", FLAT, [ControlRunRow(10.0)])


NOT_A_BACKUP = {
    "another run": (_other_run, "it is another run's"),
    "a copy that ran on": (_diverged_copy, "it holds iterations up to 4, later than the run's"),
    "another run older than run ids": (_other_old_run, "its iteration log is another run's, or it went on"),
    "an unlogged run older than run ids": (_unlogged_old_backup, "no iteration logged that would tell whose"),
    "a plain file": (_plain_file, "not a POET run database"),
    "an experiment": (_experiment, "not a POET run database"),
}


@pytest.mark.parametrize("case", NOT_A_BACKUP, ids=list(NOT_A_BACKUP))
def test_backup_refuses_an_existing_out_that_is_not_an_earlier_backup_of_the_run(
    tmp_path: Path, case: str
) -> None:
    run = closed_run(tmp_path / "run.sqlite")
    make, reason = NOT_A_BACKUP[case]
    run, out = make(tmp_path, run)
    before = out.read_bytes()
    code, stdout, err = poet("backup", "--db", run, "--out", out)
    assert_one_line(code, stdout, err, "backup", f"{out}: exists and is not an earlier backup of this run (")
    assert reason in err and err.endswith("choose another --out or remove it\n"), err
    assert out.read_bytes() == before  # left exactly as it was
    assert not list(tmp_path.glob(".*.tmp*")), "a temporary file was left behind"


def test_backup_replaces_an_earlier_backup_of_the_same_run(tmp_path: Path) -> None:
    run = Run.create(tmp_path / "run.sqlite").iterate(2)  # still running: the coordinator has it open
    try:
        out = tmp_path / "copy.sqlite"
        assert poet("backup", "--db", run.store.path, "--out", out)[0] == 0
        assert last_iteration(out) == 1
        run.iterate(3)
        code, stdout, err = poet("backup", "--db", run.store.path, "--out", out)
        assert code == 0, err
        assert stdout.startswith(f"wrote {out}: iterations up to 4, ")
        assert last_iteration(out) == 4
        code, _, err = poet("backup", "--db", run.store.path, "--out", out)  # the same iteration again
        assert code == 0, err
    finally:
        run.store.close()


def test_backup_replaces_a_backup_taken_before_the_first_iteration(tmp_path: Path) -> None:
    """The run id tells whose it is when no iteration does (an hourly backup's first slot)."""
    run = Run.create(tmp_path / "run.sqlite")
    try:
        out = tmp_path / "copy.sqlite"
        assert poet("backup", "--db", run.store.path, "--out", out)[0] == 0
        run.iterate(2)
        code, stdout, err = poet("backup", "--db", run.store.path, "--out", out)
        assert code == 0 and stdout.startswith(f"wrote {out}: iterations up to 1, "), err
    finally:
        run.store.close()


@pytest.mark.parametrize("suffix", ["-wal", "-shm", "-journal"])
@pytest.mark.parametrize("out_exists", [False, True], ids=["new-out", "earlier-backup"])
def test_backup_refuses_sqlite_files_left_beside_out(tmp_path: Path, suffix: str, out_exists: bool) -> None:
    run = closed_run(tmp_path / "run.sqlite")
    out = tmp_path / "copy.sqlite"
    if out_exists:
        assert poet("backup", "--db", run, "--out", out)[0] == 0
    stale = out.with_name(out.name + suffix)
    if suffix == "-wal":  # the log of another run, which SQLite would replay into the new copy
        other = Run.create(tmp_path / "other.sqlite", started=1_800_000_000.5).iterate(1)
        try:
            shutil.copy(tmp_path / "other.sqlite-wal", stale)
        finally:
            other.store.close()
    else:
        stale.write_bytes(b"left by another database")
    before = out.read_bytes() if out_exists else None
    code, stdout, err = poet("backup", "--db", run, "--out", out)
    assert_one_line(code, stdout, err, "backup", f"{stale}: exists beside {out}, and SQLite would read it")
    assert stale.exists()
    assert (out.read_bytes() if out_exists else None) == before


def test_backup_refuses_a_folder_as_out(tmp_path: Path) -> None:
    run = closed_run(tmp_path / "run.sqlite")
    for out in (tmp_path, Path("/")):
        assert_one_line(*poet("backup", "--db", run, "--out", out), "backup", f"{out}: is a folder")


# ------------------------------------------------------------------ empty paths


@pytest.mark.parametrize(
    "args",
    [
        ("backup", "--db", "run.sqlite", "--out", ""),
        ("report", "--db", "run.sqlite", "--out", ""),
        ("export-metrics", "--db", "run.sqlite", "--out", ""),
        ("export", "--db", "run.sqlite", "--env", "0", "--out", ""),
        ("backup", "--db", "", "--out", "copy.sqlite"),
    ],
    ids=["backup", "report", "export-metrics", "export", "empty-db"],
)
def test_an_empty_path_is_refused_rather_than_meaning_this_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: tuple[str, ...]
) -> None:
    closed_run(tmp_path / "run.sqlite")
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.iterdir())
    usage_error(*poet(*args), args[0], "an empty path: give a file or folder name")
    assert sorted(tmp_path.iterdir()) == before  # nothing written in the current folder


# ------------------------------------------------------------------ integers beyond SQLite's


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (("export", "--db", "{db}", "--env", TOO_BIG, "--out", "{tmp}/a.npz"), "--env"),
        (
            ("export", "--db", "{db}", "--env", "0", "--iteration", TOO_BIG, "--out", "{tmp}/a.npz"),
            "--iteration",
        ),
        (("eval", "--db", "{db}", "--env", "0", "--iteration", "9" * 40), "--iteration"),
        (
            ("render", "--db", "{db}", "--active", "--iteration", TOO_BIG, "--out", "{tmp}/w.gif"),
            "--iteration",
        ),
    ],
    ids=["export-env", "export-iteration", "eval-iteration", "render-active-iteration"],
)
def test_an_integer_sqlite_cannot_hold_is_refused(tmp_path: Path, args: tuple[str, ...], flag: str) -> None:
    db = closed_run(tmp_path / "run.sqlite")
    code, out, err = poet(*(arg.format(db=db, tmp=tmp_path) for arg in args))
    usage_error(code, out, err, args[0], f"argument {flag}: expected an integer <= {SQLITE_INTEGER_MAX}, got")
    assert not list(tmp_path.glob("*.npz")) and not list(tmp_path.glob("*.gif"))


def test_the_largest_integer_sqlite_holds_is_looked_up(tmp_path: Path) -> None:
    db = closed_run(tmp_path / "run.sqlite")
    code, out, err = poet("export", "--db", db, "--env", SQLITE_INTEGER_MAX, "--out", tmp_path / "a.npz")
    assert_one_line(code, out, err, "export", f"no environment {SQLITE_INTEGER_MAX} (environments: 0)")


# ------------------------------------------------------------------ render: frame times a GIF can hold


@pytest.mark.parametrize(
    ("args", "limit"),
    [
        (("--every", 40000), "a GIF frame lasts at most 655.35 s, not 800: raise --fps or lower --every"),
        (("--every", 2, "--fps", 101), "a GIF shows at most 100 frames a second, not 101: lower --fps"),
    ],
)
def test_render_refuses_frame_times_a_gif_cannot_hold(tmp_path: Path, args: tuple, limit: str) -> None:
    db = closed_run(tmp_path / "run.sqlite")
    out = tmp_path / "w.gif"
    code, stdout, err = poet("render", "--db", db, "--env", 0, *args, "--max-steps", 20, "--out", out)
    assert_one_line(code, stdout, err, "render", limit)
    assert not out.exists() and not list(tmp_path.glob(".*"))


def test_render_writes_the_longest_frames_it_allows(tmp_path: Path) -> None:
    db = closed_run(tmp_path / "run.sqlite")
    out = tmp_path / "w.gif"
    code, _, err = poet("render", "--db", db, "--env", 0, "--every", 32767, "--max-steps", 20, "--out", out)
    assert code == 0, err
    from PIL import Image

    with Image.open(out) as gif:
        assert gif.info["duration"] == 655340  # 32767 steps at 50 a second, in milliseconds


# ------------------------------------------------------------------ export: the suffix's case


def test_export_writes_an_upper_case_suffix_under_its_own_name(tmp_path: Path) -> None:
    db = closed_run(tmp_path / "run.sqlite")
    out = tmp_path / "agent.NPZ"
    code, stdout, err = poet("export", "--db", db, "--env", 0, "--out", out)
    assert code == 0, err
    assert load_agent(out).env_id == 0
    assert sorted(p.name for p in tmp_path.iterdir() if "agent" in p.name) == ["agent.NPZ"]


# ------------------------------------------------------------------ report: a folder it cannot write

NOBODY = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]


@pytest.fixture
def unprivileged(tmp_path: Path) -> Iterator[Callable[..., subprocess.CompletedProcess]]:
    """``poet ARGS`` run in ``tmp_path`` by a user whom permissions bind: this one, or under root
    nobody (uid 65534, through setpriv), who may then pass through the folders above ``tmp_path``."""
    if os.geteuid() == 0 and shutil.which("setpriv") is None:
        pytest.skip("under root, needs setpriv (util-linux) to run poet as a user that permissions bind")
    prefix, opened = [], []
    if os.geteuid() == 0:
        prefix = NOBODY
        # pytest's folders are private (0700), and so may be those of the virtual environment
        # (CI makes it with mktemp -d): let nobody through them, not in
        for folder in dict.fromkeys([*tmp_path.parents, *Path(sys.prefix).parents]):
            mode = folder.stat().st_mode
            if not mode & stat.S_IXOTH:
                opened.append((folder, stat.S_IMODE(mode)))
                folder.chmod(stat.S_IMODE(mode) | stat.S_IXOTH)
    tmp_path.chmod(0o777)  # where SQLite makes the databases' -shm, and matplotlib its cache
    env = {**os.environ, "MPLCONFIGDIR": str(tmp_path / "mpl")}

    def run(*args: object) -> subprocess.CompletedProcess:
        command = [*prefix, sys.executable, "-m", "analysis.cli", *map(str, args)]
        return subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)

    try:
        yield run
    finally:
        for folder, mode in reversed(opened):
            folder.chmod(mode)


@pytest.mark.parametrize("which", ["run", "experiments"])
@pytest.mark.parametrize("blocked", ["folder", "file"])
def test_report_into_what_it_cannot_write_is_one_line(
    tmp_path: Path, unprivileged: Callable[..., subprocess.CompletedProcess], which: str, blocked: str
) -> None:
    closed_run(tmp_path / "run.sqlite")
    write_experiment(tmp_path / "es.sqlite", "es-alone", FLAT, [ControlRunRow(10.0), ControlRunRow(20.0)])
    out = tmp_path / "ro"
    out.mkdir()
    image = "scores.png" if which == "run" else "es-alone.png"
    if blocked == "folder":
        out.chmod(0o555)
        where = "ro"
    else:  # the folder is writable, one image in it (from an earlier report) is not
        out.chmod(0o777)
        (out / image).write_bytes(b"")
        (out / image).chmod(0o444)
        where = f"ro/{image}"
    inputs = ["--db", "run.sqlite"] if which == "run" else ["--experiment", "es.sqlite"]
    result = unprivileged("report", *inputs, "--out", "ro")
    assert result.returncode == 2, result.stderr
    assert result.stderr == f"poet report: {where}: cannot write (Permission denied)\n"
    assert sorted(p.name for p in out.iterdir()) == ([] if blocked == "folder" else [image])


# ------------------------------------------------------------------ report: each database once


def test_report_refuses_a_database_given_twice(tmp_path: Path) -> None:
    db = closed_run(tmp_path / "run.sqlite")
    other = closed_run(tmp_path / "other.sqlite", started=1_800_000_000.5)
    es = write_experiment(tmp_path / "es.sqlite", "es-alone", FLAT, [ControlRunRow(10.0)])
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.sqlite").symlink_to(db)
    (tmp_path / "hard.sqlite").hardlink_to(db)
    for dbs in [
        (db, db),
        (db, other, tmp_path / "sub" / ".." / "run.sqlite"),
        (db, tmp_path / "link.sqlite"),
        (db, tmp_path / "hard.sqlite"),
    ]:
        args = [arg for path in dbs for arg in ("--db", path)]
        code, out, err = poet("report", *args, "--out", tmp_path / "r")
        assert_one_line(code, out, err, "report", f"{dbs[-1]}: given twice")
    code, out, err = poet("report", "--experiment", es, "--experiment", es, "--out", tmp_path / "r")
    assert_one_line(code, out, err, "report", f"{es}: given twice: give each database once")
    assert not (tmp_path / "r").exists()


def test_the_report_of_runs_that_solved_nothing_draws_no_empty_legend(tmp_path: Path) -> None:
    a = closed_run(tmp_path / "a.sqlite")
    b = closed_run(tmp_path / "b.sqlite", started=1_800_000_000.5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, _, err = poet("report", "--db", a, "--db", b, "--out", tmp_path / "r")
    assert code == 0, err
    assert [str(w.message) for w in caught if "legend" in str(w.message)] == []
    assert (tmp_path / "r" / "classes.png").is_file()


@pytest.mark.parametrize(("flag", "what"), [("--agent", "an agent file"), ("--db", "a database")])
def test_a_folder_given_as_a_file_is_named_so(tmp_path: Path, flag: str, what: str) -> None:
    args = ("--agent", tmp_path) if flag == "--agent" else ("--db", tmp_path, "--env", "0")
    code, out, err = poet("eval", *args, "--suite", "single")
    assert (code, out) == (2, "") and err == f"poet eval: {tmp_path}: is a folder, not {what}\n", err
