"""``poet eval``: an agent's scores on a named test suite over N seeds, as a table and a CSV file.

Every test (``analysis.evaluation.suites``) is run at seeds 0 .. N-1.  Obstacle courses run in
the lockstep rollouts the workers use (``worker.rollouts.rollout``), so a score here is the
one a run would record for the same agent, course and step limit, bit for bit.
Gymnasium's walkers run through ``gymnasium.make`` itself, with their own courses,
time limits and rewards; their courses come from NumPy's ``Generator`` and may
differ between NumPy releases.  A walker *reached the end* when its hull passed the
course's finish (``(TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP``, the same for
both), and *solved* it by its suite's rule: in the paper's sense (reached the end with
a score of at least 230), or for dcd's suites in dcd's (a return above 230).  The
table ends with the suite's mean over its tests, the agent's own genes not counted:
the mean score and the mean solved rate, as dcd and ACCEL report their benchmarks.

The CSV has one row per episode: ``env_id`` (empty for an exported agent of no run),
``agent``, ``test``, ``group``, ``course`` (the genes as JSON, or the gymnasium id),
``seed``, ``max_steps``, ``score`` (full precision), ``steps``, ``reached_end`` and
``solved`` (0 or 1, by the suite's rule).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import gymnasium
import numpy as np
from gymnasium.envs.box2d import bipedal_walker

from analysis.evaluation.suites import OWN, SuiteTest, rule, suite
from analysis.report.summary import genes_text
from analysis.run import write_atomically
from coordinator.storage.reader import Agent
from protocol.encoding import DEFAULT_MAX_STEPS
from worker.rollouts.policy import BatchedPolicy
from worker.rollouts.rollout import rollout_rows

GYMNASIUM_FINISH_X = (
    bipedal_walker.TERRAIN_LENGTH - bipedal_walker.TERRAIN_GRASS
) * bipedal_walker.TERRAIN_STEP
CSV_COLUMNS = (
    "env_id", "agent", "test", "group", "course", "seed", "max_steps",
    "score", "steps", "reached_end", "solved",
)  # fmt: skip


@dataclass(frozen=True)
class EpisodeResult:
    """One episode of an agent on one test at one seed."""

    test: SuiteTest
    seed: int
    max_steps: int
    score: float
    steps: int
    reached_end: bool

    @property
    def solved(self) -> bool:
        return self.test.rule.passes(self.score, self.reached_end)


@dataclass(frozen=True)
class SuiteTestSummary:
    """One test's episodes, summarized."""

    test: SuiteTest
    episodes: tuple[EpisodeResult, ...]

    @property
    def scores(self) -> np.ndarray:
        return np.array([episode.score for episode in self.episodes])

    @property
    def mean(self) -> float:
        return float(self.scores.mean())

    @property
    def std(self) -> float:
        return float(self.scores.std())

    @property
    def mean_steps(self) -> float:
        return float(np.mean([episode.steps for episode in self.episodes]))

    @property
    def reached_end(self) -> int:
        return sum(episode.reached_end for episode in self.episodes)

    @property
    def solved(self) -> int:
        return sum(episode.solved for episode in self.episodes)


class SuiteMean(NamedTuple):
    """A suite's mean over its tests (own genes not counted)."""

    tests: int
    score: float
    solved_rate: float


@dataclass(frozen=True)
class Evaluation:
    """An agent's episodes on every test of a suite, in test order, seeds ascending."""

    agent: Agent
    suite: str
    seeds: int
    episodes: tuple[EpisodeResult, ...]

    def summaries(self) -> list[SuiteTestSummary]:
        by_test: dict[SuiteTest, list[EpisodeResult]] = {}
        for episode in self.episodes:
            by_test.setdefault(episode.test, []).append(episode)
        return [SuiteTestSummary(test, tuple(episodes)) for test, episodes in by_test.items()]

    def suite_mean(self) -> SuiteMean:
        """The mean score and solved rate averaged over the suite's tests, own genes not counted: a
        benchmark's summary as dcd and ACCEL give it beside each level's."""
        tests = [summary for summary in self.summaries() if summary.test.name != OWN]
        return SuiteMean(
            len(tests),
            float(np.mean([summary.mean for summary in tests])),
            float(np.mean([summary.solved / len(summary.episodes) for summary in tests])),
        )


def episode_limit(test: SuiteTest, max_steps: int | None) -> int:
    """A test's step limit: ``max_steps`` if given, else gymnasium's for its walkers and 2000 for ours."""
    if max_steps is not None:
        return max_steps
    if test.gym_id is not None:
        return gymnasium.spec(test.gym_id).max_episode_steps
    return DEFAULT_MAX_STEPS


