"""Import directions, checked on the source: mvd imports neither protocol
nor zenoh; protocol imports no torch (and no mvd); actors and learner import neither each other
(what every process shares lives in mvd/ and protocol/); nothing imports deploy."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mvd", "protocol", "actors", "learner", "deploy")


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
    "mvd": {"protocol", "zenoh", "deploy", "actors", "learner"},
    "protocol": {"torch", "mvd", "deploy", "actors", "learner"},
    "actors": {"deploy", "learner"},
    "learner": {"deploy", "actors"},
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
