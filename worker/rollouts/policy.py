"""The controller's batched forward pass: K parameter vectors on K observations.

Each row is computed independently of the others and of K (stacked matrix-vector
products, no cross-row reductions), so a rollout's actions do not depend on which
batch it ran in; ``tests/test_rollout.py`` guards that bit for bit.
"""

from __future__ import annotations

import numpy as np

from protocol.controller import LAYERS, check_parameters


class BatchedPolicy:
    """The 24-40-40-4 tanh network for K parameter vectors, unpacked once."""

    def __init__(self, params: np.ndarray) -> None:
        params = check_parameters(np.atleast_2d(params))
        k = params.shape[0]
        self.weights = [
            np.ascontiguousarray(params[:, layer.weights].reshape(k, layer.outputs, layer.inputs))
            for layer in LAYERS
        ]
        self.biases = [np.ascontiguousarray(params[:, layer.biases]) for layer in LAYERS]

    @classmethod
    def _from_arrays(cls, weights: list[np.ndarray], biases: list[np.ndarray]) -> BatchedPolicy:
        policy = cls.__new__(cls)
        policy.weights, policy.biases = weights, biases
        return policy

    def rows(self, keep: np.ndarray) -> BatchedPolicy:
        """The policy of the kept rows only (for walkers still running)."""
        return self._from_arrays([w[keep] for w in self.weights], [b[keep] for b in self.biases])

    def __len__(self) -> int:
        return self.biases[0].shape[0]

    def act(self, observations: np.ndarray) -> np.ndarray:
        """Actions (K, 4) in (-1, 1) for observations (K, 24)."""
        x = np.asarray(observations, dtype=np.float64)
        for weights, biases in zip(self.weights, self.biases):
            x = np.tanh(np.matmul(weights, x[:, :, None])[:, :, 0] + biases)
        return x
