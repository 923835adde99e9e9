"""The progress display on a pseudo-terminal, as a terminal emulator (pyte) shows it, and off one.

The block is written to one stream and log records to another, both on the same
terminal, as the coordinator does with stdout and stderr.
"""

from __future__ import annotations

import fcntl
import io
import logging
import os
import struct
import termios
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import SimpleNamespace
from unittest import mock

import pyte
import pytest

from coordinator.algorithm.poet import IterationSummary
from coordinator.progress import Progress

END = b"<end of test output>"
LOG_FORMAT = "%(levelname)s %(message)s"


class Terminal:
    """A pseudo-terminal of ``columns`` x ``rows`` whose output is read into a pyte screen."""

    def __init__(self, columns: int, rows: int) -> None:
        self.master, self.slave = os.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
        self.screen = pyte.Screen(columns, rows)
        self._output = bytearray()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        """Read the terminal's output until the end mark (a reader keeps the pty from filling up)."""
        while END not in self._output:
            self._output += os.read(self.master, 65536)

    def stream(self) -> io.TextIOWrapper:
        """A text stream on the terminal, with its own buffer (like stdout beside stderr)."""
        return open(self.slave, "w", closefd=False)

    def lines(self) -> list[str]:
        """The screen's non-blank lines once everything written so far has arrived."""
        os.write(self.slave, END)
        self._reader.join(timeout=10)
        assert not self._reader.is_alive(), "the end mark never came through the terminal"
        stream = pyte.Stream(self.screen)
        stream.feed(self._output.split(END)[0].decode())
        return [line.rstrip() for line in self.screen.display if line.strip()]

    def close(self) -> None:
        os.close(self.slave)
        os.close(self.master)


@contextmanager
def terminal(columns: int = 160, rows: int = 30) -> Iterator[Terminal]:
    """The terminal, with the environment saying its size (rich sizes its console by the standard
    streams' terminal, which this is not, or by ``COLUMNS`` and ``LINES``) and a capable ``TERM``."""
    term = Terminal(columns, rows)
    size = {"COLUMNS": str(columns), "LINES": str(rows), "TERM": "xterm"}
    try:
        with mock.patch.dict(os.environ, size):
            yield term
    finally:
        term.close()


def summary(iteration: int, envs: int = 2) -> IterationSummary:
    scores = {env_id: (10.0 * iteration + env_id, env_id == 0) for env_id in range(envs)}
    return IterationSummary(iteration, scores, 0, 1.0, 40, 4000)


def logger_on(stream: io.TextIOBase, name: str) -> logging.Logger:
    """A logger with one stream handler, as ``logging.basicConfig`` makes for the coordinator."""
    logger = logging.getLogger(name)
    logger.propagate = False
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    logger.handlers = [handler]
    logger.setLevel(logging.INFO)
    return logger


def on_screen(logged: list[str], block: list[str]) -> list[str]:
    """What the screen should show: every record, then the block (as a screen row, no trailing blanks)."""
    return [f"INFO {text}" for text in logged] + [line.rstrip() for line in block]


def final_block(iterations: int | None, t: int, envs: int = 2) -> list[str]:
    """The block drawn for iteration ``t`` (by a fresh display: ``lines`` keeps timing history)."""
    return Progress(SimpleNamespace(worker_count=2), iterations, io.StringIO()).lines(summary(t, envs))


def drive(progress: Progress, logger: logging.Logger, iterations: int, envs: int = 2) -> list[str]:
    """Iterations interleaved with log records (some iterations log several); the records' texts."""
    logged = []
    with progress.below_log(logger):
        for t in range(iterations):
            for n in range(t % 3):
                logged.append(f"iteration {t}: event {n}")
                logger.info(logged[-1])
            progress(summary(t, envs))
    return logged


def test_on_a_terminal_log_lines_stay_above_the_block_and_no_stale_line_remains() -> None:
    with terminal() as term:
        out, err = term.stream(), term.stream()
        progress = Progress(SimpleNamespace(worker_count=2), 6, stream=out)
        logged = drive(progress, logger_on(err, "test.progress.terminal"), 6)
        screen = term.lines()
    assert screen == on_screen(logged, final_block(6, 5))


def test_a_block_wider_than_the_terminal_is_wrapped_and_erased_whole() -> None:
    """Each wide line is wrapped onto rows (between words) and every row is erased with it: the
    rows under the records hold the last block's words once each, and nothing of earlier ones."""
    columns = 60
    with terminal(columns=columns) as term:
        out, err = term.stream(), term.stream()
        progress = Progress(SimpleNamespace(worker_count=2), None, stream=out)
        logged = drive(progress, logger_on(err, "test.progress.narrow"), 5, envs=6)
        screen = term.lines()
    block = final_block(None, 4, envs=6)
    assert all(len(line) > columns for line in block)  # each wraps onto several rows
    records = on_screen(logged, [])
    assert screen[: len(records)] == records
    rows = screen[len(records) :]
    assert len(rows) > len(block)
    assert " ".join(rows).split() == " ".join(block).split()


