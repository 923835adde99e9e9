"""The shared noise table: perturbations that every host rebuilds bit for bit.

ES perturbation ``i`` of a job is the slice ``table[offset_i : offset_i + 2804]``, so a
job carries a few integers instead of 2,804 floats per perturbation, and the coordinator
rebuilds exactly the vectors the worker used.  That only works if every host holds the
*same* table, so the table is defined by ``(seed, size)`` alone:

    the concatenation of ``StableRandom(seed).standard_normal(CHUNK)`` calls (one
    generator, ``CHUNK`` values per call), each value rounded to float32, truncated
    to ``size`` values.

``StableRandom`` uses only raw PCG64 output and IEEE-exact arithmetic, and float64 ->
float32 rounding is exact IEEE, so the table does not depend on the NumPy release or
the CPU.  Building in fixed chunks is part of the definition (``standard_normal(n)``
over-draws by an amount that depends on ``n``) and keeps the build's memory bounded.
The sha256 of the table's little-endian bytes (hex) identifies it; the worker
handshake compares it with the coordinator's.

Default size, 2**25 values (128 MiB of float32): one update at population 512 reads
256 slices of 2,804 values, and with 2**25 start positions only ~5 pairs of the 256
slices overlap at all in a step (half their length on average), so perturbations are
close to independent.  Building it takes a few seconds on one core (the reference's
250,000,000-value table takes ~12 s per process and 1 GB), and one cached copy is
small enough for every worker host.  2**24 would double the overlaps for little gain.

One copy per host: the table is built once into a cache file (written to a temporary
file and moved into place with ``os.replace``, so readers never see a partial file),
verified by checksum on every load, rebuilt if it is corrupt or truncated, and mapped
read-only with ``np.memmap`` so all worker processes on a host share its pages.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from protocol.controller import PARAMETER_COUNT
from protocol.errors import PoetError
from protocol.stable_random import StableRandom

CHUNK = 2**20
DEFAULT_SIZE = 2**25
# 2**31 float32 values are 8 GiB: a larger table is a misconfiguration, not a reason
# to fill every worker host's disk.
MAX_SIZE = 2**31
CACHE_ENV_VAR = "POET_CACHE_DIR"

_FORMAT_VERSION = 1
_MAGIC = b"POETNOIS"
# magic, format version, chunk, seed, size, sha256 digest; padded so the data is page aligned.
_HEADER = struct.Struct("<8sIIQQ32s")
_HEADER_SIZE = 4096
_DTYPE = np.dtype("<f4")
_MAX_SEED = 2**64 - 1


class NoiseTableError(PoetError, ValueError):
    """A noise table that is invalid or is not the one expected."""


class OffsetError(PoetError, ValueError):
    """A perturbation offset that is not an integer or falls outside the table."""


def default_cache_dir() -> Path:
    """``$POET_CACHE_DIR`` if set, else ``~/.cache/poet``."""
    configured = os.environ.get(CACHE_ENV_VAR)
    return Path(configured) if configured else Path.home() / ".cache" / "poet"


def _check_definition(seed: int, size: int) -> None:
    for name, value in (("seed", seed), ("size", size)):
        if not isinstance(value, int) or isinstance(value, bool):
            raise NoiseTableError(f"noise table {name} must be an integer, got {value!r}")
    if not 0 <= seed <= _MAX_SEED:
        raise NoiseTableError(f"noise table seed must be in [0, 2**64), got {seed}")
    if not PARAMETER_COUNT <= size <= MAX_SIZE:
        raise NoiseTableError(f"noise table size must be in [{PARAMETER_COUNT}, 2**31], got {size}")


def table_chunks(seed: int, size: int) -> Iterator[np.ndarray]:
    """Yield the table's values in order, at most ``CHUNK`` float32 values at a time."""
    _check_definition(seed, size)
    rng = StableRandom(seed)
    for start in range(0, size, CHUNK):
        chunk = rng.standard_normal(CHUNK).astype(_DTYPE)
        yield chunk[: min(CHUNK, size - start)]


def cache_path(seed: int, size: int, cache_dir: Path | str | None = None) -> Path:
    """Where the cache file of table ``(seed, size)`` lives."""
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return directory / f"noise-v{_FORMAT_VERSION}-seed{seed}-size{size}.bin"


def _header(seed: int, size: int, digest: bytes) -> bytes:
    packed = _HEADER.pack(_MAGIC, _FORMAT_VERSION, CHUNK, seed, size, digest)
    return packed.ljust(_HEADER_SIZE, b"\0")


