"""The packages' import rules: the contract in ``protocol/`` is all that worker and coordinator share.

Read from the source's syntax trees, so an import inside a function counts as much
as one at the top of a module.  Each folder of modules has the list of the project's
packages and rooms it may import (its own included); a new folder must be given one.
Inside ``worker/`` the rooms are layered: physics below the environments, those below
the rollouts, and the program (``client``, ``cli``) on top.  Inside ``coordinator/``
the service knows nothing of POET, the algorithm nothing of the experiments nor of the
database (storage imports the algorithm's state types, never the reverse).
"""

from __future__ import annotations

import ast
import fnmatch
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROJECT = ("protocol", "worker", "coordinator", "analysis", "poet_zenoh", "benchmarks", "tests", "tools")
CHECKED = ("protocol", "worker", "coordinator", "analysis", "poet_zenoh")  # the product: what is installed
FROM_THE_CHECKOUT = ("benchmarks", "tools")  # run from a source checkout, never installed
_WORKER_ROOMS = ("worker.physics", "worker.environment", "worker.rollouts")
_READS_BOTH_SIDES = ("protocol", "worker", "coordinator", "analysis")  # the poet command

# folder of modules -> what of the project its modules may import
ALLOWED = {
    "protocol": ("protocol",),
    "worker": ("protocol", "worker"),
    "worker/physics": ("protocol", *_WORKER_ROOMS[:1]),
    "worker/environment": ("protocol", *_WORKER_ROOMS[:2]),
    "worker/rollouts": ("protocol", *_WORKER_ROOMS),
    "coordinator": ("protocol", "coordinator"),
    "coordinator/service": ("protocol", "coordinator.service"),
    # the database stores the algorithm's state and the run's config; the algorithm knows no database
    "coordinator/storage": ("protocol", "coordinator.storage", "coordinator.config", "coordinator.algorithm"),
    "coordinator/algorithm": (
        "protocol",
        "coordinator.algorithm",
        "coordinator.config",
        "coordinator.service",
    ),
    "coordinator/experiments": ("protocol", "coordinator"),
    "analysis": _READS_BOTH_SIDES,
    "analysis/evaluation": _READS_BOTH_SIDES,
    "analysis/paper": _READS_BOTH_SIDES,
    "analysis/report": _READS_BOTH_SIDES,
    "analysis/video": _READS_BOTH_SIDES,
    "poet_zenoh": (*_READS_BOTH_SIDES, "poet_zenoh"),  # the public API: over everything of the product
}


def imported_modules(source: Path) -> set[str]:
    """Every name ``source`` imports, in full: ``from a import b`` gives ``a`` and ``a.b``.

    ``a.b`` may be a module or a name in ``a``; either way a rule on ``a.b`` sees it,
    so ``from worker import rollouts`` counts as importing ``worker.rollouts``.
    """
    names: set[str] = set()
    for node in ast.walk(ast.parse(source.read_text(), filename=str(source))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0 and node.module, f"{source}: relative import"
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == prefix or module.startswith(prefix + ".") for prefix in prefixes)


def allowed(module: str, rule: tuple[str, ...]) -> bool:
    """Whether a module under ``rule`` may import ``module``.

    A parent package imported on the way to an allowed room (``worker`` for
    ``from worker.physics import course``) is allowed; anything else of the project
    must lie in one of the rule's rooms.
    """
    if not within(module, PROJECT):
        return True
    return within(module, rule) or any(room.startswith(module + ".") for room in rule)


def folders_of_modules(package: str) -> list[str]:
    return sorted({str(source.parent.relative_to(ROOT)) for source in (ROOT / package).rglob("*.py")})


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_folder_imports_only_what_it_may(folder: str) -> None:
    sources = sorted((ROOT / folder).glob("*.py"))
    assert sources, f"{folder}: no modules found"
    wrong = [
        f"{source.relative_to(ROOT)} imports {module}"
        for source in sources
        for module in sorted(imported_modules(source))
        if not allowed(module, ALLOWED[folder])
    ]
    assert not wrong, "\n".join(wrong)


def test_tests_import_neither_benchmarks_nor_tools() -> None:
    """Tests import only what is installed: what they share with benchmarks is ``poet_zenoh.testing``."""
    wrong = [
        f"{source.relative_to(ROOT)} imports {module}"
        for source in sorted((ROOT / "tests").rglob("*.py"))
        for module in sorted(imported_modules(source))
        if within(module, FROM_THE_CHECKOUT)
    ]
    assert not wrong, "\n".join(wrong)


def test_only_the_product_is_installed() -> None:
    """pyproject's package patterns, matched as setuptools matches them, take in the product's
    packages (every folder of modules in them) and nothing of benchmarks, tests or tools."""
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    packages = {
        ".".join(init.parent.relative_to(ROOT).parts)
        for top in PROJECT
        for init in (ROOT / top).rglob("__init__.py")
    }
    installed = {name for name in packages if any(fnmatch.fnmatch(name, p) for p in patterns["include"])}
    assert {name.split(".")[0] for name in installed} == set(CHECKED)
    assert installed == {name for name in packages if within(name, CHECKED)}


@pytest.mark.parametrize("package", CHECKED)
def test_every_folder_of_modules_has_a_rule(package: str) -> None:
    missing = [folder for folder in folders_of_modules(package) if folder not in ALLOWED]
    assert not missing, f"give these folders their import rule in ALLOWED: {missing}"


def test_the_rules_see_every_form_of_import(tmp_path: Path) -> None:
    source = tmp_path / "late.py"
    source.write_text("import worker.cli\n\ndef f():\n    from worker import rollouts\n")
    assert imported_modules(source) == {"worker.cli", "worker", "worker.rollouts"}
    physics = ALLOWED["worker/physics"]
    assert not allowed("worker.rollouts", physics) and not allowed("worker.cli", physics)
    assert allowed("worker", physics) and allowed("numpy", physics)
    assert not allowed("worker.physics_extra", ("worker.physics",))


@pytest.mark.parametrize("package", [*CHECKED, "benchmarks"])
def test_every_folder_of_modules_is_a_regular_package(package: str) -> None:
    """A folder without ``__init__.py`` still imports (a namespace package), but unnoticed."""
    bare = [folder for folder in folders_of_modules(package) if not (ROOT / folder / "__init__.py").is_file()]
    assert not bare, f"folders of modules without __init__.py: {bare}"


def test_the_readme_layout_names_every_folder_of_modules() -> None:
    """README's Layout is where a newcomer looks for the room of a change: it must list them all."""
    readme = (ROOT / "README.md").read_text()
    layout = readme.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    unnamed = [
        folder
        for package in CHECKED
        for folder in folders_of_modules(package)
        if f"`{folder}/`" not in layout
    ]
    assert not unnamed, f"README's Layout does not name: {unnamed}"