def test_a_record_after_the_display_ends_goes_below_the_kept_block() -> None:
    with terminal() as term:
        out, err = term.stream(), term.stream()
        progress = Progress(SimpleNamespace(worker_count=2), 3, stream=out)
        logger = logger_on(err, "test.progress.after")
        logged = drive(progress, logger, 3)
        logger.info("the run is complete")
        screen = term.lines()
    assert screen == on_screen(logged, final_block(3, 2)) + ["INFO the run is complete"]


def test_off_a_terminal_each_iteration_is_one_plain_line_and_the_log_is_untouched(
    caplog: pytest.LogCaptureFixture,
) -> None:
    out = io.StringIO()
    progress = Progress(SimpleNamespace(worker_count=3), 4, stream=out)
    logger = logging.getLogger("test.progress.plain")
    handlers = list(logger.handlers)
    with caplog.at_level(logging.INFO, logger=logger.name), progress.below_log(logger):
        assert logger.handlers == handlers
        logger.info("admitted env 1")
        progress(summary(0))
        progress(summary(1))
    text = out.getvalue()
    assert "\x1b" not in text
    assert text.splitlines()[1].startswith("iteration 1 | 2 active (1 solved), 0 archived | workers 3 |")
    assert text.splitlines()[1].endswith("scores  env 0:    10.0*  env 1:    11.0")
    assert len(text.splitlines()) == 2 and caplog.messages == ["admitted env 1"]


def test_after_ctrl_c_the_block_stays_the_cursor_shows_and_later_records_go_below() -> None:
    """What the coordinator does on Ctrl-C: the display ends by the exception, then it logs."""
    with terminal() as term:
        out, err = term.stream(), term.stream()
        progress = Progress(SimpleNamespace(worker_count=2), 4, stream=out)
        logger = logger_on(err, "test.progress.interrupt")
        with pytest.raises(KeyboardInterrupt), progress.below_log(logger):
            logger.info("started")
            progress(summary(0))
            progress(summary(1))
            raise KeyboardInterrupt
        logger.info("interrupted; the run keeps iterations up to 1")
        screen = term.lines()
        cursor_hidden = term.screen.cursor.hidden
    assert screen == on_screen(["started"], final_block(4, 1)) + [
        "INFO interrupted; the run keeps iterations up to 1"
    ]
    assert not cursor_hidden


def test_records_from_other_threads_land_whole_above_the_block() -> None:
    """Records come from the dispatcher's and Zenoh's threads while the main thread draws."""
    with terminal() as term:
        out, err = term.stream(), term.stream()
        progress = Progress(SimpleNamespace(worker_count=2), None, stream=out)
        logger = logger_on(err, "test.progress.threads")
        texts = [f"from a thread: record {n}" for n in range(20)]
        thread = threading.Thread(target=lambda: [logger.info(text) for text in texts])
        with progress.below_log(logger):
            thread.start()
            for t in range(50):
                progress(summary(t))
            thread.join()
            progress(summary(50))
        screen = term.lines()
    assert sorted(screen[:-2]) == sorted(f"INFO {text}" for text in texts)
    assert screen[-2:] == on_screen([], final_block(None, 50))


def test_the_display_draws_only_when_told_no_refresh_thread() -> None:
    """It must not cost the coordinator CPU between iterations: no thread redraws it."""
    with terminal() as term:
        progress = Progress(SimpleNamespace(worker_count=2), None, stream=term.stream())
        before = set(threading.enumerate())
        with progress.below_log(logging.getLogger("test.progress.idle")):
            progress(summary(0))
            assert set(threading.enumerate()) == before
        term.lines()


def test_a_handler_writing_elsewhere_keeps_its_records_and_its_stream() -> None:
    """A log file (or stderr redirected) gets every record as it did; none reaches the terminal."""
    elsewhere = io.StringIO()
    with terminal() as term:
        out, err = term.stream(), term.stream()
        progress = Progress(SimpleNamespace(worker_count=2), 2, stream=out)
        logger = logger_on(err, "test.progress.elsewhere")
        to_file = logging.StreamHandler(elsewhere)
        to_file.setFormatter(logging.Formatter("file: %(message)s"))
        logger.addHandler(to_file)
        logged = drive(progress, logger, 3)
        screen = term.lines()
    assert to_file.stream is elsewhere
    assert elsewhere.getvalue().splitlines() == [f"file: {text}" for text in logged]
    assert screen == on_screen(logged, final_block(2, 2))


def test_a_dumb_terminal_gets_plain_lines() -> None:
    """``TERM=dumb`` (an editor's shell buffer) cannot move the cursor: one line per iteration."""
    with terminal() as term, mock.patch.dict(os.environ, {"TERM": "dumb"}):
        out, err = term.stream(), term.stream()
        progress = Progress(SimpleNamespace(worker_count=2), None, stream=out)
        logger = logger_on(err, "test.progress.dumb")
        with progress.below_log(logger):
            logger.info("admitted env 1")
            progress(summary(0))
        screen = term.lines()
    assert screen[0] == "INFO admitted env 1"
    assert screen[1].startswith("iteration 0 | 2 active (1 solved)") and len(screen) == 2
