"""A control experiment's progress lines, shown as POET's are (``coordinator.progress.Progress``).

    step 12 | 2 running, 0 finished | workers 2 | 410 episodes/s | 0.4 s/step | ETA 0m05s
      runs  run 0:  -23.1  env 0 (closest reached 0.10, solved 0.10)  run 1: ...

A run's entry is its latest score, ``*`` once it reached and solved the target; for the
direct-path control also the index of the environment it is on and the normalized
distances to the target of the closest environments it reached and solved
(``coordinator.experiments.closest``).
"""

from __future__ import annotations

from collections import deque

from coordinator.experiments.runner import RoundSummary
from coordinator.experiments.store import Definition, RunOutcome
from coordinator.progress import duration


class RoundLines:
    """Turns round summaries into the two lines ``Progress.show`` displays."""

    def __init__(self, definition: Definition) -> None:
        self.definition = definition
        self._recent: deque[float] = deque(maxlen=20)

    def __call__(self, summary: RoundSummary, workers: int) -> list[str]:
        self._recent.append(summary.seconds)
        rate = summary.episodes / summary.seconds if summary.seconds > 0 else 0.0
        running = sum(1 for run in summary.runs if not run.finished)
        left = max(0, self.definition.budget_es_steps - summary.step) if running else 0  # + the last agent's
        eta = duration(left * sum(self._recent) / len(self._recent))
        head = (
            f"step {summary.step} | {running} running, {len(summary.runs) - running} finished | "
            f"workers {workers} | {rate:,.0f} episodes/s | {summary.seconds:.1f} s/step | ETA {eta}"
        )
        if summary.uncommitted:
            head += f" | {summary.uncommitted} awaiting verification"
        return [head, "  runs  " + "  ".join(self._entry(run) for run in summary.runs)]

    def _entry(self, run: RunOutcome) -> str:
        score = "   n/a" if run.final_score is None else f"{run.final_score:7.1f}"
        text = f"run {run.index}: {score}{'*' if run.reached_target else ' '}"
        if self.definition.kind == "direct-path":
            text += (
                f" env {len(run.path) - 1} (closest reached {run.closest_reached_distance:.2f}, "
                f"solved {run.closest_distance:.2f})"
            )
        return text
