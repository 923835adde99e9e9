"""The coordinator's ES update: ranks, gradient, Adam, schedules, state bytes, errors."""

from __future__ import annotations

import dataclasses
import itertools
import math
import random
import struct
import zlib
from collections.abc import Callable

import numpy as np
import pytest

from coordinator.algorithm.es import (
    ESConfig,
    OptimizerState,
    OptimizerStateError,
    ReturnsError,
    centered_ranks,
    es_gradient,
    es_update,
    fresh_state,
    propose,
    propose_plain,
)
from coordinator.service.scheduler import Scheduler
from protocol.controller import PARAMETER_COUNT, ParameterError, initial_parameters
from protocol.encoding import EnvEncoding
from protocol.messages import EnvSpec, Job, JobResult
from protocol.noise_table import NoiseTable, OffsetError, draw_offsets
from protocol.stable_random import StableRandom

CONFIG = ESConfig()
TARGET = 0.5 + 0.1 * StableRandom(99).standard_normal(PARAMETER_COUNT)
Objective = Callable[[np.ndarray], np.ndarray]


def sphere(theta: np.ndarray) -> np.ndarray:
    """Shifted sphere: maximal (0) at TARGET; its gradient is -2 (theta - TARGET)."""
    return -((theta - TARGET) ** 2).sum(axis=-1)


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(7, 2**18, tmp_path_factory.mktemp("noise"))


def mirrored_returns(
    theta: np.ndarray, offsets: np.ndarray, sigma: float, table: NoiseTable, objective: Objective = sphere
) -> np.ndarray:
    """What workers report: the objective at theta + sigma*eps_i and theta - sigma*eps_i."""
    eps = table.perturbations(offsets).astype(np.float64)
    return np.stack([objective(theta + sigma * eps), objective(theta - sigma * eps)], axis=1)


def run(
    table: NoiseTable,
    steps: int,
    offset_seed: int = 5,
    config: ESConfig = CONFIG,
    noise: float = 0.0,
) -> list[tuple[np.ndarray, OptimizerState]]:
    """ES on the sphere (plus Gaussian noise on every return); the (theta, state) after each step."""
    offsets_rng, noise_rng = StableRandom(offset_seed), np.random.default_rng(offset_seed)
    theta, state = initial_parameters(1), fresh_state(config)
    history = [(theta, state)]
    for _ in range(steps):
        offsets = draw_offsets(offsets_rng, config.pairs, table.size)
        returns = mirrored_returns(theta, offsets, state.sigma, table)
        returns = returns + noise * noise_rng.standard_normal(returns.shape)
        theta, state = es_update(theta, state, offsets, returns, table, config)
        history.append((theta, state))
    return history


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


# --- centered ranks ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("returns", "ranks"),
    [
        ([[1.0, 2.0], [3.0, 4.0]], [[0, 1], [2, 3]]),
        ([[5.0, -1.0], [2.0, 9.0]], [[2, 0], [1, 3]]),
        ([[1.0, 1.0], [0.0, 2.0]], [[1.5, 1.5], [0, 3]]),
        ([[3.0, 3.0], [3.0, 3.0]], [[1.5, 1.5], [1.5, 1.5]]),
        ([[2.0, 7.0], [2.0, 2.0], [-1.0, 7.0]], [[2, 4.5], [2, 2], [0, 4.5]]),
        ([[0.0, -0.0], [-5.0, 5.0]], [[1.5, 1.5], [0, 3]]),
        ([[10, 20], [20, 10]], [[0.5, 2.5], [2.5, 0.5]]),
        ([[4.0, -4.0]], [[1, 0]]),  # one pair: the fewest values there are ranks of
    ],
)
def test_centered_ranks_are_exact_ties_included(returns: list, ranks: list) -> None:
    count = np.asarray(returns).size
    expected = np.asarray(ranks, dtype=np.float64) / (count - 1) - 0.5
    assert centered_ranks(np.asarray(returns)).tolist() == expected.tolist()


def test_centered_ranks_refuse_fewer_than_two_values() -> None:
    with pytest.raises(ReturnsError, match="need at least 2 values to rank, got 1"):
        centered_ranks(np.array([3.0]))


