"""Every benchmark runs in its smoke mode and prints one JSON line with its documented keys.

So a benchmark broken by a change elsewhere (a function moved, an argument renamed)
fails here rather than in a reader's hands.  Each runs as ``python -m benchmarks.NAME
--smoke`` (``benchmarks.smoke``: its smallest arguments, seconds) in a subprocess, in a
scratch folder with the source tree on its path, in a process group of its own that is
killed afterwards.  Its documented keys are its module's ``KEYS``, read from the source
without importing it.  No timing thresholds: a smoke run's figures mean nothing, but
every number in the line must be finite.
"""

from __future__ import annotations

import ast
import functools
import json
import math
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.algorithm import phases

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = sorted(
    path.stem
    for path in (ROOT / "benchmarks").glob("*.py")
    if 'if __name__ == "__main__":' in path.read_text()  # the runnable ones, not their helpers
)
SMOKE_TIMEOUT_S = 180  # a smoke run takes seconds; this only stops a hung one


def documented_keys(name: str) -> tuple[str, ...]:
    """The module's ``KEYS``, a literal tuple of dotted paths."""
    tree = ast.parse((ROOT / "benchmarks" / f"{name}.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "KEYS" for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError(f"benchmarks/{name}.py has no KEYS: the keys of the JSON line it prints")


@functools.cache
def smoke_run(name: str, scratch: Path) -> subprocess.CompletedProcess[str]:
    """``python -m benchmarks.NAME --smoke``, once per benchmark; every process it started is killed."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    command = [sys.executable, "-m", f"benchmarks.{name}", "--smoke"]
    proc = subprocess.Popen(
        command,
        cwd=scratch,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=SMOKE_TIMEOUT_S)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # stand-ins, workers: whatever it left behind
        except ProcessLookupError:
            pass
        proc.communicate()
    return subprocess.CompletedProcess(command, proc.returncode, stdout, stderr)


def json_line(name: str, scratch: Path) -> dict:
    run = smoke_run(name, scratch)
    assert run.returncode == 0, f"{name} --smoke failed:\n{run.stderr[-4000:]}"
    lines = run.stdout.splitlines()
    assert len(lines) == 1, f"{name} printed {len(lines)} lines, not one JSON line:\n{run.stdout[-2000:]}"
    return json.loads(lines[0])


def expand(key: str, line: dict) -> list[str]:
    """``{field}`` in a key: one key for each item of the line's list ``field``."""
    match = re.search(r"\{(\w+)\}", key)
    if match is None:
        return [key]
    items = line.get(match[1])
    assert isinstance(items, list) and items, f"{key}: the line has no list {match[1]!r}"
    return [expanded for item in items for expanded in expand(key.replace(match[0], str(item), 1), line)]


def present(node: object, path: list[str]) -> bool:
    """Whether ``path`` is in ``node``; ``*`` is every element of a list or value of an object."""
    if not path:
        return True
    head, *rest = path
    if head == "*":
        children = node if isinstance(node, list) else list(node.values()) if isinstance(node, dict) else []
        return bool(children) and all(present(child, rest) for child in children)
    return isinstance(node, dict) and head in node and present(node[head], rest)


def leaves(node: object, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """The path of every value in the line that is not an object (a list's items are under ``*``)."""
    if isinstance(node, dict):
        return [leaf for key, value in node.items() for leaf in leaves(value, (*path, key))]
    if isinstance(node, list) and any(isinstance(item, dict) for item in node):
        return [leaf for item in node for leaf in leaves(item, (*path, "*"))]
    return [path]


def covered(leaf: tuple[str, ...], keys: list[list[str]]) -> bool:
    """Whether a documented key is this leaf (``*`` in a key matches any name)."""
    return any(
        len(key) == len(leaf) and all(part in ("*", name) for part, name in zip(key, leaf)) for key in keys
    )


def numbers(node: object) -> list[float]:
    if isinstance(node, dict):
        return [number for value in node.values() for number in numbers(value)]
    if isinstance(node, list):
        return [number for item in node for number in numbers(item)]
    return [node] if isinstance(node, int | float) and not isinstance(node, bool) else []


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The smoke runs' working folder (storage_cost writes its databases there)."""
    return tmp_path_factory.mktemp("benchmarks")


def test_the_benchmarks_run_here_are_those_readme_lists() -> None:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("\n## Benchmarks\n", 1)[1].split("\n## ", 1)[0]
    assert set(re.findall(r"python -m benchmarks\.(\w+)", section)) == set(BENCHMARKS)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_smoke_run_prints_its_documented_keys(name: str, scratch: Path) -> None:
    line = json_line(name, scratch)
    keys = [expanded for key in documented_keys(name) for expanded in expand(key, line)]
    missing = [key for key in keys if not present(line, key.split("."))]
    assert not missing, f"{name}: documented keys missing from its line: {missing}"
    split = [key.split(".") for key in keys]
    undocumented = [".".join(leaf) for leaf in leaves(line) if not covered(leaf, split)]
    assert not undocumented, f"{name}: keys its KEYS does not document: {undocumented}"
    values = numbers(line)
    assert values, f"{name}: no figures at all"
    assert all(math.isfinite(value) for value in values), f"{name}: a figure is not finite: {line}"
    if "benchmark" in line:
        assert line["benchmark"] == name


def test_paper_scale_times_every_phase_through_the_loops_hooks(scratch: Path) -> None:
    """Each phase the loop opens got time in every kind of iteration that has it: a hook that
    went missing from ``Poet`` would leave its phase at zero, and the README's figures wrong."""
    loop = json_line("paper_scale", scratch)["loop"]
    for kind, figures in loop.items():
        for phase in phases.PHASES:
            if phase == phases.NOVELTY and kind != "reproduction":
                assert figures[f"{phase}_wall_s"] == 0, f"{kind}: novelty outside a reproduction"
            else:
                assert figures[f"{phase}_wall_s"] > 0, f"{kind}: no time in {phase}"


class _Clock:
    """A CPU and a wall clock that move only when told."""

    def __init__(self) -> None:
        self.cpu = self.wall = 0.0

    def advance(self, cpu: float, wall: float) -> None:
        self.cpu += cpu
        self.wall += wall


def test_phase_times_count_each_second_in_the_innermost_phase(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(phases.time, "thread_time", lambda: clock.cpu)
    monkeypatch.setattr(phases.time, "perf_counter", lambda: clock.wall)
    times = phases.PhaseTimes()
    clock.advance(5.0, 5.0)  # outside any phase: nobody's
    with times.phase(phases.PLANNING):
        clock.advance(1.0, 2.0)
        with times.phase(phases.WAITING):
            clock.advance(0.5, 10.0)
        clock.advance(0.25, 0.25)
    with times.phase(phases.PLANNING):
        clock.advance(1.0, 1.0)
    assert dict(times.cpu) == {phases.PLANNING: 2.25, phases.WAITING: 0.5}
    assert dict(times.wall) == {phases.PLANNING: 3.25, phases.WAITING: 10.0}
    times.reset()
    assert not times.cpu and not times.wall


def test_no_phases_costs_one_shared_null_context() -> None:
    with phases.NO_PHASES.phase(phases.COMMIT) as value:
        assert value is None
    assert phases.NO_PHASES.phase(phases.COMMIT) is phases.NO_PHASES.phase(phases.PLANNING)
