"""Running job batches without a network: results, the params cache, failures, batch sizing."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.controller import initial_parameters
from protocol.encoding import FLAT, EnvEncoding
from protocol.messages import EnvSpec, Job, JobResult, ResultBatch, decode, encode, params_hash
from protocol.noise_table import NoiseTable
from worker.rollouts import jobs as jobs_module
from worker.rollouts.jobs import BatchSizer, ParamsCache, run_jobs
from worker.rollouts.perturbed import perturbed_rollouts
from worker.rollouts.rollout import rollout_batch, rollout_rows

TABLE_SIZE = 2**18
STEPS = 50
HILLY = EnvEncoding.from_dict({"roughness": 2.0, "stump_height": [0.2, 0.6]})
THETAS = [initial_parameters(seed) for seed in range(3)]
STORE = {params_hash(theta): theta for theta in THETAS}
HASHES = list(STORE)
FLAT_0 = EnvSpec(FLAT, 0)


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(seed=0, size=TABLE_SIZE, cache_dir=tmp_path_factory.mktemp("noise"))


class CountingFetch:
    """A stand-in for the network fetch that counts calls and knows only STORE's hashes."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def __call__(self, name: str) -> np.ndarray:
        self.calls.append(name)
        if name not in STORE:
            raise LookupError(f"unknown parameters {name}")
        return STORE[name]


def mirrored(job_id: int, params: str, offsets: list[int], env: EnvSpec = FLAT_0) -> Job:
    return Job(job_id, "mirrored", params, env, STEPS, 0.05, np.array(offsets, dtype="<i8"))


def evaluation(job_id: int, params: str, env: EnvSpec, max_steps: int = STEPS) -> Job:
    return Job(job_id, "eval", params, env, max_steps)


def test_mirrored_results_are_the_flattened_perturbed_rollouts(table: NoiseTable) -> None:
    env = EnvSpec(HILLY, 4)
    outcome = run_jobs([mirrored(7, HASHES[0], [0, 123, 4567], env)], table, ParamsCache(CountingFetch()))
    assert outcome.failures == ()
    (result,) = outcome.results
    direct = perturbed_rollouts(THETAS[0], 0.05, np.array([0, 123, 4567]), table, HILLY, 4, STEPS)
    assert result.job_id == 7 and len(result.rewards) == 6
    np.testing.assert_array_equal(result.rewards, direct.rewards.reshape(-1))  # 2i plus, 2i+1 minus
    np.testing.assert_array_equal(result.steps, direct.steps.reshape(-1))
    np.testing.assert_array_equal(result.reached_end, direct.reached_end.reshape(-1))
    assert result.elapsed > 0 and len(set(result.rewards)) == 6  # the perturbations matter


def test_eval_jobs_run_in_lockstep_and_equal_direct_rollouts(
    table: NoiseTable, monkeypatch: pytest.MonkeyPatch
) -> None:
    envs = [EnvSpec(FLAT, 0), EnvSpec(HILLY, 1), EnvSpec(HILLY, 2)]
    batch = [evaluation(10 + k, HASHES[k], envs[k]) for k in range(3)]
    batch.append(evaluation(20, HASHES[0], envs[1], max_steps=30))
    calls: list[int] = []

    def counting_rollout_rows(params: np.ndarray, env_ids: list, max_steps: int) -> list:
        calls.append(len(params))
        return rollout_rows(params, env_ids, max_steps)

    monkeypatch.setattr(jobs_module, "rollout_rows", counting_rollout_rows)
    outcome = run_jobs(batch, table, ParamsCache(CountingFetch()))
    assert outcome.failures == () and sorted(calls) == [1, 3]  # one lockstep call per step limit
    assert [r.job_id for r in outcome.results] == [10, 11, 12, 20]
    for job, result in zip(batch, outcome.results):
        (direct,) = rollout_batch(STORE[job.params], [(job.env.encoding, job.env.seed)], job.max_steps)
        assert (result.rewards[0], result.steps[0], bool(result.reached_end[0])) == (
            direct.reward,
            direct.steps,
            direct.reached_end,
        )


def test_params_are_fetched_once_per_hash_and_the_cache_stays_bounded() -> None:
    fetch = CountingFetch()
    cache = ParamsCache(fetch, capacity=2)
    for name in [HASHES[0], HASHES[0], HASHES[1], HASHES[0]]:
        np.testing.assert_array_equal(cache.get(name), STORE[name])
    assert fetch.calls == [HASHES[0], HASHES[1]]
    cache.get(HASHES[2])  # evicts the least recently used: HASHES[1]
    assert len(cache) == 2
    cache.get(HASHES[0])
    cache.get(HASHES[1])
    assert fetch.calls == [HASHES[0], HASHES[1], HASHES[2], HASHES[1]]