def test_centered_ranks_do_not_depend_on_positions_of_ties() -> None:
    values = np.random.default_rng(0).integers(0, 6, size=(50, 2)).astype(np.float64)
    ranks = centered_ranks(values)
    permutation = np.random.default_rng(1).permutation(100)
    shuffled = centered_ranks(values.reshape(-1)[permutation].reshape(50, 2))
    assert np.array_equal(shuffled.reshape(-1), ranks.reshape(-1)[permutation])
    assert abs(ranks.sum()) < 1e-12
    assert ranks.min() >= -0.5 and ranks.max() <= 0.5


def test_a_tied_pair_gets_zero_weight(table: NoiseTable) -> None:
    offsets = np.array([10, 20])
    gradient = es_gradient(offsets, np.array([[4.0, 4.0], [1.0, 9.0]]), 0.1, table)
    # Ranks: 1 -> 0, the two 4s -> 1.5 each, 9 -> 3; centered: 0, 0, -0.5, 0.5.
    expected = -1.0 * table.perturbation(20).astype(np.float64) / (2 * 0.1)
    assert np.array_equal(gradient, expected)


# --- gradient -----------------------------------------------------------------------------


def test_gradient_follows_the_formula_in_offset_order(table: NoiseTable) -> None:
    offsets = np.array([100, 5, 60000])
    returns = np.array([[3.0, 1.0], [0.5, 2.0], [7.0, -4.0]])
    ranks = (np.array([[4, 2], [1, 3], [5, 0]]) / 5.0) - 0.5
    total = np.zeros(PARAMETER_COUNT)
    for offset, (plus, minus) in zip(offsets, ranks, strict=True):
        total = total + (plus - minus) * table.perturbation(int(offset)).astype(np.float64)
    gradient = es_gradient(offsets, returns, 0.05, table)
    assert np.array_equal(gradient, total / (3 * 0.05))


def test_gradient_points_along_the_true_gradient(table: NoiseTable) -> None:
    theta = initial_parameters(1)
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    estimate = es_gradient(offsets, mirrored_returns(theta, offsets, 0.1, table), 0.1, table)
    # A random direction in 2,804 dimensions has cosine ~ N(0, 0.019^2) with any fixed one.
    assert cosine(estimate, -2.0 * (theta - TARGET)) > 0.2


def test_noisy_gradient_still_points_along_the_true_gradient(table: NoiseTable) -> None:
    theta, rng = initial_parameters(1), np.random.default_rng(4)
    offsets_rng = StableRandom(3)
    cosines = []
    for _ in range(5):
        offsets = draw_offsets(offsets_rng, CONFIG.pairs, table.size)
        returns = mirrored_returns(theta, offsets, 0.1, table) + 10.0 * rng.standard_normal((CONFIG.pairs, 2))
        cosines.append(cosine(es_gradient(offsets, returns, 0.1, table), -2.0 * (theta - TARGET)))
    assert min(cosines) > 0.1


# --- optimization ---------------------------------------------------------------------------


@pytest.mark.parametrize(("noise", "gain"), [(0.0, 0.2), (10.0, 0.1)])
def test_es_improves_steadily_on_the_sphere(table: NoiseTable, noise: float, gain: float) -> None:
    values = [float(sphere(theta)) for theta, _ in run(table, 40, noise=noise)]
    blocks = values[::10]
    assert all(later > earlier for earlier, later in itertools.pairwise(blocks)), blocks
    assert values[-1] - values[0] > gain * abs(values[0])


def _first_adam_step(descent: np.ndarray) -> np.ndarray:
    """Adam's first step from zero moments, in closed form: about -lr * sign(descent)."""
    return -0.01 * descent / (np.abs(descent) + 1e-8 / math.sqrt(0.001))


def test_first_adam_step_moves_every_weight_by_the_learning_rate(table: NoiseTable) -> None:
    theta, state = initial_parameters(1), fresh_state(CONFIG)
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    returns = mirrored_returns(theta, offsets, state.sigma, table)
    gradient = es_gradient(offsets, returns, state.sigma, table)
    new_theta, _ = es_update(theta, state, offsets, returns, table, CONFIG)
    descent = -gradient + 0.01 * theta
    assert np.allclose(new_theta - theta, _first_adam_step(descent), rtol=1e-12, atol=0)
    large = np.abs(descent) > 1e-3
    assert large.mean() > 0.9
    assert np.allclose((new_theta - theta)[large], -0.01 * np.sign(descent[large]), rtol=1e-3)