def _write_cache(path: Path, seed: int, size: int) -> None:
    """Build the table into a temporary file beside ``path``, then move it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as out:
            out.write(_header(seed, size, bytes(32)))
            hasher = hashlib.sha256()
            for chunk in table_chunks(seed, size):
                data = chunk.tobytes()
                hasher.update(data)
                out.write(data)
            out.seek(0)
            out.write(_header(seed, size, hasher.digest()))
        # No fsync: a file torn by a crash fails its checksum on the next load and is rebuilt.
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise


def _read_verified(path: Path, seed: int, size: int) -> tuple[np.ndarray, str] | None:
    """Map the cache file read-only and return (values, checksum), or None if it is unusable."""
    try:
        with path.open("rb") as handle:
            raw = handle.read(_HEADER.size)
            length = os.fstat(handle.fileno()).st_size
    except FileNotFoundError:
        return None
    if len(raw) != _HEADER.size or length != _HEADER_SIZE + size * _DTYPE.itemsize:
        return None
    magic, version, chunk, stored_seed, stored_size, digest = _HEADER.unpack(raw)
    if (magic, version, chunk, stored_seed, stored_size) != (_MAGIC, _FORMAT_VERSION, CHUNK, seed, size):
        return None
    values = np.asarray(np.memmap(path, dtype=_DTYPE, mode="r", offset=_HEADER_SIZE, shape=(size,)))
    actual = hashlib.sha256(memoryview(values)).digest()
    if actual != digest:
        return None
    return values, actual.hex()


class NoiseTable:
    """A read-only, memory-mapped noise table; open one with ``NoiseTable.open``."""

    def __init__(self, seed: int, size: int, values: np.ndarray, checksum: str) -> None:
        self.seed = seed
        self.size = size
        self.values = values
        self.checksum = checksum
        self._windows = np.lib.stride_tricks.sliding_window_view(values, PARAMETER_COUNT)

    @classmethod
    def open(cls, seed: int, size: int = DEFAULT_SIZE, cache_dir: Path | str | None = None) -> NoiseTable:
        """Load table ``(seed, size)`` from the cache, building it first if missing or corrupt.

        A lock file serializes builders, so N workers starting together on one host
        build the table once instead of N times.
        """
        _check_definition(seed, size)
        path = cache_path(seed, size, cache_dir)
        loaded = _read_verified(path, seed, size)
        if loaded is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path.with_name(path.name + ".lock"), "wb") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                loaded = _read_verified(path, seed, size)
                if loaded is None:
                    _write_cache(path, seed, size)
                    loaded = _read_verified(path, seed, size)
        if loaded is None:
            raise NoiseTableError(f"noise table cache {path} failed verification right after it was built")
        return cls(seed, size, *loaded)

    @property
    def max_offset(self) -> int:
        """The largest valid offset: the last slice ends at the table's end."""
        return self.size - PARAMETER_COUNT

    def verify(self, expected_checksum: str) -> None:
        """Raise NoiseTableError unless this is the table with ``expected_checksum``."""
        if expected_checksum != self.checksum:
            raise NoiseTableError(
                f"noise table mismatch: expected checksum {expected_checksum!r}, this host's table "
                f"(seed {self.seed}, size {self.size}) has {self.checksum!r}"
            )

    def perturbation(self, offset: int) -> np.ndarray:
        """The read-only float32 slice ``table[offset : offset + 2804]``."""
        if not isinstance(offset, int | np.integer) or isinstance(offset, bool | np.bool_):
            raise OffsetError(f"noise offset must be an integer, got {offset!r} ({type(offset).__name__})")
        if not 0 <= offset <= self.max_offset:
            raise OffsetError(
                f"noise offset {offset} is outside [0, {self.max_offset}] for table size {self.size}"
            )
        return self.values[offset : offset + PARAMETER_COUNT]

    def perturbations(self, offsets: np.ndarray) -> np.ndarray:
        """The slices for ``offsets`` stacked into a new (len(offsets), 2804) float32 array."""
        return self._windows[check_offsets(offsets, self.size)]


def check_offsets(offsets: np.ndarray, size: int) -> np.ndarray:
    """Return ``offsets`` as a 1-D int64 array, or raise OffsetError naming the bad entry."""
    array = np.asarray(offsets)
    if array.ndim != 1:
        raise OffsetError(f"noise offsets must be a 1-D sequence, got shape {array.shape}")
    if array.dtype.kind not in "iu":
        raise OffsetError(f"noise offsets must be integers, got dtype {array.dtype}")
    max_offset = size - PARAMETER_COUNT
    bad = np.flatnonzero((array < 0) | (array > max_offset))
    if bad.size:
        index = int(bad[0])
        raise OffsetError(
            f"noise offset {int(array[index])} at position {index} is outside [0, {max_offset}] "
            f"for table size {size}"
        )
    return array.astype(np.int64, copy=False)


def draw_offsets(rng: StableRandom, count: int, size: int) -> np.ndarray:
    """``count`` offsets uniform in [0, size - 2804], from the coordinator's own generator.

    Draws one uniform per offset, like ``count`` calls of ``rng.integers``, so the
    offsets are the same on every host for the same generator state.
    """
    if not isinstance(count, int) or isinstance(count, bool) or count < 0:
        raise ValueError(f"offset count must be a non-negative integer, got {count!r}")
    if not isinstance(size, int) or isinstance(size, bool) or size < PARAMETER_COUNT:
        raise NoiseTableError(f"noise table size must be an integer >= {PARAMETER_COUNT}, got {size!r}")
    span = size - PARAMETER_COUNT + 1
    scaled = np.floor(rng.uniforms(count) * span)
    return np.minimum(scaled, span - 1).astype(np.int64)
