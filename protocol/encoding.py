"""The environment encoding: the genes of one obstacle course (paper Table 1).

Interval genes (stump height, gap width, step height) are ``(lo, hi)`` pairs in units
of the terrain step (14/30 m); each obstacle instance on the course draws its size
uniformly from its interval.  A gene that has never been mutated is absent (``None``)
and its obstacle type never appears.  Roughness scales the grass's height changes
(0 is flat, 1 is gymnasium's ordinary course).  The all-absent encoding is flat ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.errors import PoetError

Interval = tuple[float, float]

INTERVAL_GENES = ("stump_height", "gap_width", "step_height")
GENE_KEYS = ("roughness", *INTERVAL_GENES, "step_number")

# Table 1 of the paper.  Roughness starts at and moves by uniform(0, 0.6).
INITIAL_VALUES: dict[str, Interval | int] = {
    "stump_height": (0.0, 0.4),
    "gap_width": (0.0, 0.8),
    "step_height": (0.0, 0.4),
    "step_number": 1,
}
MUTATION_STEPS: dict[str, float] = {
    "stump_height": 0.2,
    "gap_width": 0.4,
    "step_height": 0.2,
    "step_number": 1,
}
ROUGHNESS_STEP_MAX = 0.6
MAXIMA: dict[str, float] = {
    "roughness": 10.0,
    "stump_height": 5.0,
    "gap_width": 10.0,
    "step_height": 5.0,
    "step_number": 9,
}
DEFAULT_STEP_NUMBER = INITIAL_VALUES["step_number"]
# An episode's step limit, as BipedalWalkerHardcore's (and the paper's): what a run uses by default.
DEFAULT_MAX_STEPS = 2000
# The paper's success: an environment is solved when its agent reaches the far end
# with a score of at least this.
SOLVED_SCORE = 230.0


def is_solved(score: float, reached_end: bool) -> bool:
    """The paper's success, the one rule the loop and every reader apply: the far end reached with
    at least ``SOLVED_SCORE``."""
    return bool(reached_end) and score >= SOLVED_SCORE


# Names of the entries of the gene vector, in order.
GENE_VECTOR_NAMES = (
    "roughness",
    "stump_height_lo",
    "stump_height_hi",
    "gap_width_lo",
    "gap_width_hi",
    "step_height_lo",
    "step_height_hi",
    "step_number",
)
GENE_VECTOR_MAXIMA = np.array(
    [
        MAXIMA["roughness"],
        MAXIMA["stump_height"],
        MAXIMA["stump_height"],
        MAXIMA["gap_width"],
        MAXIMA["gap_width"],
        MAXIMA["step_height"],
        MAXIMA["step_height"],
        MAXIMA["step_number"],
    ]
)


class EncodingError(PoetError, ValueError):
    """An environment encoding that is malformed; the message names the field."""


def _finite_number(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise EncodingError(f"{field}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise EncodingError(f"{field}: must be finite, got {value!r}")
    if value < 0.0:
        raise EncodingError(f"{field}: must not be negative, got {value!r}")
    return value


def _check_maximum(field: str, value: float, maximum: float) -> None:
    if value > maximum:
        raise EncodingError(f"{field}: {value!r} is above the maximum {maximum!r} (Table 1)")


def _interval(field: str, value: Any) -> Interval | None:
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise EncodingError(f"{field}: expected [lo, hi] or null, got {value!r}")
    lo = _finite_number(f"{field}[0] (lo)", value[0])
    hi = _finite_number(f"{field}[1] (hi)", value[1])
    if lo > hi:
        raise EncodingError(f"{field}: lo {lo!r} is greater than hi {hi!r}")
    _check_maximum(f"{field}[1] (hi)", hi, MAXIMA[field])
    return (lo, hi)


def _step_number(value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise EncodingError(f"step_number: expected an integer or null, got {value!r}")
    if isinstance(value, float) and not value.is_integer():
        raise EncodingError(f"step_number: expected an integer, got {value!r}")
    number = int(value)
    if number < 1:
        raise EncodingError(f"step_number: must be at least 1, got {value!r}")
    _check_maximum("step_number", number, MAXIMA["step_number"])
    return number


@dataclass(frozen=True)
class EnvEncoding:
    """The genes of one environment; construct through ``from_dict`` or directly."""

    roughness: float = 0.0
    stump_height: Interval | None = None
    gap_width: Interval | None = None
    step_height: Interval | None = None
    step_number: int | None = None

    def __post_init__(self) -> None:
        roughness = _finite_number("roughness", self.roughness)
        _check_maximum("roughness", roughness, MAXIMA["roughness"])
        object.__setattr__(self, "roughness", roughness)
        for field in INTERVAL_GENES:
            object.__setattr__(self, field, _interval(field, getattr(self, field)))
        object.__setattr__(self, "step_number", _step_number(self.step_number))
        if self.step_number is not None and self.step_height is None:
            raise EncodingError("step_number: given without a step_height")
        if self.step_height is not None and self.step_number is None:
            # Stairs with no step number have its initial value; making it explicit keeps
            # two encodings of the same course equal (duplicates, novelty).
            object.__setattr__(self, "step_number", DEFAULT_STEP_NUMBER)

    @classmethod
    def from_dict(cls, data: Any) -> EnvEncoding:
        """Parse the dict form used in messages, files and the database."""
        if isinstance(data, EnvEncoding):
            return data
        if not isinstance(data, dict):
            raise EncodingError(f"encoding: expected a dict, got {type(data).__name__}")
        unknown = sorted(str(key) for key in data if key not in GENE_KEYS)
        if unknown:
            raise EncodingError(
                f"encoding: unknown key(s) {', '.join(unknown)}; known keys are {', '.join(GENE_KEYS)}"
            )
        roughness = data.get("roughness", 0.0)
        return cls(roughness=0.0 if roughness is None else roughness, **{
            key: data.get(key) for key in GENE_KEYS if key != "roughness"
        })

    def to_dict(self) -> dict[str, Any]:
        """The dict form, with every key present (absent genes are ``None``)."""
        return {
            "roughness": self.roughness,
            "stump_height": list(self.stump_height) if self.stump_height else None,
            "gap_width": list(self.gap_width) if self.gap_width else None,
            "step_height": list(self.step_height) if self.step_height else None,
            "step_number": self.step_number,
        }

    @property
    def obstacle_types(self) -> tuple[str, ...]:
        """The obstacle types that appear on the course, in a fixed order."""
        return tuple(field for field in INTERVAL_GENES if getattr(self, field) is not None)


    def gene_vector(self) -> np.ndarray:
        """The genes as a vector for novelty's L2 distance; absent genes count as 0."""
        values = [self.roughness]
        for field in INTERVAL_GENES:
            values.extend(getattr(self, field) or (0.0, 0.0))
        values.append(float(self.step_number or 0))
        return np.array(values, dtype=np.float64)

    def normalized_gene_vector(self) -> np.ndarray:
        """The gene vector divided by Table 1's maxima, each entry in [0, 1]."""
        return self.gene_vector() / GENE_VECTOR_MAXIMA


FLAT = EnvEncoding()
