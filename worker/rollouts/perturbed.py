"""The worker's half of an ES step: mirrored perturbed rollouts from the noise table.

For each offset i the worker rebuilds eps_i = table[offset_i : offset_i + 2804] and
runs theta + sigma * eps_i and theta - sigma * eps_i on the job's environment.  All
perturbed controllers of a job run in lockstep groups, and since each rollout's result
is independent of its group, the answers are the same however a job is split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.controller import check_parameters
from protocol.encoding import EnvEncoding
from protocol.noise_table import NoiseTable
from worker.rollouts.rollout import rollout_rows


@dataclass(frozen=True)
class MirroredResults:
    """Per offset, the (plus, minus) rollouts' rewards, steps and reached-end flags."""

    rewards: np.ndarray  # (n, 2) float64
    steps: np.ndarray  # (n, 2) int64
    reached_end: np.ndarray  # (n, 2) bool


def mirrored_params(theta: np.ndarray, sigma: float, offsets: np.ndarray, table: NoiseTable) -> np.ndarray:
    """Rows (2n, 2804): row 2*i is theta + sigma * eps_i, row 2*i + 1 is theta - sigma * eps_i."""
    theta = check_parameters(theta)
    if not (isinstance(sigma, float | int) and np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0, got {sigma!r}")
    noise = sigma * table.perturbations(offsets)
    params = np.empty((2 * len(noise), theta.shape[-1]))
    params[0::2] = theta + noise
    params[1::2] = theta - noise
    return params


def perturbed_rollouts(
    theta: np.ndarray,
    sigma: float,
    offsets: np.ndarray,
    table: NoiseTable,
    encoding: EnvEncoding,
    seed: int,
    max_steps: int,
) -> MirroredResults:
    """Rollouts of theta +- sigma * eps_i for every offset, on the environment (encoding, seed)."""
    params = mirrored_params(theta, sigma, offsets, table)
    results = rollout_rows(params, [(encoding, seed)] * len(params), max_steps)
    rewards = np.array([r.reward for r in results]).reshape(-1, 2)
    steps = np.array([r.steps for r in results], dtype=np.int64).reshape(-1, 2)
    reached = np.array([r.reached_end for r in results]).reshape(-1, 2)
    return MirroredResults(rewards, steps, reached)
