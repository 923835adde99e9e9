"""Mutation testing of the critical modules: one small change at a time, then their fast tests.

Each mutant is one change to one module's syntax tree (a comparison, an arithmetic or
boolean operator, a ``not`` or a unary minus dropped, a number moved by one, a boolean
flipped), written into a private copy of the tree (``mutants/w<N>/``); the module's
tests then run there with ``pytest -x``. A mutant is *killed* when they fail (or the
module no longer imports), *survives* when they pass, *times out* past three times
the module's baseline. Before its mutants, each module's unmutated text, rewritten the
same way (``ast.unparse``), must pass its tests, or the module is not scored.

    python tools/mutate.py                      # every mutant of every critical module
    python tools/mutate.py --module protocol/stable_random.py
    python tools/mutate.py --sample 40          # a deterministic sample: 40 a module
    python tools/mutate.py --list               # the mutants, without running anything

Results go to ``mutants/results.json`` (the survivors with their line and change) and a
table on stdout. See README, Development.
"""

from __future__ import annotations

import argparse
import ast
import copy
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Each critical module and the fast, in-process tests that cover it, most direct first
# (``-x`` stops at the first failure, so a mutant that the first file kills costs little).
# The whole-run tests that start coordinator and worker processes are left out: too slow
# for one run a mutant, and what they cover runs in other processes anyway.
TARGETS: dict[str, list[str]] = {
    "coordinator/algorithm/poet.py": ["tests/test_poet_decisions.py", "tests/test_poet_loop.py"],
    "coordinator/algorithm/environments.py": [
        "tests/test_environments.py",
        "tests/test_golden.py",
        "tests/test_poet_decisions.py",
    ],
    "coordinator/algorithm/es.py": ["tests/test_es.py", "tests/test_golden.py", "tests/test_poet_loop.py"],
    "coordinator/service/scheduler.py": ["tests/test_scheduler.py", "tests/test_es.py"],
    "protocol/messages.py": ["tests/test_messages.py", "tests/test_es.py", "tests/test_scheduler.py"],
    "protocol/stable_random.py": [
        "tests/test_environments.py",
        "tests/test_es.py",
        "tests/test_golden.py",
        "tests/test_poet_decisions.py",
    ],
    "protocol/noise_table.py": ["tests/test_noise_table.py", "tests/test_golden.py", "tests/test_es.py"],
}

COMPARE_SWAPS = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
}
BINOP_SWAPS = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.FloorDiv: ast.Mult,
    ast.Mod: ast.FloorDiv,
    ast.Pow: ast.Mult,
    ast.LShift: ast.RShift,
    ast.RShift: ast.LShift,
    ast.BitAnd: ast.BitOr,
    ast.BitOr: ast.BitAnd,
    ast.BitXor: ast.BitOr,
}


@dataclass
class Mutant:
    module: str
    index: int
    line: int
    kind: str
    before: str
    after: str


def _skipped_nodes(tree: ast.AST) -> set[int]:
    """Nodes never mutated: annotations (not evaluated here), docstrings, f-string parts."""
    skip: set[int] = set()

    def mark(node: ast.AST | None) -> None:
        if node is not None:
            skip.update(id(n) for n in ast.walk(node))

    for node in ast.walk(tree):
        if isinstance(node, ast.arg):
            mark(node.annotation)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            mark(node.returns)
        elif isinstance(node, ast.AnnAssign):
            mark(node.annotation)
        elif isinstance(node, ast.JoinedStr):
            mark(node)
    return skip


