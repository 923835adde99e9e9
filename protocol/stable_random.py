"""Random numbers that are identical on every host and every NumPy release.

NumPy's ``Generator`` distributions may change between releases, and libm's
``log``/``cos`` may differ in the last bit between CPUs.  Every host of a run must
build the same courses, initial pushes, initial parameters and noise table, so all
randomness here is derived from the raw output of the PCG64 bit generator (frozen
by NumPy) with IEEE-exact arithmetic only (``+ - * /``, ``sqrt``, ``frexp``).
"""

from __future__ import annotations

import math

import numpy as np

_TWO_POW_MINUS_53 = 1.0 / 9007199254740992.0
_LN2 = 0.6931471805599453
_SQRT_HALF = 0.7071067811865476
# Odd terms of 2*atanh(z) = 2*(z + z^3/3 + ...); 12 terms reach float64 precision
# for |z| <= 3 - 2*sqrt(2), the range left after mantissa normalization.
_ATANH_COEFFS = tuple(1.0 / (2 * k + 1) for k in range(12))


def _as_unit_floats(raw: np.ndarray) -> np.ndarray:
    """Map uint64 words to floats in [0, 1) using their top 53 bits."""
    return (raw >> np.uint64(11)).astype(np.float64) * _TWO_POW_MINUS_53


def exact_log(x: np.ndarray) -> np.ndarray:
    """Natural log of positive float64 values, bit-identical on every platform."""
    mantissa, exponent = np.frexp(x)
    low = mantissa < _SQRT_HALF
    mantissa = np.where(low, mantissa * 2.0, mantissa)
    exponent = exponent - low
    z = (mantissa - 1.0) / (mantissa + 1.0)
    z2 = z * z
    series = np.full_like(z, _ATANH_COEFFS[-1])
    for coeff in reversed(_ATANH_COEFFS[:-1]):
        series = series * z2 + coeff
    return exponent * _LN2 + 2.0 * z * series


class StableRandom:
    """A seeded stream of uniforms, integers and normals, stable across hosts."""

    def __init__(self, seed: int) -> None:
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self._bits = np.random.PCG64(seed)

    def get_state(self) -> dict:
        """The generator's position, JSON-serializable, for saving a run."""
        state = self._bits.state
        return {"state": int(state["state"]["state"]), "inc": int(state["state"]["inc"])}

    def set_state(self, state: dict) -> None:
        """Continue from a position returned by ``get_state``."""
        try:
            self._bits.state = {
                "bit_generator": "PCG64",
                "state": {"state": int(state["state"]), "inc": int(state["inc"])},
                "has_uint32": 0,
                "uinteger": 0,
            }
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"random state: malformed ({error})") from None

    def random(self) -> float:
        """One float uniform in [0, 1)."""
        return (int(self._bits.random_raw()) >> 11) * _TWO_POW_MINUS_53

    def uniform(self, low: float, high: float) -> float:
        """One float uniform in [low, high)."""
        return low + (high - low) * self.random()

    def integers(self, low: int, high: int) -> int:
        """One integer uniform in [low, high)."""
        if high <= low:
            raise ValueError(f"empty integer range [{low}, {high})")
        return low + min(math.floor(self.random() * (high - low)), high - low - 1)

    def uniforms(self, count: int) -> np.ndarray:
        """``count`` floats uniform in [0, 1)."""
        return _as_unit_floats(self._bits.random_raw(count))

    def standard_normal(self, count: int) -> np.ndarray:
        """``count`` standard-normal float64 values (Marsaglia's polar method)."""
        out = np.empty(count, dtype=np.float64)
        filled = 0
        while filled < count:
            pairs = max(64, int((count - filled) / 2 / (math.pi / 4) * 1.02) + 16)
            u = self.uniforms(2 * pairs) * 2.0 - 1.0
            a, b = u[0::2], u[1::2]
            s = a * a + b * b
            keep = (s > 0.0) & (s < 1.0)
            a, b, s = a[keep], b[keep], s[keep]
            scale = np.sqrt(-2.0 * exact_log(s) / s)
            values = np.empty(2 * len(s), dtype=np.float64)
            values[0::2] = a * scale
            values[1::2] = b * scale
            take = min(len(values), count - filled)
            out[filled : filled + take] = values[:take]
            filled += take
        return out