def test_equal_returns_leave_only_weight_decay(table: NoiseTable) -> None:
    theta, state = initial_parameters(1), fresh_state(CONFIG)
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    new_theta, _ = es_update(theta, state, offsets, np.ones((CONFIG.pairs, 2)), table, CONFIG)
    assert np.allclose(new_theta - theta, _first_adam_step(0.01 * theta), rtol=1e-12, atol=0)
    assert (np.abs(new_theta) < np.abs(theta)).mean() > 0.9


def test_two_steps_match_textbook_adam(table: NoiseTable) -> None:
    theta, state = initial_parameters(1), fresh_state(CONFIG)
    m, v, expected = np.zeros(PARAMETER_COUNT), np.zeros(PARAMETER_COUNT), theta
    rng = StableRandom(6)
    for t in (1, 2):
        offsets = draw_offsets(rng, CONFIG.pairs, table.size)
        returns = mirrored_returns(theta, offsets, state.sigma, table)
        g = -es_gradient(offsets, returns, state.sigma, table) + 0.01 * theta
        m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
        m_hat, v_hat = m / (1 - 0.9**t), v / (1 - 0.999**t)
        expected = theta - state.learning_rate * m_hat / (np.sqrt(v_hat) + 1e-8 / math.sqrt(1 - 0.999**t))
        theta, state = es_update(theta, state, offsets, returns, table, CONFIG)
        assert np.allclose(theta, expected, rtol=1e-12, atol=1e-15)
        assert np.allclose(state.m, m, rtol=1e-12) and np.allclose(state.v, v, rtol=1e-12)


# --- determinism --------------------------------------------------------------------------


def test_same_seeds_give_a_bit_identical_sequence(table: NoiseTable) -> None:
    first, second = run(table, 6), run(table, 6)
    for (theta_a, state_a), (theta_b, state_b) in zip(first, second, strict=True):
        assert theta_a.tobytes() == theta_b.tobytes()
        assert state_a.to_bytes() == state_b.to_bytes()
    other = run(table, 6, offset_seed=6)
    assert first[-1][0].tobytes() != other[-1][0].tobytes()


def test_arrival_order_changes_nothing(table: NoiseTable) -> None:
    """Results arrive in any order; the scheduler hands them back in job order."""
    theta, state = initial_parameters(1), fresh_state(CONFIG)
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    returns = mirrored_returns(theta, offsets, state.sigma, table)
    in_order = es_update(theta, state, offsets, returns, table, CONFIG)
    env = EnvSpec(EnvEncoding(), 0)
    for seed in range(3):
        scheduler = Scheduler(lease_s=10)
        jobs = [
            Job(-1, "mirrored", "h", env, 10, state.sigma, offsets[i : i + 1]) for i in range(CONFIG.pairs)
        ]
        ticket = scheduler.submit(jobs)
        scheduler.take("w", len(jobs), now=0)
        arrival = list(range(CONFIG.pairs))
        random.Random(seed).shuffle(arrival)
        for index in arrival:
            result = JobResult(index, returns[index], np.ones(2, np.int32), np.zeros(2, bool), 0.0)
            assert scheduler.complete(result, "w") == "accepted"
        collected = np.stack([result.rewards for result in ticket.ordered_results()])
        shuffled = es_update(theta, state, offsets, collected, table, CONFIG)
        assert shuffled.theta.tobytes() == in_order.theta.tobytes()
        assert shuffled.state.to_bytes() == in_order.state.to_bytes()


# --- schedules and resets --------------------------------------------------------------------


def test_learning_rate_and_sigma_follow_the_schedule(table: NoiseTable) -> None:
    history = run(table, 3)
    learning_rate, sigma = 0.01, 0.1
    for step, (_, state) in enumerate(history):
        assert (state.step, state.learning_rate, state.sigma) == (step, learning_rate, sigma)
        learning_rate, sigma = learning_rate * 0.9999, sigma * 0.999


def test_schedules_stop_at_their_floors(table: NoiseTable) -> None:
    theta = initial_parameters(1)
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    state = dataclasses.replace(fresh_state(CONFIG), learning_rate=0.00100005, sigma=0.01000005)
    returns = mirrored_returns(theta, offsets, state.sigma, table)
    _, after = es_update(theta, state, offsets, returns, table, CONFIG)
    assert (after.learning_rate, after.sigma) == (0.001, 0.01)
    _, again = es_update(theta, after, offsets, returns, table, CONFIG)
    assert (again.learning_rate, again.sigma) == (0.001, 0.01)