def test_a_failing_job_is_skipped_and_the_others_return(table: NoiseTable) -> None:
    fetch = CountingFetch()
    unknown = "0" * 32
    batch = [
        mirrored(1, HASHES[0], [0]),
        mirrored(2, HASHES[0], [TABLE_SIZE]),  # offset past the table's end
        evaluation(3, unknown, EnvSpec(FLAT, 0)),
        evaluation(4, unknown, EnvSpec(FLAT, 1)),
        evaluation(5, HASHES[1], EnvSpec(FLAT, 0)),
    ]
    outcome = run_jobs(batch, table, ParamsCache(fetch))
    assert [r.job_id for r in outcome.results] == [1, 5]
    failures = {f.job_id: f.reason for f in outcome.failures}
    assert sorted(failures) == [2, 3, 4]
    assert "outside" in failures[2] and "unknown parameters" in failures[3]
    assert fetch.calls.count(unknown) == 1  # an unavailable hash is tried once per batch


def test_an_eval_group_that_raises_fails_only_its_bad_job(
    table: NoiseTable, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fragile(params: np.ndarray, env_ids: list, max_steps: int) -> list:
        if any(seed == 13 for _, seed in env_ids):
            raise RuntimeError("course 13 cannot be built")
        results = rollout_rows(params, env_ids, max_steps)
        return [
            r if seed != 14 else type(r)(float("nan"), r.steps, r.reached_end)
            for r, (_, seed) in zip(results, env_ids)
        ]

    monkeypatch.setattr(jobs_module, "rollout_rows", fragile)
    seeds = {1: 12, 2: 13, 3: 14}
    batch = [evaluation(job_id, HASHES[0], EnvSpec(FLAT, seed)) for job_id, seed in seeds.items()]
    outcome = run_jobs(batch, table, ParamsCache(CountingFetch()))
    assert [r.job_id for r in outcome.results] == [1]
    reasons = {f.job_id: f.reason for f in outcome.failures}
    assert "cannot be built" in reasons[2] and "non-finite" in reasons[3]


def test_results_survive_the_wire(table: NoiseTable) -> None:
    batch = [mirrored(1, HASHES[0], [5, 6]), evaluation(2, HASHES[1], EnvSpec(HILLY, 3))]
    outcome = run_jobs(batch, table, ParamsCache(CountingFetch()))
    decoded = decode(encode(ResultBatch(outcome.results)), ResultBatch)
    assert isinstance(decoded, ResultBatch) and len(decoded.results) == 2
    for sent, received in zip(outcome.results, decoded.results):
        assert isinstance(received, JobResult) and received.job_id == sent.job_id
        np.testing.assert_array_equal(received.rewards, sent.rewards)
        np.testing.assert_array_equal(received.steps, sent.steps)
        np.testing.assert_array_equal(received.reached_end, sent.reached_end)
        assert received.elapsed == sent.elapsed


def test_batch_sizer_aims_at_five_seconds_per_batch() -> None:
    sizer = BatchSizer()
    assert sizer.want() == 1
    sizer.record([0.5])
    assert sizer.want() == 10
    sizer.record([0.01] * 50)
    assert sizer.want() == 64  # capped
    slow = BatchSizer()
    slow.record([30.0])
    assert slow.want() == 1


def test_mirrored_and_eval_jobs_share_one_lockstep_run(
    table: NoiseTable, monkeypatch: pytest.MonkeyPatch
) -> None:
    batch = [
        mirrored(1, HASHES[0], [3, 9]),
        evaluation(2, HASHES[1], EnvSpec(HILLY, 3)),
        mirrored(3, HASHES[2], [4]),
    ]
    alone = [run_jobs([job], table, ParamsCache(CountingFetch())).results[0] for job in batch]
    calls: list[int] = []

    def counting_rollout_rows(params: np.ndarray, env_ids: list, max_steps: int) -> list:
        calls.append(len(params))
        return rollout_rows(params, env_ids, max_steps)

    monkeypatch.setattr(jobs_module, "rollout_rows", counting_rollout_rows)
    together = run_jobs(batch, table, ParamsCache(CountingFetch())).results
    assert calls == [4 + 1 + 2]
    for a, b in zip(alone, together):
        assert a.job_id == b.job_id
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.steps, b.steps)
