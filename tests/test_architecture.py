"""The package's shape: public names across packages, no import cycles, small modules.

Read from the source with ``ast`` (nothing is imported): module-level imports only, so imports inside
functions (lazy ones) and under ``if TYPE_CHECKING:`` do not count.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "gpa_adapt"
MAX_LINES = 400
LONG_REASON = "Why this module is long:"


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def package_of(name: str) -> str:
    """``gpa_adapt.losses.composite`` -> ``gpa_adapt.losses``; top-level modules are their own package."""
    parts = name.split(".")
    path = MODULES[name]
    if path.name == "__init__.py":
        return name
    return ".".join(parts[:-1]) if len(parts) > 2 else name


def module_level_imports(path: Path) -> list[ast.ImportFrom | ast.Import]:
    tree = ast.parse(path.read_text())
    found = []
    for node in tree.body:
        guarded = isinstance(node, ast.If) and "TYPE_CHECKING" not in ast.unparse(node.test)
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append(node)
        elif guarded or isinstance(node, ast.Try):
            found.extend(n for n in node.body if isinstance(n, ast.Import | ast.ImportFrom))
    return found


def internal_targets(node: ast.ImportFrom | ast.Import) -> list[tuple[str, str | None]]:
    """``(module, imported name or None)`` pairs of gpa_adapt modules an import statement loads."""
    if isinstance(node, ast.Import):
        return [(a.name, None) for a in node.names if a.name.startswith("gpa_adapt")]
    if not node.module or not node.module.startswith("gpa_adapt") or node.level:
        return []
    out = []
    for alias in node.names:
        sub = f"{node.module}.{alias.name}"
        out.append((sub, None) if sub in MODULES else (node.module, alias.name))
    return out


def test_no_private_names_across_packages():
    offenders = []
    for name, path in MODULES.items():
        for node in all_imports(path):
            for target, imported in internal_targets(node):
                private = imported and imported.startswith("_") and not imported.startswith("__")
                if private and package_of(target) != package_of(name):
                    offenders.append(f"{name}: from {target} import {imported}")
    assert not offenders, offenders


def all_imports(path: Path) -> list[ast.ImportFrom | ast.Import]:
    """Every import statement of a module, lazy ones inside functions included."""
    return [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Import | ast.ImportFrom)]


def import_cycles(imports_of) -> list[list[str]]:
    graph = {}
    for name, path in MODULES.items():
        targets = {t for node in imports_of(path) for t, _ in internal_targets(node)}
        graph[name] = sorted((targets & set(MODULES)) - {name})
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                cycles.append([*stack[stack.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in graph:
        if node not in state:
            visit(node)
    return cycles


def test_no_import_cycles():
    assert not import_cycles(module_level_imports)


def test_no_import_cycles_through_lazy_imports():
    """A function-level import only defers a cycle (adapt.export <-> adapt.module was one): none either."""
    assert not import_cycles(all_imports)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_long_modules_say_why(name):
    path = MODULES[name]
    lines = len(path.read_text().splitlines())
    if lines > MAX_LINES:
        docstring = ast.get_docstring(ast.parse(path.read_text())) or ""
        assert LONG_REASON in docstring, f"{name}: {lines} lines, and its docstring does not say why"
