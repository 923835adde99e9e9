"""Live progress of a run: a block kept below the log on a terminal, one line per iteration elsewhere.

On a terminal the block (on stdout) and the log (on stderr) share one screen, and the
block is redrawn by moving the cursor up over the rows it covers.  Anything written in
between would be erased or left behind as a stale row, so while ``Progress.below_log``
is in effect every record of the given logger goes through the block: the block is
erased, the record written by the logger's own handler, the block drawn again below
it.  Log lines thus scroll above the block and stay.  Rows are counted at the
terminal's width, so a wrapped line is erased whole.  Output that bypasses logging
(such as local worker processes writing to the same terminal) is not coordinated.
When stdout is not a terminal, each iteration is one plain line and the log is left
alone: no escape codes.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TextIO

from coordinator.algorithm.poet import IterationSummary
from coordinator.service import RolloutService

_UP = "\x1b[{}F"  # to the start of the line that many rows up
_ERASE_BELOW = "\x1b[J"  # clear from the cursor to the end of the screen


def duration(seconds: float) -> str:
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{seconds:02d}s"


def _rows(line: str, columns: int) -> int:
    """Terminal rows ``line`` takes when printed with a newline (0 columns: width unknown)."""
    return max(1, math.ceil(len(line) / columns)) if columns > 0 else 1


def _columns(stream: TextIO) -> int:
    """The terminal's width, 0 if it does not say (a pseudo-terminal nobody sized)."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except OSError:
        return 0


class _AboveBlock(logging.Handler):
    """Writes each record through ``inner`` (format, filters, stream) with the block out of the way."""

    def __init__(self, inner: logging.Handler, progress: Progress) -> None:
        super().__init__(inner.level)
        self.inner = inner
        self.progress = progress

    def emit(self, record: logging.LogRecord) -> None:
        self.progress._above(lambda: self.inner.handle(record))


class Progress:
    """Shows iteration, pairs with scores (* = solved), workers, episodes/s and ETA."""

    def __init__(self, service: RolloutService, iterations: int | None, stream: TextIO = sys.stdout) -> None:
        self.service = service
        self.iterations = iterations
        self.stream = stream
        self.live = stream.isatty()
        self._recent: deque[float] = deque(maxlen=20)
        self._block: list[str] = []
        self._rows = 0  # terminal rows the block covers now, above the cursor
        self._lock = threading.RLock()  # records come from any thread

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
        """Display one step's text: ``lines[0]`` heads it, the rest detail it (one line off a terminal)."""
        with self._lock:
            if not self.live:
                self.stream.write(" | ".join([lines[0], *(line.strip() for line in lines[1:])]) + "\n")
            else:
                self._erase()
                self._block = lines
                self._draw()
            self.stream.flush()

    @contextmanager
    def below_log(self, logger: logging.Logger) -> Iterator[None]:
        """Keep the block below ``logger``'s records on a terminal (its handlers are wrapped meanwhile).

        On exit the handlers are restored and the block stays on screen as last drawn;
        whatever is written afterwards goes below it.
        """
        if not self.live:
            yield
            return
        handlers = list(logger.handlers)
        wrapped = [_AboveBlock(handler, self) for handler in handlers]
        self._swap(logger, handlers, wrapped)
        try:
            yield
        finally:
            self._swap(logger, wrapped, handlers)
            with self._lock:
                self._block, self._rows = [], 0

    @staticmethod
    def _swap(logger: logging.Logger, old: list[logging.Handler], new: list[logging.Handler]) -> None:
        for handler in old:
            logger.removeHandler(handler)
        for handler in new:
            logger.addHandler(handler)

    def _above(self, write: Callable[[], None]) -> None:
        """Run ``write`` (output to the terminal) with the block erased, then redraw the block."""
        with self._lock:
            self._erase()
            self.stream.flush()  # the erase reaches the screen before what ``write`` sends elsewhere
            write()
            self._draw()
            self.stream.flush()

    def _erase(self) -> None:
        if self._rows:
            self.stream.write(_UP.format(self._rows) + _ERASE_BELOW)
            self._rows = 0

    def _draw(self) -> None:
        columns = _columns(self.stream)
        for line in self._block:
            self.stream.write(line + "\n")
        self._rows = sum(_rows(line, columns) for line in self._block)
