"""Live progress of a run: a redrawn block on a terminal, one line per iteration in a log."""

from __future__ import annotations

import sys
from collections import deque
from typing import TextIO

from coordinator.poet import IterationSummary
from coordinator.service import RolloutService

_CLEAR_LINE = "\x1b[2K"
_UP = "\x1b[{}A"


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{seconds:02d}s"


class Progress:
    """Shows iteration, pairs with scores (* = solved), workers, episodes/s and ETA."""

    def __init__(self, service: RolloutService, iterations: int | None, stream: TextIO = sys.stdout) -> None:
        self.service = service
        self.iterations = iterations
        self.stream = stream
        self.live = stream.isatty()
        self._recent: deque[float] = deque(maxlen=20)
        self._drawn = 0

    def lines(self, summary: IterationSummary) -> list[str]:
        """The text for one iteration, first line being the log line's summary."""
        self._recent.append(summary.seconds)
        rate = summary.episodes / summary.seconds if summary.seconds > 0 else 0.0
        eta = ""
        if self.iterations is not None:
            left = self.iterations - summary.iteration - 1
            eta = f" | ETA {_duration(left * sum(self._recent) / len(self._recent))}"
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
        lines = self.lines(summary)
        if not self.live:
            self.stream.write(" | ".join([lines[0], lines[1].strip()]) + "\n")
        else:
            if self._drawn:
                self.stream.write(_UP.format(self._drawn))
            for line in lines:
                self.stream.write(_CLEAR_LINE + line + "\n")
            self._drawn = len(lines)
        self.stream.flush()
