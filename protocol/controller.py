"""The controller's shape and flat parameter layout, shared by coordinator and worker.

A 24-40-40-4 fully connected network with tanh on every layer (paper §4.1), 2,804
parameters.  The flat vector holds, layer after layer, the weight matrix in row-major
``(outputs, inputs)`` order followed by the bias vector::

    [W1 (40x24) | b1 (40) | W2 (40x40) | b2 (40) | W3 (4x40) | b3 (4)]

so that layer ``l`` computes ``tanh(W_l @ x + b_l)``.  Parameters are float64.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from protocol.errors import PoetError
from protocol.stable_random import StableRandom

OBSERVATION_SIZE = 24
ACTION_SIZE = 4
LAYER_SIZES = (OBSERVATION_SIZE, 40, 40, ACTION_SIZE)
INITIAL_STD = 0.1


class LayerSlice(NamedTuple):
    """Where one layer's weights and biases sit in the flat vector."""

    inputs: int
    outputs: int
    weights: slice
    biases: slice


def _layer_slices() -> tuple[LayerSlice, ...]:
    slices = []
    start = 0
    for inputs, outputs in zip(LAYER_SIZES[:-1], LAYER_SIZES[1:]):
        weights = slice(start, start + inputs * outputs)
        biases = slice(weights.stop, weights.stop + outputs)
        slices.append(LayerSlice(inputs, outputs, weights, biases))
        start = biases.stop
    return tuple(slices)


LAYERS = _layer_slices()
PARAMETER_COUNT = LAYERS[-1].biases.stop


class ParameterError(PoetError, ValueError):
    """Controller parameters of the wrong shape or with non-finite values."""


def check_parameters(params: np.ndarray) -> np.ndarray:
    """Return ``params`` as a float64 array of shape (..., 2804), or raise ParameterError."""
    array = np.asarray(params)
    if array.ndim == 0 or array.shape[-1] != PARAMETER_COUNT:
        raise ParameterError(
            f"controller parameters: expected {PARAMETER_COUNT} values per vector, got shape {array.shape}"
        )
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise ParameterError(f"controller parameters: expected real numbers, got dtype {array.dtype}")
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        bad = int(np.flatnonzero(~np.isfinite(array.reshape(-1)))[0]) % PARAMETER_COUNT
        raise ParameterError(f"controller parameters: non-finite value at index {bad}")
    return array


def initial_parameters(seed: int) -> np.ndarray:
    """Fresh parameters drawn from N(0, 0.1^2), identical on every host for a seed."""
    return StableRandom(seed).standard_normal(PARAMETER_COUNT) * INITIAL_STD