def gymnasium_episodes(
    theta: np.ndarray, test: SuiteTest, seeds: Sequence[int], max_steps: int
) -> list[EpisodeResult]:
    """Episodes of the controller on gymnasium's own walker ``test.gym_id``, one per seed."""
    env = gymnasium.make(test.gym_id, max_episode_steps=max_steps)
    policy = BatchedPolicy(theta)
    results = []
    try:
        for seed in seeds:
            observation, _ = env.reset(seed=seed)
            score, steps, done = 0.0, 0, False
            while not done:
                observation, reward, terminated, truncated, _ = env.step(policy.act(observation[None])[0])
                score += float(reward)
                steps += 1
                done = terminated or truncated
            reached_end = env.unwrapped.hull.position[0] > GYMNASIUM_FINISH_X
            results.append(EpisodeResult(test, seed, max_steps, score, steps, bool(reached_end)))
    finally:
        env.close()
    return results


def evaluate(
    agents: Sequence[Agent], suite_name: str, seeds: int, max_steps: int | None = None
) -> list[Evaluation]:
    """Each agent on every test of ``suite_name`` at seeds 0 .. ``seeds`` - 1.

    The obstacle-course episodes of all agents run together, in lockstep groups.
    """
    plans = [suite(suite_name, agent.encoding) for agent in agents]
    rows = [
        (a, test, seed)
        for a, tests in enumerate(plans)
        for test in tests
        if test.gym_id is None
        for seed in range(seeds)
    ]
    courses: dict[tuple[int, SuiteTest, int], EpisodeResult] = {}
    if rows:
        limit = episode_limit(rows[0][1], max_steps)  # the same for every obstacle course
        params = np.stack([agents[a].theta for a, _, _ in rows])
        outcomes = rollout_rows(params, [(test.encoding, seed) for _, test, seed in rows], limit)
        for (a, test, seed), outcome in zip(rows, outcomes):
            courses[a, test, seed] = EpisodeResult(
                test, seed, limit, outcome.reward, outcome.steps, outcome.reached_end
            )
    evaluations = []
    for a, (agent, tests) in enumerate(zip(agents, plans)):
        episodes: list[EpisodeResult] = []
        for test in tests:
            if test.gym_id is None:
                episodes += [courses[a, test, seed] for seed in range(seeds)]
            else:
                episodes += gymnasium_episodes(
                    agent.theta, test, range(seeds), episode_limit(test, max_steps)
                )
        evaluations.append(Evaluation(agent, suite_name, seeds, tuple(episodes)))
    return evaluations


# ------------------------------------------------------------------ output


def _course(test: SuiteTest) -> str:
    return test.gym_id or json.dumps(test.encoding.to_dict(), sort_keys=True)


def write_csv(evaluations: Sequence[Evaluation], out: Path) -> None:
    """Every episode of ``evaluations`` as one CSV row (columns: ``CSV_COLUMNS``)."""
    rows = [
        {
            "env_id": "" if e.agent.env_id is None else e.agent.env_id,
            "agent": e.agent.describe(),
            "test": episode.test.name,
            "group": episode.test.group,
            "course": _course(episode.test),
            "seed": episode.seed,
            "max_steps": episode.max_steps,
            "score": repr(episode.score),
            "steps": episode.steps,
            "reached_end": int(episode.reached_end),
            "solved": int(episode.solved),
        }
        for e in evaluations
        for episode in e.episodes
    ]

    def write(path: Path) -> None:
        with path.open("w", newline="", encoding="utf-8") as file:
            writer = csv.DictWriter(file, fieldnames=CSV_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)

    write_atomically(out, write)


TABLE_HEADERS = ("test", "group", "mean", "std", "min", "max", "steps", "end", "solved")


def table_rows(evaluation: Evaluation) -> list[tuple[str, ...]]:
    """The table's rows as text: one per test (scores to one decimal, counts of episodes)."""
    rows = []
    for summary in evaluation.summaries():
        n = len(summary.episodes)
        rows.append(
            (
                summary.test.name,
                summary.test.group,
                f"{summary.mean:.1f}",
                f"{summary.std:.1f}",
                f"{summary.scores.min():.1f}",
                f"{summary.scores.max():.1f}",
                f"{summary.mean_steps:.0f}",
                f"{summary.reached_end}/{n}",
                f"{summary.solved}/{n}",
            )
        )
    return rows


def format_table(evaluation: Evaluation) -> str:
    """The evaluation as a plain-text table under a line saying whose it is."""
    rows = [TABLE_HEADERS, *table_rows(evaluation)]
    widths = [max(len(row[i]) for row in rows) for i in range(len(TABLE_HEADERS))]
    lines = [
        "  ".join(cell.ljust(w) if i < 2 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
        for row in rows
    ]
    seeds = "seed 0" if evaluation.seeds == 1 else f"seeds 0-{evaluation.seeds - 1}"
    agent = evaluation.agent
    title = f"{agent.describe()} ({genes_text(agent.encoding)}): suite {evaluation.suite}, {seeds}"
    mean = evaluation.suite_mean()
    footer = (
        f"suite mean over {mean.tests} tests ({OWN} not counted): score {mean.score:.1f}, solved rate "
        f"{mean.solved_rate:.1%} (solved: {rule(evaluation.suite).text})"
    )
    return "\n".join([title, *lines, footer])
