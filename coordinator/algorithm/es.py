"""The coordinator's half of POET's ES step (paper §2.3, ES_STEP; settings from §4.1).

Workers evaluate mirrored perturbations ``theta + sigma*eps_i`` and ``theta - sigma*eps_i``
with ``eps_i`` read from the shared noise table at offset ``i``; the coordinator turns
their returns into one Adam step here.  As in the reference implementation:

* returns are replaced by centered ranks over all 2n values (``rank/(2n-1) - 0.5``);
* the gradient estimate is ``sum_i (rank+_i - rank-_i) * eps_i / (n * sigma)``;
* Adam (0.9, 0.999, 1e-8) is applied to ``-gradient + l2 * theta``, which is how the
  reference adds its L2 weight decay of 0.01 (it shrinks theta towards 0);
* after each step the learning rate becomes ``max(lr * 0.9999, 0.001)`` and sigma
  ``max(sigma * 0.999, 0.01)``; a new pair, or a pair accepting a transfer, starts
  again from ``fresh_state`` (initial lr and sigma, zero Adam moments).

Everything is a pure function of its inputs: state objects are immutable and updates
return new ones, so a transfer "proposal" cannot touch the target's stored state, and a
run is a reproducible sequence.  The arithmetic is also host-independent: returns are
combined in offset order (never arrival order), the weighted sum of perturbations is a
fixed-order row sum (not BLAS, whose summation order varies with the CPU and thread
count), and Adam's bias corrections use an exact square-and-multiply power instead of
libm's ``pow``.  Only IEEE-exact operations remain, so the same inputs give the same bits
on every machine.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from protocol.controller import PARAMETER_COUNT, check_parameters
from protocol.errors import PoetError
from protocol.noise_table import NoiseTable, check_offsets


class ReturnsError(PoetError, ValueError):
    """Rollout returns of the wrong shape or type, or with non-finite values."""


class OptimizerStateError(PoetError, ValueError):
    """An optimizer state that is invalid, or bytes that do not decode to one."""


class ESSettingError(PoetError, ValueError):
    """An ES setting out of its range: ``name`` says which, ``requirement`` what it must be."""

    def __init__(self, name: str, requirement: str, value: object) -> None:
        super().__init__(f"ES setting {name} must be {requirement}, got {value!r}")
        self.name, self.requirement, self.value = name, requirement, value


def _is_integer(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


MAX_POPULATION = 2**20  # perturbations a step's arrays and jobs are sized for
_POSITIVE = ("> 0", lambda x: x > 0)
_DECAY = ("in (0, 1]", lambda x: 0 < x <= 1)
_BETA = ("in [0, 1)", lambda x: 0 <= x < 1)
_SETTING_RULES: dict[str, tuple[str, Callable[[float], bool]]] = {
    "learning_rate": _POSITIVE,
    "learning_rate_decay": _DECAY,
    "learning_rate_floor": _POSITIVE,
    "sigma": _POSITIVE,
    "sigma_decay": _DECAY,
    "sigma_floor": _POSITIVE,
    "l2_coeff": (">= 0", lambda x: x >= 0),
    "beta1": _BETA,
    "beta2": _BETA,
    "epsilon": _POSITIVE,
}


def _setting(default: float, help: str) -> Any:
    """A setting a user may change (a flag of ``poet-coordinator``): its help is kept with it."""
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class ESConfig:
    """ES and Adam hyper-parameters; the defaults are the paper's (§4.1) and the reference's."""

    population: int = _setting(512, "ES population per step (mirrored: half as many noise vectors; even)")
    learning_rate: float = _setting(0.01, "ES (Adam) initial learning rate")
    learning_rate_decay: float = _setting(0.9999, "learning-rate decay per step")
    learning_rate_floor: float = _setting(0.001, "lowest learning rate")
    sigma: float = _setting(0.1, "ES initial noise standard deviation")
    sigma_decay: float = _setting(0.999, "noise decay per step")
    sigma_floor: float = _setting(0.01, "lowest noise standard deviation")
    l2_coeff: float = _setting(0.01, "L2 weight decay")
    beta1: float = 0.9
    beta2: float = 0.999
    epsilon: float = 1e-8

    def __post_init__(self) -> None:
        if not _is_integer(self.population) or self.population % 2:
            raise ESSettingError("population", "even (mirrored pairs)", self.population)
        if not 2 <= self.population <= MAX_POPULATION:
            raise ESSettingError("population", f"in [2, {MAX_POPULATION:,}]", self.population)
        for name, (description, holds) in _SETTING_RULES.items():
            value = getattr(self, name)
            if not (_is_number(value) and holds(value)):
                raise ESSettingError(name, f"a finite number {description}", value)

    @property
    def pairs(self) -> int:
        """Mirrored pairs per step: one noise offset each."""
        return self.population // 2


# Little-endian: magic "PES", format version byte, 4 pad bytes, parameter count (uint32),
# step (uint64), learning rate and sigma (float64); then Adam m and v (float64 each),
# then a CRC32 of everything before it.
_STATE_HEADER = struct.Struct("<3sB4xIQdd")
_STATE_MAGIC = b"PES"
_STATE_VERSION = 1


def _frozen_moment(name: str, value: np.ndarray) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype != np.float64 or array.shape != (PARAMETER_COUNT,):
        raise OptimizerStateError(
            f"optimizer state: Adam {name} must be float64 of shape ({PARAMETER_COUNT},), "
            f"got {array.dtype} {array.shape}"
        )
    if not np.isfinite(array).all():
        raise OptimizerStateError(f"optimizer state: Adam {name} has a non-finite value")
    array = array.copy()
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class OptimizerState:
    """One pair's optimizer state: Adam moments and step count, current lr and sigma.

    Immutable (its arrays are read-only copies), so it can be shared and stored safely.
    """

    m: np.ndarray
    v: np.ndarray
    step: int
    learning_rate: float
    sigma: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "m", _frozen_moment("m", self.m))
        object.__setattr__(self, "v", _frozen_moment("v", self.v))
        if (self.v < 0).any():
            raise OptimizerStateError("optimizer state: Adam v has a negative value")
        if not (_is_integer(self.step) and 0 <= self.step < 2**64):
            raise OptimizerStateError(f"optimizer state: step must be an integer >= 0, got {self.step!r}")
        for name in ("learning_rate", "sigma"):
            value = getattr(self, name)
            if not (_is_number(value) and value > 0):
                raise OptimizerStateError(f"optimizer state: {name} must be finite and > 0, got {value!r}")
            object.__setattr__(self, name, float(value))

    def to_bytes(self) -> bytes:
        """Encode exactly, for storage (layout at ``_STATE_HEADER``)."""
        header = _STATE_HEADER.pack(
            _STATE_MAGIC, _STATE_VERSION, PARAMETER_COUNT, self.step, self.learning_rate, self.sigma
        )
        body = header + self.m.astype("<f8").tobytes() + self.v.astype("<f8").tobytes()
        return body + struct.pack("<I", zlib.crc32(body))

    @classmethod
    def from_bytes(cls, data: bytes) -> OptimizerState:
        """Decode ``to_bytes`` output, or raise OptimizerStateError saying what is wrong."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise OptimizerStateError(f"optimizer state: expected bytes, got {type(data).__name__}")
        data = bytes(data)
        if len(data) < _STATE_HEADER.size:
            raise OptimizerStateError(
                f"optimizer state: {len(data)} bytes is shorter than the {_STATE_HEADER.size}-byte header"
            )
        magic, version, count, step, learning_rate, sigma = _STATE_HEADER.unpack_from(data)
        if magic != _STATE_MAGIC:
            raise OptimizerStateError(f"optimizer state: bad magic {magic!r}, expected {_STATE_MAGIC!r}")
        if version != _STATE_VERSION:
            raise OptimizerStateError(f"optimizer state: format version {version} is not supported (only 1)")
        if count != PARAMETER_COUNT:
            raise OptimizerStateError(f"optimizer state: has {count} parameters, expected {PARAMETER_COUNT}")
        expected = _STATE_HEADER.size + 2 * 8 * PARAMETER_COUNT + 4
        if len(data) != expected:
            raise OptimizerStateError(f"optimizer state: expected {expected} bytes, got {len(data)}")
        (stored_crc,) = struct.unpack_from("<I", data, expected - 4)
        if zlib.crc32(data[: expected - 4]) != stored_crc:
            raise OptimizerStateError("optimizer state: CRC32 mismatch, the bytes are corrupted")
        moments = np.frombuffer(data, dtype="<f8", count=2 * PARAMETER_COUNT, offset=_STATE_HEADER.size)
        m, v = (part.astype(np.float64) for part in np.split(moments, 2))
        return cls(m=m, v=v, step=step, learning_rate=learning_rate, sigma=sigma)


