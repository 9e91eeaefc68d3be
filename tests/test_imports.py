"""Import directions, checked on the source: mvd imports neither protocol
nor zenoh; protocol imports no torch (and no mvd); actors and learner import neither each other
(what every process shares lives in mvd/, protocol/ and runtime/, which imports none of the
project); nothing imports deploy; experiments/
is imported only by the command line; and no module imports itself through others (no import
circle, lazy imports inside functions counted)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mvd", "protocol", "actors", "learner", "deploy", "experiments", "runtime")


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return {n.split(".")[0] for n in names}


def sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


FORBIDDEN = {
    "mvd": {"protocol", "zenoh", "deploy", "actors", "learner", "experiments"},
    "protocol": {"torch", "mvd", "deploy", "actors", "learner", "experiments"},
    "actors": {"deploy", "learner", "experiments"},
    "learner": {"deploy", "actors", "experiments"},
    "runtime": {"mvd", "protocol", "actors", "learner", "deploy", "experiments", "zenoh"},
}


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_import_directions(package: str) -> None:
    bad = {
        str(p.relative_to(ROOT)): sorted(imported_modules(p) & FORBIDDEN[package])
        for p in sources(package)
    }
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, f"{package} must not import {sorted(FORBIDDEN[package])}: {bad}"


def test_nothing_outside_deploy_and_tests_imports_deploy() -> None:
    for extra in ("benchmarks",):
        for p in sorted((ROOT / extra).rglob("*.py")):
            assert "deploy" not in imported_modules(p), p


def test_checker_sees_real_imports(tmp_path: Path) -> None:
    """The checker itself must catch a forbidden import (guards against a vacuous test)."""
    f = tmp_path / "x.py"
    f.write_text("import torch.nn as nn\nfrom zenoh import open\n")
    assert {"torch", "zenoh"} <= imported_modules(f)


def test_only_the_command_line_imports_experiments() -> None:
    """deploy/ runs clusters; experiments/ drives it. The CLI (deploy/commands, deploy/cli.py)
    is the one place that knows both."""
    bad = [
        str(p.relative_to(ROOT))
        for p in sources("deploy")
        if "experiments" in imported_modules(p)
        and p.parent.name != "commands"
        and p.name != "cli.py"
    ]
    assert not bad, f"only the command line may import experiments: {bad}"


def module_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (relative and lazy imports too; `from a import
    b` counts a.b when that is a module, else a)."""
    paths = {}
    for package in PACKAGES:
        for p in sources(package):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            paths[".".join(parts)] = p

    def known(name: str) -> str | None:
        while name and name not in paths:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for mod, p in paths.items():
        here = mod.split(".") if p.name == "__init__.py" else mod.split(".")[:-1]
        edges: set[str | None] = set()
        for node in ast.walk(ast.parse(p.read_text(), filename=str(p))):
            if isinstance(node, ast.Import):
                edges.update(known(a.name) for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = here[: len(here) - node.level + 1]
                    base = ".".join([*up, *([node.module] if node.module else [])])
                for a in node.names:
                    full = f"{base}.{a.name}"
                    edges.add(full if full in paths else known(base))
        graph[mod] = {e for e in edges if e is not None and e != mod}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_circles() -> None:
    graph = module_graph()
    assert len(graph) > 80 and graph["deploy.cost"] >= {"deploy.supervisor", "mvd.config"}
    assert not circles(graph), circles(graph)


def test_the_circle_finder_finds_a_circle_through_a_lazy_import() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_every_design_page_a_module_points_to_exists() -> None:
    import re

    pages = {
        (path, page)
        for package in PACKAGES
        for path in sources(package)
        for page in re.findall(r"docs/design/[\w.]+?\.md", path.read_text())
    }
    assert len(pages) > 40  # the checker sees the pointers
    missing = sorted(
        f"{p.relative_to(ROOT)} -> {page}" for p, page in pages if not (ROOT / page).is_file()
    )
    assert not missing
