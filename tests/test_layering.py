"""The layering docs/architecture.md draws, checked on the imports themselves: the core imports no I/O and nothing
above it, adapters import only the core (and each other), and the drone's package never imports the simulation."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imports(path: Path) -> set[str]:
    """Every module the file imports, relative imports resolved to absolute names (`from ..adapters import x` in
    companion/core/a.py is companion.adapters)."""
    out: set[str] = set()
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else ()
            out.add(".".join([*base, *([node.module] if node.module else [])]))
    return out


def files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


# time too: the core is handed the time (monotonic, by its caller), it never reads a clock
IO_MODULES = (
    "asyncio", "socket", "mavsdk", "aiomqtt", "pymavlink", "threading", "subprocess", "paho", "os", "io", "pathlib",
    "time", "logging", "select", "multiprocessing", "concurrent", "shutil", "tempfile", "sys", "signal", "urllib",
)  # fmt: skip


def test_relative_imports_are_resolved() -> None:
    got = imports(ROOT / "companion" / "core" / "svt_plus.py")
    assert "companion.core.tracker" in got and "companion.core" not in got


@pytest.mark.parametrize("path", files("companion/core"), ids=lambda p: p.name)
def test_the_core_imports_no_io_and_nothing_above_it(path: Path) -> None:
    bad = {
        m
        for m in imports(path)
        if m.split(".")[0] in IO_MODULES or (m.startswith("companion.") and not m.startswith("companion.core"))
    }
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("path", files("companion/adapters"), ids=lambda p: p.name)
def test_adapters_import_only_the_core_and_each_other(path: Path) -> None:
    bad = {
        m
        for m in imports(path)
        if m.startswith("companion") and not m.startswith(("companion.core", "companion.adapters"))
    }
    assert not bad, f"{path.relative_to(ROOT)} imports the service layer: {sorted(bad)}"


@pytest.mark.parametrize("path", files("companion"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_drone_package_never_imports_the_simulation(path: Path) -> None:
    bad = {m for m in imports(path) if m.split(".")[0] in ("svt_world", "px4_sitl_mock", "svt_sim")}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"