def test_custom_decays_reach_custom_floors(table: NoiseTable) -> None:
    config = ESConfig(population=8, learning_rate_decay=0.5, learning_rate_floor=0.002, sigma_decay=0.5)
    learning_rates = [state.learning_rate for _, state in run(table, 4, config=config)]
    sigmas = [state.sigma for _, state in run(table, 4, config=config)]
    assert learning_rates == [0.01, 0.005, 0.0025, 0.002, 0.002]
    assert sigmas == [0.1, 0.05, 0.025, 0.0125, 0.01]


def test_fresh_state_resets_everything(table: NoiseTable) -> None:
    theta, trained = run(table, 5)[-1]
    assert trained.step == 5 and np.any(trained.m != 0)
    reset = fresh_state(CONFIG)
    assert (reset.step, reset.learning_rate, reset.sigma) == (0, 0.01, 0.1)
    assert not reset.m.any() and not reset.v.any()
    custom = fresh_state(ESConfig(learning_rate=0.03, sigma=0.2))
    assert (custom.learning_rate, custom.sigma) == (0.03, 0.2)
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    returns = mirrored_returns(theta, offsets, 0.1, table)
    from_reset = es_update(theta, reset, offsets, returns, table, CONFIG).theta
    from_trained = es_update(theta, trained, offsets, returns, table, CONFIG).theta
    assert not np.array_equal(from_reset, from_trained)


def test_proposal_matches_the_update_and_changes_no_state(table: NoiseTable) -> None:
    _, target_state = run(table, 3)[-1]
    source_theta = initial_parameters(42)
    stored = target_state.to_bytes()
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    returns = mirrored_returns(source_theta, offsets, target_state.sigma, table)
    proposal = propose(source_theta, target_state, offsets, returns, table, CONFIG)
    assert target_state.to_bytes() == stored
    updated = es_update(source_theta, target_state, offsets, returns, table, CONFIG).theta
    assert proposal.tobytes() == updated.tobytes()
    with pytest.raises(ValueError):
        target_state.m[0] = 1.0
    fresh_proposal = propose(source_theta, fresh_state(CONFIG), offsets, returns, table, CONFIG)
    assert np.isfinite(fresh_proposal).all() and not np.array_equal(fresh_proposal, source_theta)


def test_plain_proposal_is_a_gradient_step_with_l2(table: NoiseTable) -> None:
    """A child's transfer test: ``theta + lr * (gradient - l2 * theta)``, for a known gradient.

    One mirrored pair whose plus side wins has ranks (0.5, -0.5), so the gradient is exactly
    ``eps / sigma``.  Adam from a fresh state would move every weight by about lr instead."""
    config = ESConfig(population=2)
    state = dataclasses.replace(fresh_state(config), learning_rate=0.02, sigma=0.05)
    theta, offsets = initial_parameters(3), np.array([1234])
    gradient = table.perturbation(1234).astype(np.float64) / 0.05
    proposal = propose_plain(theta, state, offsets, np.array([[2.0, 1.0]]), table, config)
    np.testing.assert_allclose(proposal, theta + 0.02 * (gradient - 0.01 * theta), rtol=0, atol=1e-15)
    adam = propose(theta, state, offsets, np.array([[2.0, 1.0]]), table, config)
    assert np.abs(adam - theta).min() > 0.019 and not np.allclose(proposal, adam)


def test_inputs_are_not_modified(table: NoiseTable) -> None:
    theta = initial_parameters(1)
    offsets = draw_offsets(StableRandom(2), CONFIG.pairs, table.size)
    returns = mirrored_returns(theta, offsets, 0.1, table)
    copies = theta.copy(), offsets.copy(), returns.copy()
    es_update(theta, fresh_state(CONFIG), offsets, returns, table, CONFIG)
    assert all(np.array_equal(a, b) for a, b in zip((theta, offsets, returns), copies, strict=True))


# --- state bytes ------------------------------------------------------------------------------


