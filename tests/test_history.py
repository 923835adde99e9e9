"""Going back to before a banned worker's first result: contributors, checkpoints, the restore.

A made-up run of a few iterations (every active agent moves each iteration, a child is
admitted at iteration 3, the oldest pair archived at 4) is committed twice: honestly, and
with a worker "liar" contributing, and shifting every agent, from iteration 2 on. Undoing
the liar and committing the honest iterations again must give the honest run's database.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from coordinator.algorithm.poet import initial_state
from coordinator.algorithm.state import IterationRecord, RunState, Score
from coordinator.config import PoetConfig
from coordinator.storage import RunStore
from coordinator.storage import history as history_module
from protocol.encoding import EnvEncoding

CONFIG = PoetConfig.of(population=8, noise_size=2**18)
ITERATIONS = 6


def _records(liar_from: int | None = None):
    """The iterations' records, each with its contributors."""
    state = initial_state(CONFIG)
    for t in range(ITERATIONS):
        lying = liar_from is not None and t >= liar_from
        changed = []
        if t == 4:  # the oldest pair archived (MUTATE_ENVS comes before the ES steps)
            state.pairs[0].archived_iteration = t
            changed.append(state.pairs[0])
        for pair in state.active:
            pair.theta = pair.theta + 1.0 + (0.5 if lying else 0.0)
        changed += state.active
        if t == 3:
            child = replace(
                state.pairs[0],
                env_id=state.next_env_id,
                parent_id=0,
                created_iteration=t,
                encoding=EnvEncoding.from_dict({"roughness": 1.5}),
                novelty=2.0,
            )
            state.pairs.append(child)
            state.next_env_id += 1
            changed.append(child)
        scores = [Score(t, p.env_id, float(p.theta[0]), 5, False) for p in state.active]
        record = IterationRecord(
            t,
            RunState(t + 1, state.rng_state, state.next_env_id, []),
            changed_pairs=[replace(p, theta=p.theta.copy()) for p in changed],
            scores=scores,
            snapshots=[replace(p, theta=p.theta.copy()) for p in state.active] if t % 2 == 0 else [],
        )
        yield record, frozenset({"h", "liar"} if lying else {"h"})


def _commit(store: RunStore, records) -> None:
    for record, contributors in records:
        store.commit_iteration(record, contributors)


@pytest.fixture
def honest(tmp_path: Path) -> RunStore:
    store = RunStore.create(tmp_path / "honest.sqlite", CONFIG)
    _commit(store, _records())
    yield store
    store.close()


def test_undoing_a_liar_and_recomputing_gives_the_honest_database(tmp_path: Path, honest: RunStore) -> None:
    store = RunStore.create(tmp_path / "lied.sqlite", CONFIG)
    _commit(store, _records(liar_from=2))
    assert store.state_digest() != honest.state_digest()
    checkpoints = [row[0] for row in store.db.execute("SELECT iteration FROM checkpoints ORDER BY 1")]
    assert checkpoints == [-1, 1]  # before "h"'s first iteration (0) and before the liar's (2)
    assert store.rewind_before(frozenset({"liar"})) == 1
    assert store.last_iteration() == 1
    loaded = store.load_state()
    assert [p.env_id for p in loaded.active] == [0] and loaded.next_env_id == 1  # child gone, 0 active
    _commit(store, [(record, workers) for record, workers in _records() if record.iteration >= 2])
    assert store.state_digest() == honest.state_digest()
    store.close()


def test_a_worker_of_the_first_iteration_takes_the_run_back_to_its_start(tmp_path: Path) -> None:
    store = RunStore.create(tmp_path / "run.sqlite", CONFIG)
    _commit(store, _records(liar_from=0))
    assert store.rewind_before(frozenset({"liar"})) == -1
    assert store.load_state() is None and store.last_iteration() is None  # the initial state again
    for table in ("scores", "environments", "pairs", "snapshots", "contributors"):
        assert store.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0] == 0, table
    store.close()


def test_nothing_changes_for_a_worker_that_contributed_nothing(tmp_path: Path, honest: RunStore) -> None:
    digest = honest.state_digest()
    assert honest.rewind_before(frozenset({"stranger"})) is None
    assert honest.state_digest() == digest


def test_a_damaged_checkpoint_is_named_not_restored(tmp_path: Path) -> None:
    store = RunStore.create(tmp_path / "run.sqlite", CONFIG)
    _commit(store, _records(liar_from=2))
    with store.db.conn:
        store.db.execute("UPDATE checkpoints SET rows_crc = rows_crc + 1 WHERE iteration = 1")
    with pytest.raises(Exception, match="the checkpoint of iteration 1 fails its checksum"):
        store.rewind_before(frozenset({"liar"}))
    assert store.last_iteration() == ITERATIONS - 1  # left as it was
    store.close()


def test_beyond_the_limit_the_closest_checkpoints_go_and_the_oldest_stays(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(history_module, "MAX_CHECKPOINTS", 3)
    store = RunStore.create(tmp_path / "run.sqlite", CONFIG)
    records = list(_records())
    for record, _ in records:  # a new worker in each iteration: a checkpoint before each
        store.commit_iteration(record, frozenset({f"w{record.iteration}"}))
    kept = [row[0] for row in store.db.execute("SELECT iteration FROM checkpoints ORDER BY 1")]
    assert len(kept) == 3 and kept[0] == -1 and kept[-1] == ITERATIONS - 2
    # w3's own checkpoint (2) may be gone: the rewind starts at the latest one before it instead
    assert store.rewind_before(frozenset({"w3"})) == max(i for i in kept if i < 3)
    store.close()