def fresh_state(config: ESConfig) -> OptimizerState:
    """The state of a newly created pair, or of one that just accepted a transfer (§4.1)."""
    zeros = np.zeros(PARAMETER_COUNT)
    return OptimizerState(m=zeros, v=zeros, step=0, learning_rate=config.learning_rate, sigma=config.sigma)


class UpdateResult(NamedTuple):
    """The parameters and optimizer state after one ES step."""

    theta: np.ndarray
    state: OptimizerState


def check_returns(returns: np.ndarray, pairs: int) -> np.ndarray:
    """Return ``returns`` as float64 of shape (pairs, 2) [plus, minus], or raise ReturnsError."""
    try:
        array = np.asarray(returns)
    except ValueError as error:
        raise ReturnsError(f"returns: not a rectangular array ({error})") from None
    if array.dtype.kind not in "iuf":
        raise ReturnsError(f"returns: expected real numbers, got dtype {array.dtype}")
    if array.shape != (pairs, 2):
        raise ReturnsError(
            f"returns: expected shape ({pairs}, 2), one (plus, minus) row per offset, got {array.shape}"
        )
    array = array.astype(np.float64, copy=False)
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        pair, side = (int(x) for x in bad[0])
        raise ReturnsError(f"returns: non-finite value {array[pair, side]} for pair {pair} ({'+-'[side]})")
    return array