def test_state_round_trips_through_bytes_exactly(table: NoiseTable) -> None:
    _, state = run(table, 3)[-1]
    tricky_m = state.m.copy()
    tricky_m[:3] = [-0.0, 5e-324, np.nextafter(1.0, 2.0)]
    for original in (state, dataclasses.replace(state, m=tricky_m, step=2**64 - 1)):
        data = original.to_bytes()
        decoded = OptimizerState.from_bytes(data)
        assert decoded.m.view(np.uint64).tolist() == original.m.view(np.uint64).tolist()
        assert decoded.v.view(np.uint64).tolist() == original.v.view(np.uint64).tolist()
        assert (decoded.step, decoded.learning_rate, decoded.sigma) == (
            original.step,
            original.learning_rate,
            original.sigma,
        )
        assert decoded.to_bytes() == data
        assert OptimizerState.from_bytes(bytearray(data)).to_bytes() == data


def test_a_state_cannot_be_changed_in_place() -> None:
    state = fresh_state(CONFIG)
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.sigma = 0.2  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        state.m[0] = 1.0


def _valid_bytes() -> bytes:
    return fresh_state(CONFIG).to_bytes()


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def _nan_in_m() -> bytes:
    body = bytearray(_valid_bytes()[:-4])
    body[36:44] = struct.pack("<d", math.nan)
    return _with_crc(bytes(body))


def _negative_sigma() -> bytes:
    body = bytearray(_valid_bytes()[:-4])
    body[28:36] = struct.pack("<d", -0.1)
    return _with_crc(bytes(body))


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: b"", "shorter than the 36-byte header"),
        (lambda: _valid_bytes()[:20], "shorter than the 36-byte header"),
        (lambda: _valid_bytes()[:35], "35 bytes is shorter than the 36-byte header"),
        (lambda: _valid_bytes()[:36], "expected 44904 bytes, got 36"),
        (lambda: b"XYZ" + _valid_bytes()[3:], "bad magic"),
        (lambda: _valid_bytes()[:3] + b"\x02" + _valid_bytes()[4:], "format version 2 is not supported"),
        (lambda: _valid_bytes()[:8] + struct.pack("<I", 10) + _valid_bytes()[12:], "has 10 parameters"),
        (lambda: _valid_bytes()[:-1], "expected 44904 bytes, got 44903"),
        (lambda: _valid_bytes() + b"\0", "expected 44904 bytes, got 44905"),
        (lambda: _valid_bytes()[:100] + b"\x01" + _valid_bytes()[101:], "CRC32 mismatch"),
        (_nan_in_m, "Adam m has a non-finite value"),
        (_negative_sigma, "sigma must be finite and > 0"),
        (lambda: "not bytes", "expected bytes, got str"),
    ],
)
def test_malformed_state_bytes_give_a_clear_error(make: Callable[[], bytes], message: str) -> None:
    with pytest.raises(OptimizerStateError, match=message):
        OptimizerState.from_bytes(make())


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"m": np.zeros(10)}, "Adam m must be float64 of shape"),
        ({"v": np.zeros(PARAMETER_COUNT, dtype=np.float32)}, "Adam v must be float64 of shape"),
        ({"v": np.full(PARAMETER_COUNT, -1.0)}, "negative"),
        ({"step": -1}, "step must be an integer"),
        ({"step": 1.0}, "step must be an integer"),
        ({"step": 2**64}, "step must be an integer"),  # beyond the uint64 that stores it
        ({"learning_rate": 0.0}, "learning_rate must be finite and > 0"),
        ({"sigma": math.inf}, "sigma must be finite and > 0"),
    ],
)
def test_invalid_state_is_rejected(changes: dict, message: str) -> None:
    with pytest.raises(OptimizerStateError, match=message):
        dataclasses.replace(fresh_state(CONFIG), **changes)


# --- configuration and input errors ------------------------------------------------------------