def _variants(node: ast.AST) -> list[tuple[str, ast.AST]]:
    """The mutations of one node, each as (kind, a mutated copy of the node)."""
    out: list[tuple[str, ast.AST]] = []
    if isinstance(node, ast.Compare):
        for i, op in enumerate(node.ops):
            swap = COMPARE_SWAPS.get(type(op))
            if swap is not None:
                new = copy.deepcopy(node)
                new.ops[i] = swap()
                out.append(("compare", new))
    elif isinstance(node, ast.BinOp | ast.AugAssign):
        sides = (node.left, node.right) if isinstance(node, ast.BinOp) else ()
        text = (ast.JoinedStr, ast.Constant)
        strings = any(
            isinstance(side, text) and not isinstance(getattr(side, "value", ""), int | float)
            for side in sides
        )
        swap = BINOP_SWAPS.get(type(node.op))
        if swap is not None and not strings:
            new = copy.deepcopy(node)
            new.op = swap()
            out.append(("operator", new))
    elif isinstance(node, ast.BoolOp):
        new = copy.deepcopy(node)
        new.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        out.append(("boolean", new))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not | ast.USub):
        out.append(("unary dropped", copy.deepcopy(node.operand)))
    elif isinstance(node, ast.Constant):
        value = node.value
        if isinstance(value, bool):
            out.append(("constant", ast.Constant(not value)))
        elif isinstance(value, int):
            out.append(("constant", ast.Constant(value + 1)))
        elif isinstance(value, float) and value + 1.0 != value:  # 2.0**53 + 1.0 is 2.0**53: no mutant
            out.append(("constant", ast.Constant(value + 1.0)))
    return out


class _Replace(ast.NodeTransformer):
    def __init__(self, target: ast.AST, replacement: ast.AST):
        self.target, self.replacement = target, replacement

    def visit(self, node: ast.AST) -> ast.AST:
        if node is self.target:
            return ast.copy_location(self.replacement, node)
        return self.generic_visit(node)


def _sites(source: str) -> tuple[ast.Module, list[tuple[ast.AST, str, ast.AST]]]:
    tree = ast.parse(source)
    skip = _skipped_nodes(tree)
    no_mutate = {n for n, text in enumerate(source.splitlines(), 1) if "pragma: no mutate" in text}
    sites = []
    for node in ast.walk(tree):
        if id(node) in skip or getattr(node, "lineno", None) in no_mutate:
            continue
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            continue  # docstrings
        for kind, new in _variants(node):
            sites.append((node, kind, new))
    return tree, sites


def mutants_of(module: str) -> list[Mutant]:
    source = (ROOT / module).read_text()
    _, sites = _sites(source)
    return [
        Mutant(module, i, node.lineno, kind, ast.unparse(node), ast.unparse(new))
        for i, (node, kind, new) in enumerate(sites)
    ]


def mutated_source(module: str, index: int) -> str:
    """The module's text with mutant ``index`` applied (``-1``: unmutated, rewritten the same way)."""
    tree, sites = _sites((ROOT / module).read_text())
    if index >= 0:
        node, _, new = sites[index]
        tree = _Replace(node, new).visit(tree)
        ast.fix_missing_locations(tree)
    return ast.unparse(tree) + "\n"


