"""Tooling is policy: ruff and mypy are clean, and the package layout keeps its direction of dependency
(the companion never imports the SITL world, except the command-line shell's simulation commands)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _tool(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], capture_output=True, text=True, cwd=REPO, timeout=600, check=False
    )


def test_ruff_is_clean() -> None:
    done = _tool("ruff", "check", ".")
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.slow
def test_mypy_is_clean() -> None:
    done = _tool("mypy")
    assert done.returncode == 0, done.stdout + done.stderr


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_companion_and_drivers_never_import_the_sitl_world() -> None:
    allowed = {REPO / "companion" / "cli.py"}  # lazily, for `companion sim` and `companion bench`
    offenders = [
        str(path.relative_to(REPO))
        for package in ("companion", "drivers")
        for path in (REPO / package).rglob("*.py")
        if path not in allowed and {"sitl", "mujoco"} & _imports(path)
    ]
    assert offenders == []
