"""The public API (``poet_zenoh``) as a user calls it: README's examples, a run stepped and resumed,
the same run as the command line's, and the three points of extension with their examples.

The examples run as README shows them, each in a fresh interpreter, in one scratch folder
(the later ones read what the first one wrote).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from instant_service import InstantService
from small_run import coordinator, digest, finish

import poet_zenoh as poet
from coordinator.algorithm.poet import Poet
from coordinator.storage import RunStore
from poet_zenoh.examples import DirectOnly, MeanDistance, RoughnessLadder, register_examples
from protocol.noise_table import NoiseTable

ROOT = Path(__file__).resolve().parent.parent
MARKER = "<!-- python api example -->"


def readme_examples() -> list[str]:
    section = (ROOT / "README.md").read_text().split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(re.escape(MARKER) + r"\n```python\n(.*?)```", section, re.S)


def test_every_name_in_all_is_there() -> None:
    missing = [name for name in poet.__all__ if not hasattr(poet, name)]
    assert not missing and len(readme_examples()) == 4


def test_readmes_examples_run_as_shown(tmp_path: Path) -> None:
    env = {**os.environ, "POET_CACHE_DIR": str(tmp_path / "cache")}
    for example in readme_examples():
        done = subprocess.run(
            [sys.executable, "-c", example],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert done.returncode == 0, f"{example}\n{done.stderr[-3000:]}"
    assert (tmp_path / "api.sqlite").exists() and (tmp_path / "gaps.sqlite").exists()


def test_a_run_of_the_api_is_the_command_lines_run_and_resumes(tmp_path: Path) -> None:
    """The same config through ``poet-coordinator`` and through ``Run``, stepped in two sittings,
    gives the same state digest: the API is the same loop, its resume exact."""
    cli = coordinator(tmp_path / "cli.sqlite", tmp_path / "cache", "--iterations", "5")
    finish(cli)
    config = RunStore.open(tmp_path / "cli.sqlite", readonly=True).config
    with poet.Run.open(tmp_path / "api.sqlite", config, workers=2, cache_dir=tmp_path / "cache") as run:
        records = [run.step() for _ in range(3)]
    assert [record.iteration for record in records] == [0, 1, 2]
    assert all(isinstance(score, poet.Score) for record in records for score in record.scores)
    with poet.Run.open(tmp_path / "api.sqlite", workers=2, cache_dir=tmp_path / "cache") as run:
        assert run.state.iteration == 3
        run.run(5)
    assert digest(tmp_path / "api.sqlite") == digest(tmp_path / "cli.sqlite")
    with pytest.raises(poet.ConfigError, match="made with another config: --seed"):
        poet.Run.open(tmp_path / "api.sqlite", poet.preset("default", seed=99), workers=1)


def _run_in_process(tmp_path: Path, **settings: object) -> tuple[Poet, InstantService]:
    config = poet.preset(
        "default",
        population=8,
        max_steps=50,
        noise_size=2**18,
        mutate_interval=1,
        transfer_interval=1,
        capacity=3,
        max_children=4,
        repro_threshold=0.0,
        mc_lower=0.0,
        mc_upper=500.0,
        **settings,
    )
    table = NoiseTable.open(config.noise_seed, config.noise_size, tmp_path / "noise")
    store = RunStore.create(tmp_path / "run.sqlite", config)
    service = InstantService()
    loop = Poet(config, store, service, table)  # type: ignore[arg-type]
    loop.run(4)
    store.close()
    return loop, service


def test_each_point_of_extension_is_used_by_name(tmp_path: Path) -> None:
    register_examples()
    loop, _ = _run_in_process(
        tmp_path, terrain="roughness-ladder", novelty="mean-distance", transfer_rule="direct"
    )
    assert isinstance(loop.family, RoughnessLadder) and isinstance(loop.novelty, MeanDistance)
    assert isinstance(loop.transfer_rule, DirectOnly)
    assert all(
        pair.encoding == poet.EnvEncoding(roughness=pair.encoding.roughness) for pair in loop.state.pairs
    )
    with poet.read_run(tmp_path / "run.sqlite") as reader:
        first = [child for child in reader.children() if child.iteration == 1 and child.novelty is not None]
        candidates = reader.candidates()
    assert first and len(loop.state.pairs) > 1
    # Against flat ground alone, the mean roughness distance is the child's own roughness.
    assert all(child.novelty == pytest.approx(child.encoding.roughness) for child in first)
    rounds = [c for c in candidates if c.target_id is not None]
    assert rounds and {c.kind for c in rounds} == {poet.CandidateKind.DIRECT}  # no proposal in a round
    tests = {c.kind for c in candidates if c.child is not None}
    assert tests == set(poet.CandidateKind)  # a child's admission test keeps both


def test_the_examples_compute_what_they_say() -> None:
    ladder, flat = RoughnessLadder(step=0.5), poet.FLAT
    rough = [poet.EnvEncoding(roughness=r) for r in (1.0, 3.0)]
    assert MeanDistance().novelties([poet.EnvEncoding(roughness=2.5)], [flat, *rough]) == [
        (2.5 + 1.5 + 0.5) / 3
    ]
    assert ladder.duplicates([rough[0], poet.EnvEncoding(roughness=2.0), rough[0]], [flat, rough[0]]) == [
        True,
        False,
        True,
    ]


def test_a_name_nobody_registered_is_refused_with_the_names_there_are() -> None:
    with pytest.raises(poet.ConfigError, match="--terrain: 'lava' is not one of .*table1"):
        poet.preset("default", terrain="lava")