def _copy_tree(dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("protocol", "coordinator", "worker", "analysis", "benchmarks", "tests"):
        shutil.copytree(ROOT / name, dest / name, ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", dest / "pyproject.toml")


def _run_tests(workdir: Path, tests: list[str], timeout: float) -> tuple[str, float]:
    env = dict(os.environ, PYTHONPATH=str(workdir), PYTHONDONTWRITEBYTECODE="1")
    command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    start = time.monotonic()
    try:
        done = subprocess.run(command, cwd=workdir, env=env, capture_output=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - start
    elapsed = time.monotonic() - start
    if done.returncode == 0:
        return "survived", elapsed
    if done.returncode == 5:
        return "no tests", elapsed
    return "killed", elapsed


def sample(mutants: list[Mutant], size: int) -> list[Mutant]:
    """A deterministic sample: the ``size`` mutants whose sha256 of ``module:index`` sorts first."""
    ranked = sorted(mutants, key=lambda m: hashlib.sha256(f"{m.module}:{m.index}".encode()).hexdigest())
    return sorted(ranked[:size], key=lambda m: m.index)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--module", action="append", choices=sorted(TARGETS), help="only this module")
    parser.add_argument("--sample", type=int, default=0, help="at most this many mutants a module")
    parser.add_argument("--jobs", type=int, default=2, help="mutants run at once")
    parser.add_argument(
        "--survivors-of",
        type=Path,
        help="run only the survivors in this results file (after new tests); scores combine with it",
    )
    parser.add_argument("--list", action="store_true", help="list the mutants and stop")
    parser.add_argument(
        "--out", type=Path, default=ROOT / "mutants" / "results.json", help="results (copies beside it)"
    )
    args = parser.parse_args()
    previous = json.loads(args.survivors_of.read_text()) if args.survivors_of else {}
    modules = args.module or ([m for m in previous if "run" in previous[m]] if previous else list(TARGETS))

    plan: dict[str, list[Mutant]] = {}
    for module in modules:
        found = mutants_of(module)
        plan[module] = sample(found, args.sample) if args.sample else found
        if previous:
            # By what they change, not by number: a new skip in this script renumbers the rest.
            again = {(m["line"], m["kind"], m["before"], m["after"]) for m in previous[module]["survivors"]}
            plan[module] = [m for m in found if (m.line, m.kind, m.before, m.after) in again]
        print(f"{module}: {len(found)} mutants, running {len(plan[module])}", flush=True)
    if args.list:
        for module in modules:
            for m in plan[module]:
                print(f"{m.module}:{m.line} #{m.index} {m.kind}: {m.before!r} -> {m.after!r}")
        return 0

    workdirs = [args.out.parent / f"w{n}" for n in range(args.jobs)]  # private copies of the tree
    for workdir in workdirs:
        _copy_tree(workdir)
    free = list(workdirs)

    results: dict[str, dict] = {}
    for module in modules:
        tests = TARGETS[module]
        base = workdirs[0]
        (base / module).write_text(mutated_source(module, -1))
        outcome, baseline = _run_tests(base, tests, timeout=600)
        (base / module).write_text((ROOT / module).read_text())
        if outcome != "survived":
            print(f"{module}: its tests fail unmutated ({outcome}); not scored", flush=True)
            results[module] = {"baseline": outcome}
            continue
        timeout = 3 * baseline + 10
        print(f"{module}: baseline {baseline:.1f} s, timeout {timeout:.0f} s", flush=True)

        def one(m: Mutant, tests: list[str] = tests, timeout: float = timeout) -> tuple[Mutant, str, float]:
            workdir = free.pop()
            try:
                (workdir / m.module).write_text(mutated_source(m.module, m.index))
                outcome, elapsed = _run_tests(workdir, tests, timeout)
            finally:
                (workdir / m.module).write_text((ROOT / m.module).read_text())
                free.append(workdir)
            return m, outcome, elapsed

        counts = {"killed": 0, "survived": 0, "timeout": 0, "no tests": 0}
        survivors = []
        start = time.monotonic()
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for m, outcome, _ in pool.map(one, plan[module]):
                counts[outcome] += 1
                if outcome == "survived":
                    survivors.append(asdict(m))
                    print(f"  survived {m.module}:{m.line} #{m.index} {m.kind}: {m.before} -> {m.after}")
        total = len(plan[module])
        if previous:
            # The earlier run's killed and timed-out mutants stand (tests were only added); every
            # mutant with a survivor's line and change ran again (a line may hold a few alike), so
            # what survives now is what survives, and the rest of the earlier run is detected.
            before = previous[module]
            total = before["run"]
            counts = {
                "killed": total - before["timeout"] - counts["survived"],
                "survived": counts["survived"],
                "timeout": before["timeout"],
                "no tests": counts["no tests"],
            }
        score = (counts["killed"] + counts["timeout"]) / total if total else 1.0
        results[module] = {
            "mutants": len(mutants_of(module)),
            "run": total,
            "sampled": bool(args.sample) or bool(previous and previous[module]["sampled"]),
            **counts,
            "score": round(score, 4),
            "seconds": round(time.monotonic() - start, 1),
            "tests": tests,
            "survivors": survivors,
        }
        print(f"{module}: {counts} score {score:.1%}", flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")

    print(f"\n{'module':36} {'mutants':>7} {'run':>5} {'killed':>6} {'surv.':>5} {'t/o':>4} {'score':>6}")
    for module, r in results.items():
        if "run" in r:
            print(
                f"{module:36} {r['mutants']:7} {r['run']:5} {r['killed']:6} {r['survived']:5}"
                f" {r['timeout']:4} {r['score']:6.1%}"
            )
        else:
            print(f"{module:36} not scored: its tests fail unmutated")
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
