"""Live progress of a run: a block kept below the log on a terminal, one line per iteration elsewhere.

On a terminal the block is rich's ``Live`` display on stdout, redrawn once per iteration
(no refresh thread: between iterations it costs nothing).  The log shares the screen, so
while ``Progress.below_log`` is in effect, each handler of the given logger that writes
to the same terminal has its stream replaced by rich's ``FileProxy``: each record, as
that handler formats it, is printed through the display's console, which moves the block
out of the way, prints the record and draws the block again below it.  Log lines thus
scroll above the block and stay.  Handlers that write elsewhere (a file, stderr
redirected) are left alone, as is output that bypasses logging (such as local worker
processes writing to the same terminal).  When stdout is not a terminal, or a dumb one
(``TERM=dumb``), each iteration is one plain line and the log is left alone: no escape
codes.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO, TextIO

from rich.console import Console
from rich.file_proxy import FileProxy
from rich.live import Live
from rich.text import Text

from coordinator.algorithm.poet import IterationSummary
from coordinator.service import RolloutService


def duration(seconds: float) -> str:
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{seconds:02d}s"


def _same_terminal(stream: IO[str], terminal: IO[str]) -> bool:
    """Whether ``stream`` writes to the terminal ``terminal`` writes to (stderr beside stdout)."""
    try:
        return stream.isatty() and os.path.samestat(os.fstat(stream.fileno()), os.fstat(terminal.fileno()))
    except (AttributeError, OSError, ValueError):  # no file descriptor: not a terminal
        return False


class _AboveBlock(FileProxy):
    """A handler's stream while the block is shown: its lines printed above the block, one
    writer at a time (records come from any thread, the block from the main one)."""

    def __init__(self, console: Console, stream: IO[str], lock: threading.RLock) -> None:
        super().__init__(console, stream)
        self._block_lock = lock

    def write(self, text: str) -> int:
        with self._block_lock:
            return super().write(text)

    def flush(self) -> None:
        with self._block_lock:
            super().flush()


class Progress:
    """Shows iteration, pairs with scores (* = solved), workers, episodes/s and ETA."""

    def __init__(self, service: RolloutService, iterations: int | None, stream: TextIO = sys.stdout) -> None:
        self.service = service
        self.iterations = iterations
        self.stream = stream
        self._recent: deque[float] = deque(maxlen=20)
        self._lock = threading.RLock()  # held while anything is written to the console
        console = None
        if stream.isatty():
            console = Console(file=stream, force_terminal=True, markup=False, emoji=False, highlight=False)
        self.live = console is not None and not console.is_dumb_terminal
        self._console = console if self.live else None
        self._display: Live | None = None  # the block on screen now, from the first step on

    def lines(self, summary: IterationSummary) -> list[str]:
        """The text for one iteration, first line being the log line's summary."""
        self._recent.append(summary.seconds)
        rate = summary.episodes / summary.seconds if summary.seconds > 0 else 0.0
        eta = ""
        if self.iterations is not None:
            left = self.iterations - summary.iteration - 1
            eta = f" | ETA {duration(left * sum(self._recent) / len(self._recent))}"
        solved = sum(1 for _, is_solved in summary.scores.values() if is_solved)
        head = (
            f"iteration {summary.iteration} | {len(summary.scores)} active ({solved} solved), "
            f"{summary.archived} archived | workers {self.service.worker_count} | "
            f"{rate:,.0f} episodes/s | {summary.seconds:.1f} s/iteration{eta}"
        )
        if summary.uncommitted:
            head += f" | {summary.uncommitted} awaiting verification"
        scores = "  ".join(
            f"env {env_id}: {score:7.1f}{'*' if is_solved else ' '}"
            for env_id, (score, is_solved) in sorted(summary.scores.items())
        )
        return [head, f"  scores  {scores}"]

    def __call__(self, summary: IterationSummary) -> None:
        self.show(self.lines(summary))

    def show(self, lines: list[str]) -> None:
        """Display one step's text: ``lines[0]`` heads it, the rest detail it (one line off a terminal).

        On a terminal the block stays until ``below_log`` ends; each call redraws it once.
        """
        with self._lock:
            if self._console is None:
                self.stream.write(" | ".join([lines[0], *(line.strip() for line in lines[1:])]) + "\n")
                self.stream.flush()
                return
            if self._display is None:  # a new one: it knows nothing of rows drawn before it
                self._display = Live(
                    console=self._console, auto_refresh=False, redirect_stdout=False, redirect_stderr=False
                )
                self._display.start()
            self._display.update(Text("\n".join(lines)), refresh=True)

    @contextmanager
    def below_log(self, logger: logging.Logger) -> Iterator[None]:
        """Keep the block below ``logger``'s records on a terminal (its handlers' streams are
        proxied meanwhile).

        On exit (a Ctrl-C included) the streams are restored and the block stays on screen
        as last drawn; whatever is written afterwards goes below it.
        """
        if self._console is None:
            yield
            return
        handlers = [
            handler
            for handler in logger.handlers
            if isinstance(handler, logging.StreamHandler) and _same_terminal(handler.stream, self.stream)
        ]
        streams = [handler.stream for handler in handlers]
        for handler, stream in zip(handlers, streams):
            handler.setStream(_AboveBlock(self._console, stream, self._lock))
        try:
            yield
        finally:
            with self._lock:  # the block's last drawing, then a newline: later output goes below it
                if self._display is not None:
                    self._display.stop()
                    self._display = None
            # not under the lock: a handler holds its own lock while it waits for ours
            for handler, stream in zip(handlers, streams):
                handler.setStream(stream)
