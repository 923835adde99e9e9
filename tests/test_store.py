"""The SQLite run store: round trips, atomic iterations, refusals, the state digest."""

from __future__ import annotations

import sqlite3
import struct
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from coordinator.algorithm.es import ESConfig, fresh_state
from coordinator.algorithm.poet import initial_state
from coordinator.algorithm.state import CandidateKind, IterationLog, IterationRecord, Score, TransferCandidate
from coordinator.config import PoetConfig
from coordinator.storage import RunStore, StoreError
from protocol.encoding import EnvEncoding

CONFIG = PoetConfig.of(population=8, noise_size=2**18)


def _record(store_state, iteration: int, score: float = 1.0) -> IterationRecord:
    return IterationRecord(
        iteration,
        store_state,
        changed_pairs=list(store_state.pairs),
        scores=[Score(iteration, 0, score, 10, False)],
        snapshots=list(store_state.pairs),
        log=IterationLog(1.0 + iteration, 0.5, 3, 30, 1),
    )


@pytest.fixture
def store(tmp_path: Path) -> RunStore:
    store = RunStore.create(tmp_path / "run.sqlite", CONFIG)
    yield store
    store.close()


def test_state_round_trips(store: RunStore) -> None:
    state = initial_state(CONFIG)
    state.pairs[0].encoding = EnvEncoding.from_dict({"stump_height": [0.2, 0.6], "roughness": 0.123456789})
    state.iteration = 1
    store.commit_iteration(_record(state, 0))
    loaded = store.load_state()
    assert loaded.iteration == 1 and loaded.next_env_id == state.next_env_id
    assert loaded.rng_state == state.rng_state
    (pair,) = loaded.pairs
    original = state.pairs[0]
    np.testing.assert_array_equal(pair.theta, original.theta)
    assert pair.encoding == original.encoding and pair.seed == original.seed
    assert pair.optimizer.to_bytes() == original.optimizer.to_bytes()
    assert store.config == CONFIG and store.last_iteration() == 0


def test_an_iteration_is_all_or_nothing(store: RunStore) -> None:
    state = initial_state(CONFIG)
    store.commit_iteration(_record(state, 0))
    digest = store.state_digest()
    broken = _record(state, 1, score=2.0)
    twice = TransferCandidate(1, 0, 0, CandidateKind.DIRECT, 1.0, 0.0, False, target_id=0)
    broken.transfers = [twice, twice]  # one attempt number twice: fails after the other writes
    with pytest.raises(StoreError, match="cannot write iteration 1"):
        store.commit_iteration(broken)
    assert store.last_iteration() == 0
    assert store.state_digest() == digest
    assert [r["iteration"] for r in store.db.query("SELECT iteration FROM scores")] == [0]


def test_digest_covers_poet_state_but_not_wall_clock(tmp_path: Path) -> None:
    digests = []
    for name, score, finished in [("a", 1.0, 5.0), ("b", 1.0, 99.0), ("c", 1.5, 5.0)]:
        store = RunStore.create(tmp_path / f"{name}.sqlite", CONFIG)
        record = _record(initial_state(CONFIG), 0, score)
        record.log = replace(record.log, finished_at=finished)
        store.commit_iteration(record)
        store.set_live(3, "tcp/127.0.0.1:1", "authenticated", {"results_dropped_unknown": 2})
        if name == "b":  # a ban is service data: a run that caught a liar has an honest run's digest
            store.record_bans([{"worker_id": "w-1", "host": "h", "reason": "lied", "at": 1.0}])
            assert [ban["worker_id"] for ban in store.bans()] == ["w-1"]
        digests.append(store.state_digest())
        store.close()
    assert digests[0] == digests[1] != digests[2]


def test_readonly_open_sees_committed_iterations(store: RunStore) -> None:
    state = initial_state(CONFIG)
    store.commit_iteration(_record(state, 0))
    reader = RunStore.open(store.path, readonly=True)
    try:
        assert reader.last_iteration() == 0
        store.commit_iteration(_record(state, 1))
        assert reader.last_iteration() == 1
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            reader.db.execute("DELETE FROM scores")
    finally:
        reader.close()


def test_refusals_leave_files_untouched(tmp_path: Path) -> None:
    text = tmp_path / "notes.txt"
    text.write_bytes(b"hello, not a database" * 50)
    other = tmp_path / "other.sqlite"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE things (x)")
    conn.commit()
    conn.close()
    before = {path: path.read_bytes() for path in (text, other)}
    with pytest.raises(StoreError, match="not a POET run database"):
        RunStore.open(text)
    with pytest.raises(StoreError, match="not a POET run database"):
        RunStore.open(other)
    with pytest.raises(StoreError, match="no such database"):
        RunStore.open(tmp_path / "missing.sqlite")
    assert {path: path.read_bytes() for path in before} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "other.sqlite"]


def test_other_schema_version_is_refused(store: RunStore) -> None:
    with store.db.atomic():
        store.db["meta"].upsert({"key": "schema_version", "value": "99"}, pk="key")
    with pytest.raises(StoreError, match="schema version 99"):
        RunStore.open(store.path)


def test_create_refuses_an_existing_file(store: RunStore) -> None:
    with pytest.raises(StoreError, match="already exists"):
        RunStore.create(store.path, CONFIG)


def test_fresh_state_bytes_follow_the_documented_layout() -> None:
    """ "PES", format 1, 4 pad bytes, 2804 parameters, step 0, lr 0.01 and sigma 0.1 (little-endian),
    zero Adam moments, then the CRC32 of all of it: the bytes every stored run holds."""
    header = b"PES\x01" + bytes(4) + struct.pack("<I", 2804) + bytes(8) + struct.pack("<dd", 0.01, 0.1)
    body = header + bytes(2 * 2804 * 8)
    expected = body + struct.pack("<I", zlib.crc32(body))
    assert fresh_state(ESConfig(population=8)).to_bytes() == expected


def test_a_second_writer_is_refused_while_readers_are_welcome(store: RunStore) -> None:
    with pytest.raises(StoreError, match="another coordinator"):
        RunStore.open(store.path)
    reader = RunStore.open(store.path, readonly=True)
    reader.close()
    store.close()
    RunStore.open(store.path).close()  # the lock went with the first writer
