"""The one reader of run databases: its records against a run built here by hand, iteration by iteration.

Every expectation below is worked out by hand from the records committed (no SQL), so
the reader's counts are checked against the paper's definitions, not against
themselves: solved (the far end and at least 230), and transfers (one replacement
attempt per target per transfer round; child tests apart).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from coordinator.algorithm.environments import Fate
from coordinator.algorithm.es import fresh_state
from coordinator.algorithm.state import (
    CandidateKind,
    ChildOutcome,
    IterationLog,
    IterationRecord,
    Pair,
    RunState,
    Score,
    TransferCandidate,
)
from coordinator.config import PoetConfig
from coordinator.metrics import metric_rows, score_rows
from coordinator.status import status
from coordinator.storage import RunStore
from coordinator.storage.reader import Ban, Environment, LoggedIteration, NotInRun, RunReader, TransferCounts
from protocol.encoding import SOLVED_SCORE, EnvEncoding, is_solved

CONFIG = PoetConfig.of(population=8, noise_size=2**18, max_steps=77)
ROUGH = EnvEncoding(roughness=1.5)
STUMPS = EnvEncoding(stump_height=(0.2, 0.6))


def _pair(
    env_id: int, encoding: EnvEncoding, parent: int | None, created: int, novelty: float | None
) -> Pair:
    theta = np.full(4, float(env_id))
    return Pair(
        env_id, encoding, 100 + env_id, parent, created, theta, fresh_state(CONFIG.es), novelty
    )


def _score(t: int, env_id: int, score: float, reached_end: bool) -> Score:
    return Score(t, env_id, score, 10 * (t + 1), reached_end)


def _child(t: int, child: int, parent: int, fate: Fate, env_id: int | None = None) -> ChildOutcome:
    return ChildOutcome(t, child, parent, ROUGH, 200 + child, fate, 1.0, 0.5, None, env_id)


def _transfers(t: int, rows: list[tuple]) -> list[TransferCandidate]:
    """(source, target, child, kind, accepted) per candidate, numbered as the main loop numbers them."""
    return [
        TransferCandidate(
            t,
            attempt,
            source,
            kind,
            float(attempt),
            None if target is None else -1.0,
            accepted,
            target,
            child,
        )
        for attempt, (source, target, child, kind, accepted) in enumerate(rows)
    ]


def _log(t: int) -> IterationLog:
    return IterationLog(finished_at=1000.0 + t, seconds=0.5, episodes=4, env_steps=40, workers=2)


DIRECT, PROPOSAL = CandidateKind.DIRECT, CandidateKind.PROPOSAL


def _records() -> list[IterationRecord]:
    """Four iterations: env 1 admitted at 1, env 2 at 2; transfer rounds at 2 and 3; env 0 archived at 3."""
    env0, env1, env2 = (
        _pair(0, EnvEncoding(), None, 0, None),
        _pair(1, ROUGH, 0, 1, 1.5),
        _pair(2, STUMPS, 1, 2, 2.5),
    )
    archived0 = replace(env0, archived_iteration=3)

    def record(t: int, changed: list[Pair], next_env_id: int, **rows) -> IterationRecord:
        state = RunState(t + 1, {"t": t}, next_env_id, [])
        return IterationRecord(t, state, changed_pairs=changed, log=_log(t), **rows)

    return [
        record(0, [env0], 1, scores=[_score(0, 0, 240.0, False)], snapshots=[env0]),  # high, short of the end
        record(
            1,
            [env0, env1],
            2,
            scores=[_score(1, 0, SOLVED_SCORE, True)],  # exactly the threshold, at the end: solved
            children=[
                _child(1, 0, 0, Fate.ADMITTED, 1),
                _child(1, 1, 0, Fate.FAILED_MC),
                _child(1, 2, 0, Fate.OVER_CAP),
            ],
            # child 0's test: its parent's own agent wins
            transfers=_transfers(1, [(0, None, 0, DIRECT, True), (0, None, 0, PROPOSAL, False)]),
        ),
        record(
            2,
            [env0, env1, env2],
            3,
            scores=[_score(2, 0, 229.99, True), _score(2, 1, 300.0, True)],
            children=[_child(2, 0, 1, Fate.ADMITTED, 2)],
            transfers=_transfers(
                2,
                [
                    (0, None, 0, DIRECT, True),  # the child of env 1 takes env 0's agent
                    (1, None, 0, DIRECT, False),
                    (1, 0, None, DIRECT, False),  # target 0: replaced by env 1's proposal
                    (1, 0, None, PROPOSAL, True),
                    (0, 1, None, DIRECT, False),  # target 1: an attempt that fails
                    (0, 1, None, PROPOSAL, False),
                ],
            ),
        ),
        record(
            3,
            [archived0, env1, env2],
            3,
            scores=[_score(3, 1, 310.0, True), _score(3, 2, 5.0, False)],
            transfers=_transfers(
                3,
                [
                    (2, 1, None, DIRECT, True),  # target 1: replaced by env 2's agent
                    (2, 1, None, PROPOSAL, False),
                    (1, 2, None, DIRECT, False),  # target 2: fails
                    (1, 2, None, PROPOSAL, False),
                ],
            ),
            snapshots=[env1, env2],
        ),
    ]


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "run.sqlite"
    store = RunStore.create(path, CONFIG)
    for record in _records():
        store.commit_iteration(record)
    store.record_bans([{"worker_id": "w-9", "host": "h", "reason": "lied", "at": 5.0}])
    store.record_fingerprint("f" * 32)
    store.close()
    return path


def test_solved_is_the_far_end_and_at_least_230() -> None:
    assert is_solved(SOLVED_SCORE, True) and is_solved(300.0, 1)
    assert not is_solved(229.99, True) and not is_solved(1000.0, False) and not is_solved(300.0, 0)


def test_environments_and_scores_are_typed_records(db: Path) -> None:
    with RunReader.open(db) as run:
        assert run.last_iteration() == 3 and run.config == CONFIG
        assert run.environments() == [
            Environment(0, EnvEncoding(), 100, None, 0, 3, None),
            Environment(1, ROUGH, 101, 0, 1, None, 1.5),
            Environment(2, STUMPS, 102, 1, 2, None, 2.5),
        ]
        assert [env.active for env in run.environments()] == [False, True, True]
        scores = run.scores()
        assert [(s.iteration, s.env_id, s.score, s.steps, s.solved) for s in scores] == [
            (0, 0, 240.0, 10, False),
            (1, 0, 230.0, 20, True),
            (2, 0, 229.99, 30, False),
            (2, 1, 300.0, 30, True),
            (3, 1, 310.0, 40, True),
            (3, 2, 5.0, 40, False),
        ]
        assert all(type(s.reached_end) is bool for s in scores)  # plain values, no SQLite integers
        assert all(type(c.kind) is CandidateKind for c in run.candidates())
        assert run.scores(env_id=0, first=1, last=1) == [Score(1, 0, 230.0, 20, True)]
        assert run.scores(first=3) == scores[-2:]
        assert run.latest_scores() == {0: scores[2], 1: scores[4], 2: scores[5]}
        assert run.latest_scores(2) == {2: scores[5]} and run.environment(1).encoding == ROUGH


def test_transfers_are_counted_once_per_target_per_round(db: Path) -> None:
    with RunReader.open(db) as run:
        counts = run.transfer_counts()
        totals = run.transfer_totals()
        candidates = run.candidates()
        accepted = run.candidates(accepted_only=True)
    assert counts == {
        1: TransferCounts(child_tests=1, children_given_an_agent=1),  # its parent's agent: not from elsewhere
        2: TransferCounts(2, 1, {"direct": 0, "proposal": 1}, {"direct": 2, "proposal": 2}, 1, 1, 1),
        3: TransferCounts(2, 1, {"direct": 1, "proposal": 0}, {"direct": 2, "proposal": 2}),
    }
    assert totals == TransferCounts(4, 2, {"direct": 1, "proposal": 1}, {"direct": 4, "proposal": 4}, 2, 2, 1)
    assert totals.candidates == 8 and len(candidates) == 12
    assert accepted == [
        TransferCandidate(1, 0, 0, DIRECT, 0.0, None, True, None, 0),
        TransferCandidate(2, 0, 0, DIRECT, 0.0, None, True, None, 0),
        TransferCandidate(2, 3, 1, PROPOSAL, 3.0, -1.0, True, 0, None),
        TransferCandidate(3, 0, 2, DIRECT, 0.0, -1.0, True, 1, None),
    ]


def test_status_and_metrics_count_as_the_reader_does(db: Path) -> None:
    report = status(db)
    assert report["transfers"] == {
        "replacement_attempts": 4,
        "successful_replacements": 2,
        "direct_transfers": 1,
        "proposal_transfers": 1,
        "candidates_evaluated": 8,
    }
    assert [(env["score"], env["solved"]) for env in report["environments"]] == [
        (229.99, False),
        (310.0, True),
        (5.0, False),
    ]
    assert report["children"] == {"admitted": 2, "failed_mc": 1, "over_cap": 1}
    with RunReader.open(db) as run:
        scores = score_rows(run, 0, 3)
        rows = metric_rows(run, 0, 3, scores)
    assert [row["solved"] for row in scores] == [0, 1, 0, 1, 1, 0]
    assert [
        (row["transfer_targets"], row["transfer_replacements"], row["child_transfer_tests"]) for row in rows
    ] == [
        (0, 0, 0),
        (0, 0, 1),
        (2, 1, 1),
        (2, 1, 0),
    ]


def test_children_fates_and_the_iteration_log(db: Path) -> None:
    with RunReader.open(db) as run:
        children = run.children()
        assert run.children(first=2) == children[-1:]
        assert run.fates() == {1: {"admitted": 1, "failed_mc": 1, "over_cap": 1}, 2: {"admitted": 1}}
        assert run.fate_totals() == {"admitted": 2, "failed_mc": 1, "over_cap": 1}
        assert run.iteration_log(1, 2) == [LoggedIteration(t, 1000.0 + t, 0.5, 4, 40, 2, 2) for t in (1, 2)]
        assert run.bans() == [Ban("w-9", "h", "lied", 5.0)] and run.rollout_fingerprint() == "f" * 32
    assert children[0] == ChildOutcome(1, 0, 0, ROUGH, 200, Fate.ADMITTED, 1.0, 0.5, None, 1)
    assert all(type(c.fate) is Fate for c in children)
    assert [(c.iteration, c.fate, c.env_id) for c in children] == [
        (1, "admitted", 1),
        (1, "failed_mc", None),
        (1, "over_cap", None),
        (2, "admitted", 2),
    ]


def test_agents_latest_and_snapshots(db: Path) -> None:
    with RunReader.open(db) as run:
        latest = run.agent(1)
        snapshot = run.agent(2, iteration=3)
        active = run.active_agents()
        at_zero = run.active_agents(iteration=0)
        with pytest.raises(NotInRun, match=r"no environment 7 \(environments: 0-2\)"):
            run.agent(7)
        with pytest.raises(
            NotInRun, match=r"env 0 has no snapshot at iteration 3 \(snapshot iterations of env 0: 0;"
        ):
            run.agent(0, iteration=3)
        with pytest.raises(NotInRun, match=r"no snapshot at iteration 1 \(snapshot iterations: 0, 3\)"):
            run.active_agents(iteration=1)
    # the latest parameters (after iteration 3) carry the latest score, of the agent at its start
    assert (latest.moment, latest.iteration, latest.score, latest.steps, latest.score_iteration) == (
        "end",
        3,
        310.0,
        40,
        3,
    )
    np.testing.assert_array_equal(latest.theta, np.full(4, 1.0))
    assert (latest.encoding, latest.seed, latest.max_steps) == (ROUGH, 101, 77)
    assert (snapshot.moment, snapshot.iteration, snapshot.score, snapshot.steps) == ("start", 3, 5.0, 40)
    assert [agent.env_id for agent in active] == [1, 2] and [agent.env_id for agent in at_zero] == [0]


def test_a_reader_sees_one_snapshot_while_the_writer_commits(tmp_path: Path) -> None:
    records = _records()
    store = RunStore.create(tmp_path / "run.sqlite", CONFIG)
    for record in records[:3]:
        store.commit_iteration(record)
    try:
        with RunReader.open(store.path) as run:
            assert run.last_iteration() == 2
            store.commit_iteration(records[3])  # the writer is never blocked by the reader
            assert run.last_iteration() == 2 and run.transfer_counts().keys() == {1, 2}
            assert [env.active for env in run.environments()] == [True, True, True]
        with RunReader.open(store.path) as run:
            assert run.last_iteration() == 3
        assert RunReader(store).last_iteration() == 3  # a coordinator reads its own store
    finally:
        store.close()


def test_a_coordinator_runs_a_run_exactly_while_it_holds_the_runs_lock(tmp_path: Path) -> None:
    """Not by the age of its last live update: a flooded coordinator that writes none for minutes
    runs, and one that stopped a moment ago (its update still fresh) does not."""
    path = tmp_path / "run.sqlite"
    writer = RunStore.create(path, CONFIG)  # holds the run's lock
    writer.set_live(3, "tcp/127.0.0.1:7447", "secret", {"hello_refused": 2})
    with writer.db.conn:
        writer.db.execute("UPDATE live SET updated_at = 0")  # written long ago
    reader = RunReader(RunStore.open(path, readonly=True))
    state = reader.coordinator_state()
    assert state.running is True and state.live is not None
    assert (state.live.workers, state.live.security, state.live.counters) == (
        3,
        "secret",
        {"hello_refused": 2},
    )
    writer.close()  # a stop without clear_live: the fresh-looking row stays
    assert reader.coordinator_state().running is False and reader.coordinator_state().live is None
    reader.store.close()
