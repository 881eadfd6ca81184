"""docs/architecture.md §1: imports only go down the layers. A violation here is a design bug, not style."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# package -> the packages of ours it must not import
FORBIDDEN = {
    "pipeline": {"storage", "comms", "firmware_host", "sim", "models"},
    "storage": {"comms", "firmware_host", "sim", "models"},
    "comms": {"firmware_host", "sim", "models"},
    "sim": {"comms", "firmware_host"},
    "models": {"comms", "firmware_host"},
}
# rooms inside a package: folder -> the modules of ours it must not import
FORBIDDEN_ROOMS = {
    "firmware_host/unit": {"firmware_host.commands", "firmware_host.cli", "firmware_host.demo", "sim"},
}


def imported_modules(path: Path, package: str = "") -> set[str]:
    """Every module ``path`` imports, absolute; relative imports resolved against ``package``
    (the dotted package the file sits in)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".") if package else []
                base = parts[:len(parts) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return {n for n in names if n}


def imported_packages(path: Path, package: str = "") -> set[str]:
    return {name.split(".")[0] for name in imported_modules(path, package)}


def package_of(path: Path) -> str:
    return ".".join(path.relative_to(REPO).parent.parts)


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_lower_layers(package: str) -> None:
    files = sorted((REPO / package).rglob("*.py"))
    assert files, f"{package}/ has no Python files"
    offenders = {str(f.relative_to(REPO)): sorted(imported_packages(f, package_of(f)) & FORBIDDEN[package])
                 for f in files}
    offenders = {f: bad for f, bad in offenders.items() if bad}
    assert not offenders, f"upper-layer imports: {offenders}"


@pytest.mark.parametrize("room", sorted(FORBIDDEN_ROOMS))
def test_room_imports_nothing_above_it(room: str) -> None:
    files = sorted((REPO / room).rglob("*.py"))
    assert files, f"{room}/ has no Python files"
    offenders = {}
    for f in files:
        bad = sorted(m for m in imported_modules(f, package_of(f))
                     if any(m == b or m.startswith(b + ".") for b in FORBIDDEN_ROOMS[room]))
        if bad:
            offenders[str(f.relative_to(REPO))] = bad
    assert not offenders, f"upward imports out of {room}/: {offenders}"


def test_checker_sees_a_violation(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import os\nfrom comms.zenoh_link import X\nimport firmware_host.cli\n"
                   "from storage.recording import Recording\n")
    assert imported_packages(bad) >= {"comms", "firmware_host", "storage"}
    assert imported_packages(bad) & FORBIDDEN["pipeline"] == {"comms", "firmware_host", "storage"}
    up = tmp_path / "up.py"
    up.write_text("from ...commands import replay\nfrom ...commands.eval import score_run\nfrom . import base\n"
                  "from ..daemon import Daemon\n")
    mods = imported_modules(up, "firmware_host.unit.sources")
    assert {"firmware_host.commands.replay", "firmware_host.commands.eval", "firmware_host.unit.sources.base",
            "firmware_host.unit.daemon.Daemon"} <= mods
    assert any(m.startswith("firmware_host.commands") for m in mods)