def test_config_defaults_are_the_papers() -> None:
    assert dataclasses.astuple(CONFIG) == (512, 0.01, 0.9999, 0.001, 0.1, 0.999, 0.01, 0.01, 0.9, 0.999, 1e-8)
    assert CONFIG.pairs == 256
    with pytest.raises(dataclasses.FrozenInstanceError):
        CONFIG.sigma = 0.2  # type: ignore[misc]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"population": 511}, r"population must be even \(mirrored pairs\), got 511"),
        ({"population": 0}, r"population must be in \[2, 1,048,576\], got 0"),
        ({"population": 2**21}, r"population must be in \[2, 1,048,576\]"),
        ({"learning_rate": -0.01}, "learning_rate must be a finite number > 0"),
        ({"sigma_decay": 1.5}, r"sigma_decay must be a finite number in \(0, 1\]"),
        ({"beta2": 1.0}, r"beta2 must be a finite number in \[0, 1\)"),
        ({"sigma": 0.0}, "sigma must be a finite number > 0"),
        ({"learning_rate_decay": 0.0}, r"learning_rate_decay must be a finite number in \(0, 1\]"),
        ({"beta1": -0.1}, r"beta1 must be a finite number in \[0, 1\)"),
        ({"l2_coeff": -0.001}, "l2_coeff must be a finite number >= 0"),
        ({"l2_coeff": math.nan}, "l2_coeff"),
    ],
)
def test_bad_config_is_rejected(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ESConfig(**changes)


def test_config_accepts_the_closed_ends_of_its_ranges() -> None:
    config = ESConfig(learning_rate_decay=1.0, sigma_decay=1.0, beta1=0.0, beta2=0.0, l2_coeff=0.0)
    assert (config.learning_rate_decay, config.sigma_decay, config.beta1, config.beta2, config.l2_coeff) == (
        1.0,
        1.0,
        0.0,
        0.0,
        0.0,
    )


def _update_with(table: NoiseTable, **overrides: object) -> None:
    theta = initial_parameters(1)
    offsets = draw_offsets(StableRandom(2), 4, table.size)
    arguments = {
        "theta": theta,
        "state": fresh_state(CONFIG),
        "offsets": offsets,
        "returns": np.arange(8.0).reshape(4, 2),
        "table": table,
        "config": ESConfig(population=8),
    }
    arguments.update(overrides)
    es_update(**arguments)


def _returns_with(pair: int, side: int, value: float) -> np.ndarray:
    returns = np.arange(8.0).reshape(4, 2)
    returns[pair, side] = value
    return returns


@pytest.mark.parametrize(
    ("overrides", "error", "message"),
    [
        ({"returns": np.zeros((4, 3))}, ReturnsError, r"expected shape \(4, 2\)"),
        ({"returns": np.zeros((3, 2))}, ReturnsError, r"expected shape \(4, 2\)"),
        ({"returns": np.zeros(8)}, ReturnsError, r"expected shape \(4, 2\)"),
        ({"returns": np.array([["a", "b"]] * 4)}, ReturnsError, "expected real numbers"),
        ({"returns": np.ones((4, 2), dtype=bool)}, ReturnsError, "expected real numbers"),
        ({"returns": np.ones((4, 2), dtype=complex)}, ReturnsError, "expected real numbers"),
        ({"returns": _returns_with(1, 1, np.nan)}, ReturnsError, r"non-finite value nan for pair 1 \(-\)"),
        ({"returns": _returns_with(2, 0, np.inf)}, ReturnsError, r"non-finite value inf for pair 2 \(\+\)"),
        ({"offsets": np.array([0, 1, 2])}, ValueError, "expected 4 offsets"),
        ({"offsets": np.array([0, 1, 2, 2**18])}, OffsetError, "outside"),
        ({"offsets": np.array([0.0, 1.0, 2.0, 3.0])}, OffsetError, "must be integers"),
        ({"theta": np.zeros(10)}, ParameterError, "expected 2804 values"),
        ({"theta": np.full(PARAMETER_COUNT, np.nan)}, ParameterError, "non-finite"),
        ({"theta": np.zeros((2, PARAMETER_COUNT))}, ValueError, "one parameter vector"),
    ],
)
def test_bad_inputs_name_the_problem(table: NoiseTable, overrides: dict, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        _update_with(table, **overrides)


def test_bad_sigma_is_rejected(table: NoiseTable) -> None:
    with pytest.raises(ValueError, match="sigma must be a finite number > 0"):
        es_gradient(np.array([0, 1]), np.zeros((2, 2)), 0.0, table)


def test_optimizer_states_are_compared_by_identity_and_hashable() -> None:
    """Field-wise equality would compare the Adam arrays with ``==``, which raises, and would
    make states unhashable; a state is one object, shared read-only, so identity is its equality
    (compare ``to_bytes()`` for equal contents)."""
    state = fresh_state(CONFIG)
    twin = OptimizerState.from_bytes(state.to_bytes())
    assert state == state and state != twin and twin.to_bytes() == state.to_bytes()
    assert len({state, twin}) == 2
