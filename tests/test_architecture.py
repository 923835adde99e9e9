"""The packages' import rules: the contract in ``protocol/`` is all that worker and coordinator share.

Read from the source's syntax trees, so an import inside a function counts as much
as one at the top of a module.  Inside ``worker/`` the rooms are layered: physics
below the environments, those below the rollouts, and the network program on top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# package (a folder under the root) -> the top-level packages and rooms it may not import
FORBIDDEN = {
    "protocol": ("worker", "coordinator", "analysis"),
    "worker": ("coordinator", "analysis"),
    "coordinator": ("worker", "analysis"),
    "worker/physics": ("worker.environment", "worker.rollouts", "worker.client", "worker.cli"),
    "worker/environment": ("worker.rollouts", "worker.client", "worker.cli"),
    "worker/rollouts": ("worker.client", "worker.cli"),
}


def imported_modules(source: Path) -> set[str]:
    """Every module ``source`` imports (absolute names; the project has no relative imports)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source.read_text(), filename=str(source))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{source}: relative import"
            names.add(node.module or "")
    return names


def breaks(module: str, forbidden: tuple[str, ...]) -> bool:
    return any(module == name or module.startswith(name + ".") for name in forbidden)


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_what_it_may(package: str) -> None:
    sources = sorted((ROOT / package).rglob("*.py"))
    assert sources, f"{package}: no modules found"
    wrong = [
        f"{source.relative_to(ROOT)} imports {module}"
        for source in sources
        for module in sorted(imported_modules(source))
        if breaks(module, FORBIDDEN[package])
    ]
    assert not wrong, "\n".join(wrong)


def test_the_rule_sees_an_import_inside_a_function(tmp_path: Path) -> None:
    source = tmp_path / "late.py"
    source.write_text("def f():\n    from coordinator.storage import RunStore\n    import worker.cli\n")
    assert imported_modules(source) == {"coordinator.storage", "worker.cli"}
    assert breaks("worker.cli", FORBIDDEN["worker/rollouts"])
    assert not breaks("worker.client_side", ("worker.client",))


@pytest.mark.parametrize("package", ["protocol", "worker", "coordinator", "analysis", "benchmarks"])
def test_every_folder_of_modules_is_a_regular_package(package: str) -> None:
    """A folder without ``__init__.py`` still imports (a namespace package), but unnoticed."""
    folders = {source.parent.relative_to(ROOT) for source in (ROOT / package).rglob("*.py")}
    bare = sorted(str(folder) for folder in folders if not (ROOT / folder / "__init__.py").is_file())
    assert not bare, f"folders of modules without __init__.py: {bare}"