def centered_ranks(returns: np.ndarray) -> np.ndarray:
    """Ranks of all values scaled to [-0.5, 0.5]: ``rank / (N - 1) - 0.5``, same shape.

    Tied values all get the mean of the ranks they occupy, so a tie carries no
    direction (a pair whose two sides tie gets weight 0, whatever its position) and the
    result does not depend on sort stability or on where the tied values sit.
    """
    values = np.asarray(returns, dtype=np.float64)
    flat = values.reshape(-1)
    count = flat.size
    if count < 2:
        raise ReturnsError(f"returns: need at least 2 values to rank, got {count}")
    order = np.argsort(flat, kind="stable")
    ordered = flat[order]
    starts_group = np.concatenate(([True], ordered[1:] != ordered[:-1]))
    group = np.cumsum(starts_group) - 1
    first = np.flatnonzero(starts_group)
    last = np.append(first[1:], count) - 1
    ranks = np.empty(count)
    ranks[order] = ((first + last) / 2.0)[group]
    return (ranks / (count - 1) - 0.5).reshape(values.shape)


def es_gradient(offsets: np.ndarray, returns: np.ndarray, sigma: float, table: NoiseTable) -> np.ndarray:
    """The ES estimate of the gradient of expected return, from mirrored rollouts.

    ``returns[i]`` holds the returns of ``theta + sigma*eps_i`` and ``theta - sigma*eps_i``
    where ``eps_i`` is the table slice at ``offsets[i]``.
    """
    offsets = check_offsets(offsets, table.size)
    pairs = offsets.size
    ranks = centered_ranks(check_returns(returns, pairs))
    if not (_is_number(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0, got {sigma!r}")
    weights = ranks[:, 0] - ranks[:, 1]
    # Row-by-row sum in offset order: the same bits on every host (unlike BLAS).
    weighted_sum = (weights[:, None] * table.perturbations(offsets)).sum(axis=0)
    return weighted_sum / (pairs * sigma)


def _exact_power(base: float, exponent: int) -> float:
    """``base ** exponent`` by square-and-multiply: IEEE products only, same bits everywhere."""
    result = 1.0
    while exponent:
        if exponent & 1:
            result *= base
        base *= base
        exponent >>= 1
    return result


def _adam_step(
    theta: np.ndarray, state: OptimizerState, gradient: np.ndarray, config: ESConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adam ascent on the ES gradient with L2 decay; returns (new theta, m, v)."""
    descent = -gradient + config.l2_coeff * theta
    m = config.beta1 * state.m + (1.0 - config.beta1) * descent
    v = config.beta2 * state.v + (1.0 - config.beta2) * (descent * descent)
    step = state.step + 1
    scale = (
        state.learning_rate
        * math.sqrt(1.0 - _exact_power(config.beta2, step))
        / (1.0 - _exact_power(config.beta1, step))
    )
    return theta - scale * m / (np.sqrt(v) + config.epsilon), m, v


def _checked_gradient(
    theta: np.ndarray,
    state: OptimizerState,
    offsets: np.ndarray,
    returns: np.ndarray,
    table: NoiseTable,
    config: ESConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """``theta`` checked, and the ES gradient of its rollouts with ``state.sigma``."""
    theta = check_parameters(theta)
    if theta.ndim != 1:
        raise ValueError(f"theta must be one parameter vector, got shape {theta.shape}")
    offsets = check_offsets(offsets, table.size)
    if offsets.size != config.pairs:
        raise ValueError(
            f"expected {config.pairs} offsets (population {config.population}), got {offsets.size}"
        )
    return theta, es_gradient(offsets, returns, state.sigma, table)


def _step_theta(
    theta: np.ndarray,
    state: OptimizerState,
    offsets: np.ndarray,
    returns: np.ndarray,
    table: NoiseTable,
    config: ESConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    theta, gradient = _checked_gradient(theta, state, offsets, returns, table, config)
    return _adam_step(theta, state, gradient, config)


def es_update(
    theta: np.ndarray,
    state: OptimizerState,
    offsets: np.ndarray,
    returns: np.ndarray,
    table: NoiseTable,
    config: ESConfig,
) -> UpdateResult:
    """One ES step of a pair: new parameters and the next state (lr and sigma decayed).

    The rollouts must have used ``state.sigma``.  Neither input is modified.
    """
    new_theta, m, v = _step_theta(theta, state, offsets, returns, table, config)
    new_state = OptimizerState(
        m=m,
        v=v,
        step=state.step + 1,
        learning_rate=max(state.learning_rate * config.learning_rate_decay, config.learning_rate_floor),
        sigma=max(state.sigma * config.sigma_decay, config.sigma_floor),
    )
    return UpdateResult(new_theta, new_state)


# A transfer proposal from a source's theta, a target's optimizer state, the offsets and
# returns of the source's rollouts on the target, the table and the settings.
Proposer = Callable[[np.ndarray, OptimizerState, np.ndarray, np.ndarray, NoiseTable, ESConfig], np.ndarray]


def propose(
    theta: np.ndarray,
    target_state: OptimizerState,
    offsets: np.ndarray,
    returns: np.ndarray,
    table: NoiseTable,
    config: ESConfig,
) -> np.ndarray:
    """A main-loop transfer's proposal: a source's theta stepped with the target's optimizer.

    The paper's ``theta + ES_STEP`` here is an Adam step with the target's state, as the
    authors' run scripts make it (``--propose_with_adam``); a child's transfer test uses
    ``propose_plain`` instead.  ``returns`` come from rollouts of ``theta`` on the target's
    environment with the target's sigma.  The result is exactly the theta ``es_update``
    would give; the target's state is only read (the reference's ``propose`` used step
    count ``t`` rather than ``t + 1`` for Adam's bias correction, undefined at ``t = 0``).
    """
    return _step_theta(theta, target_state, offsets, returns, table, config)[0]


def propose_plain(
    theta: np.ndarray,
    state: OptimizerState,
    offsets: np.ndarray,
    returns: np.ndarray,
    table: NoiseTable,
    config: ESConfig,
) -> np.ndarray:
    """A child's transfer-test proposal: ``theta + lr * (gradient - l2 * theta)``, no Adam.

    The paper's ``theta + ES_STEP`` is a plain gradient step, and the authors' code proposes
    so there (``propose_with_adam=False``; the L2 term is theirs).  An Adam step from a fresh
    state would move every weight by about the learning rate whatever its gradient.
    ``state`` is the child's fresh one: its learning rate and sigma are the initial ones.
    """
    theta, gradient = _checked_gradient(theta, state, offsets, returns, table, config)
    return theta + state.learning_rate * (gradient - config.l2_coeff * theta)
