"""The package layout holds: dependencies point one way (cli -> pipelines -> craft_model,
craft_data; the two lower packages never import each other), and no module of ``pipelines``
imports itself back through others (function-level imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("craft_data", "craft_model", "pipelines", "cli")
# what each package may import of the others
ALLOWED = {"craft_data": set(), "craft_model": set(),
           "pipelines": {"craft_data", "craft_model"},
           "cli": {"pipelines", "craft_data", "craft_model"}}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_imports(path: Path) -> set[str]:
    """The project modules ``path`` imports anywhere in it (``from a.b import c`` counts as
    ``a.b``, and as ``a.b.c`` where that is a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    return {name for name in found if name.split(".")[0] in PACKAGES}


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = {module_name(p): p for package in PACKAGES for p in (ROOT / package).rglob("*.py")}
    return {name: {m for m in project_imports(path) if m in modules}
            for name, path in modules.items()}


def test_dependencies_point_one_way(graph):
    for module, imported in graph.items():
        package = module.split(".")[0]
        for other in imported:
            target = other.split(".")[0]
            assert target == package or target in ALLOWED[package], (module, other)


def test_no_import_circles_in_pipelines(graph):
    pipelines = {m: {i for i in imported if i.startswith("pipelines.")}
                 for m, imported in graph.items() if m.startswith("pipelines")}

    def reaches(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for nxt in pipelines.get(todo.pop(), ()):
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen

    # a package's __init__ importing its own modules is no circle; none here does
    circles = sorted(m for m in pipelines if m in reaches(m))
    assert circles == []
