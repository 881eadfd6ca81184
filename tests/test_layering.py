"""docs/architecture.md §1: imports only go down the layers. A violation here is a design bug, not style."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "pipeline": {"comms", "firmware_host", "sim", "models"},
    "comms": {"firmware_host", "sim", "models"},
    "sim": {"comms", "firmware_host"},
    "models": {"comms", "firmware_host"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_lower_layers(package: str) -> None:
    files = sorted((REPO / package).rglob("*.py"))
    assert files, f"{package}/ has no Python files"
    offenders = {str(f.relative_to(REPO)): sorted(imported_packages(f) & FORBIDDEN[package])
                 for f in files}
    offenders = {f: bad for f, bad in offenders.items() if bad}
    assert not offenders, f"upper-layer imports: {offenders}"


def test_checker_sees_a_violation(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import os\nfrom comms.zenoh_link import X\nimport firmware_host.cli\n")
    assert imported_packages(bad) >= {"comms", "firmware_host"}
