"""The shared noise table: its definition, cache file, offsets and errors."""

from __future__ import annotations

import hashlib
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol.controller import PARAMETER_COUNT
from protocol.noise_table import (
    CHUNK,
    DEFAULT_SIZE,
    NoiseTable,
    NoiseTableError,
    OffsetError,
    _check_definition,
    cache_path,
    default_cache_dir,
    draw_offsets,
)
from protocol.stable_random import StableRandom

SMALL = 2**18
SEED = 11
REPO = Path(__file__).resolve().parent.parent

_CHILD = """
import hashlib, json, sys
from protocol.noise_table import NoiseTable, cache_path
seed, size, directory = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
table = NoiseTable.open(seed, size, directory)
print(json.dumps({"checksum": table.checksum,
                  "digest": hashlib.sha256(table.values.tobytes()).hexdigest(),
                  "file": str(cache_path(seed, size, directory))}))
"""


def _start_child(seed: int, size: int, directory: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(seed), str(size), str(directory)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(child: subprocess.Popen[str]) -> dict[str, str]:
    out, err = child.communicate(timeout=120)
    assert child.returncode == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> NoiseTable:
    return NoiseTable.open(SEED, SMALL, tmp_path_factory.mktemp("noise"))


def _data_bytes(path: Path) -> bytes:
    return path.read_bytes()[-SMALL * 4 :]


def test_two_processes_build_bit_identical_tables(tmp_path: Path) -> None:
    children = [_start_child(SEED, SMALL, tmp_path / name) for name in ("a", "b")]
    first, second = (_finish(child) for child in children)
    assert first["checksum"] == second["checksum"]
    assert first["digest"] == second["digest"] == first["checksum"]
    assert _data_bytes(Path(first["file"])) == _data_bytes(Path(second["file"]))
    other = _finish(_start_child(SEED + 1, SMALL, tmp_path / "c"))
    assert other["checksum"] != first["checksum"]


def test_concurrent_openers_share_one_valid_cache(tmp_path: Path, table: NoiseTable) -> None:
    children = [_start_child(SEED, SMALL, tmp_path) for _ in range(3)]
    results = [_finish(child) for child in children]
    assert {result["checksum"] for result in results} == {table.checksum}
    assert not list(tmp_path.glob("*.tmp")), "temporary build files left behind"


def test_table_follows_its_chunked_definition(tmp_path: Path) -> None:
    size = CHUNK + 1000
    built = NoiseTable.open(SEED, size, tmp_path)
    rng = StableRandom(SEED)
    expected = np.concatenate([rng.standard_normal(CHUNK), rng.standard_normal(CHUNK)])[:size]
    expected = expected.astype(np.float32)
    assert built.values.dtype == np.dtype("<f4")
    assert np.array_equal(built.values, expected)
    assert built.checksum == hashlib.sha256(expected.astype("<f4").tobytes()).hexdigest()


def test_smaller_table_is_a_prefix_with_its_own_checksum(table: NoiseTable, tmp_path: Path) -> None:
    smaller = NoiseTable.open(SEED, SMALL // 2, tmp_path)
    assert np.array_equal(smaller.values, table.values[: SMALL // 2])
    assert smaller.checksum != table.checksum


def test_values_are_standard_normal_float32(table: NoiseTable) -> None:
    values = table.values.astype(np.float64)
    assert table.values.dtype == np.float32
    assert abs(values.mean()) < 0.01
    assert abs(values.std() - 1.0) < 0.01
    assert abs((np.abs(values) < 1.0).mean() - 0.6827) < 0.005


def test_table_is_read_only(table: NoiseTable) -> None:
    with pytest.raises(ValueError):
        table.values[0] = 1.0
    with pytest.raises(ValueError):
        table.perturbation(0)[0] = 1.0


def test_cache_is_reused_without_rebuilding(tmp_path: Path) -> None:
    first = NoiseTable.open(SEED, SMALL, tmp_path)
    before = os.stat(cache_path(SEED, SMALL, tmp_path))
    second = NoiseTable.open(SEED, SMALL, tmp_path)
    after = os.stat(cache_path(SEED, SMALL, tmp_path))
    assert (before.st_ino, before.st_mtime_ns) == (after.st_ino, after.st_mtime_ns)
    assert second.checksum == first.checksum


def _flip_data_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-12345] ^= 0x10
    path.write_bytes(bytes(data))


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-4])


def _break_header(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[0:8] = b"XXXXXXXX"
    path.write_bytes(bytes(data))


def _empty(path: Path) -> None:
    path.write_bytes(b"")


@pytest.mark.parametrize("damage", [_flip_data_byte, _truncate, _break_header, _empty])
def test_damaged_cache_is_detected_and_rebuilt(tmp_path: Path, table: NoiseTable, damage) -> None:
    NoiseTable.open(SEED, SMALL, tmp_path)
    path = cache_path(SEED, SMALL, tmp_path)
    original = path.read_bytes()
    damage(path)
    assert path.read_bytes() != original
    reopened = NoiseTable.open(SEED, SMALL, tmp_path)
    assert reopened.checksum == table.checksum
    assert np.array_equal(reopened.values, table.values)
    assert path.read_bytes() == original


def test_cache_dir_defaults_to_env_var_then_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("POET_CACHE_DIR", str(tmp_path / "env"))
    assert default_cache_dir() == tmp_path / "env"
    NoiseTable.open(SEED, SMALL // 4)
    assert cache_path(SEED, SMALL // 4, tmp_path / "env").exists()
    monkeypatch.delenv("POET_CACHE_DIR")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "poet"


def test_perturbation_is_the_slice_at_offset(table: NoiseTable) -> None:
    for offset in (0, 1, 777, table.max_offset):
        slice_ = table.perturbation(offset)
        assert slice_.shape == (PARAMETER_COUNT,)
        assert np.array_equal(slice_, table.values[offset : offset + PARAMETER_COUNT])
    assert table.max_offset == SMALL - PARAMETER_COUNT
    assert np.array_equal(table.perturbation(np.int64(5)), table.perturbation(5))


@pytest.mark.parametrize(
    ("offset", "message"),
    [
        (-1, "outside"),
        (SMALL - PARAMETER_COUNT + 1, "outside"),
        (SMALL, "outside"),
        (1.0, "must be an integer"),
        ("3", "must be an integer"),
        (True, "must be an integer"),
        (None, "must be an integer"),
    ],
)
def test_bad_offset_is_a_clear_error(table: NoiseTable, offset: object, message: str) -> None:
    with pytest.raises(OffsetError, match=message):
        table.perturbation(offset)


def test_perturbations_stack_the_slices(table: NoiseTable) -> None:
    offsets = np.array([5, 0, table.max_offset, 5, 1234])
    stacked = table.perturbations(offsets)
    assert stacked.shape == (5, PARAMETER_COUNT)
    assert stacked.dtype == np.float32
    assert np.array_equal(stacked, np.stack([table.perturbation(int(o)) for o in offsets]))


@pytest.mark.parametrize(
    ("offsets", "message"),
    [
        ([3, -2, 4], "offset -2 at position 1 is outside"),
        ([0, SMALL], f"offset {SMALL} at position 1 is outside"),
        ([0.0, 1.0], "must be integers"),
        ([[0, 1]], "1-D"),
    ],
)
def test_bad_offsets_name_the_problem(table: NoiseTable, offsets: list, message: str) -> None:
    with pytest.raises(OffsetError, match=message):
        table.perturbations(np.array(offsets))


def test_checksum_mismatch_is_an_error(table: NoiseTable) -> None:
    table.verify(table.checksum)
    with pytest.raises(NoiseTableError, match="noise table mismatch"):
        table.verify("0" * 64)


@pytest.mark.parametrize(
    ("seed", "size"), [(-1, SMALL), (2**64, SMALL), (True, SMALL), (1, PARAMETER_COUNT - 1), (1, 2.0**18)]
)
def test_bad_definition_is_rejected(tmp_path: Path, seed: object, size: object) -> None:
    with pytest.raises(NoiseTableError):
        NoiseTable.open(seed, size, tmp_path)


def test_offsets_are_uniform_over_the_valid_range() -> None:
    size = PARAMETER_COUNT + 9
    offsets = draw_offsets(StableRandom(3), 5000, size)
    assert offsets.dtype == np.int64
    counts = np.bincount(offsets, minlength=10)
    assert counts.size == 10, "an offset beyond size - 2804 was drawn"
    assert counts.min() > 400 and counts.max() < 600


def test_offsets_are_deterministic_and_match_integer_draws() -> None:
    first = draw_offsets(StableRandom(8), 256, SMALL)
    assert np.array_equal(first, draw_offsets(StableRandom(8), 256, SMALL))
    assert not np.array_equal(first, draw_offsets(StableRandom(9), 256, SMALL))
    rng = StableRandom(8)
    assert first.tolist() == [rng.integers(0, SMALL - PARAMETER_COUNT + 1) for _ in range(256)]


def test_offsets_continue_the_generator_stream() -> None:
    rng = StableRandom(8)
    first, second = draw_offsets(rng, 10, SMALL), draw_offsets(rng, 10, SMALL)
    assert np.array_equal(np.concatenate([first, second]), draw_offsets(StableRandom(8), 20, SMALL))


def test_the_cache_files_name_and_layout(tmp_path: Path) -> None:
    """Format version 1: a 4096-byte header (magic, version, chunk, seed, size, sha256), then the values."""
    table = NoiseTable.open(SEED, SMALL, tmp_path)
    path = cache_path(SEED, SMALL, tmp_path)
    assert path == tmp_path / f"noise-v1-seed{SEED}-size{SMALL}.bin"
    raw = path.read_bytes()
    assert len(raw) == 4096 + 4 * SMALL
    magic, version, chunk, seed, size, digest = struct.unpack_from("<8sIIQQ32s", raw)
    assert (magic, version, chunk, seed, size) == (b"POETNOIS", 1, CHUNK, SEED, SMALL)
    assert raw[struct.calcsize("<8sIIQQ32s") : 4096] == bytes(4096 - struct.calcsize("<8sIIQQ32s"))
    assert raw[4096:] == table.values.astype("<f4").tobytes()
    assert digest == hashlib.sha256(raw[4096:]).digest()


def test_the_definitions_limits(tmp_path: Path) -> None:
    assert DEFAULT_SIZE == 2**25  # the paper's table of runs that do not choose one
    assert NoiseTable.open(2**64 - 1, PARAMETER_COUNT, tmp_path).size == PARAMETER_COUNT  # the largest seed
    with pytest.raises(NoiseTableError, match=r"size must be in \[\d+, 2\*\*31\], got 2147483649"):
        NoiseTable.open(1, 2**31 + 1, tmp_path)
    _check_definition(0, 2**31)  # the largest size is valid (8 GiB: not built here)


def test_bad_offset_counts_and_sizes_are_refused_before_drawing() -> None:
    rng = StableRandom(8)
    for count in (-1, True, 2.0):
        with pytest.raises(ValueError, match="offset count must be a non-negative integer"):
            draw_offsets(rng, count, SMALL)  # type: ignore[arg-type]
    for size in (PARAMETER_COUNT - 1, True, float(SMALL)):
        with pytest.raises(
            NoiseTableError, match=f"noise table size must be an integer >= {PARAMETER_COUNT}"
        ):
            draw_offsets(rng, 4, size)  # type: ignore[arg-type]
    assert rng.get_state() == StableRandom(8).get_state()
    assert draw_offsets(rng, 0, PARAMETER_COUNT).tolist() == []
    assert draw_offsets(rng, 3, PARAMETER_COUNT).tolist() == [0, 0, 0]  # one valid offset


def test_a_cache_directory_is_made_with_its_parents_and_shared(tmp_path: Path) -> None:
    directory = tmp_path / "not" / "there"
    NoiseTable.open(1, PARAMETER_COUNT, directory)
    NoiseTable.open(2, PARAMETER_COUNT, directory)  # a second table beside the first
    assert sorted(path.name for path in directory.glob("*.bin")) == [
        f"noise-v1-seed1-size{PARAMETER_COUNT}.bin",
        f"noise-v1-seed2-size{PARAMETER_COUNT}.bin",
    ]
