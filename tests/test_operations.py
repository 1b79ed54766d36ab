"""What an operator reads and installs stays true: the README's two commands, its failsafe matrix (the
code's), the CI script running the README's test command, and the configuration example the install
script copies validating against the runtime's schema."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from companion.runtime.config import load_runtime_config
from companion.safety import FAILSAFE_MATRIX, matrix_markdown

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text(encoding="utf-8")


def _readme_commands() -> list[str]:
    block = re.search(r"```bash\n(.*?)```", README, re.S)
    assert block is not None, "the README opens with a bash block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_readme_opens_with_exactly_the_two_commands() -> None:
    setup, tests = _readme_commands()
    assert README.index("```bash") < README.index("\n## "), "the commands come before any section"
    assert setup.startswith("python3 -m venv .venv && .venv/bin/pip install -e '.[dev]'")
    assert setup.endswith(".venv/bin/companion sim")
    assert tests == ".venv/bin/python -m pytest"


def test_ci_runs_the_readme_test_command() -> None:
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    assert _readme_commands()[1] in ci.splitlines()
    assert "pip install -e '.[dev]'" in ci


def test_readme_holds_the_failsafe_matrix_of_the_code() -> None:
    match = re.search(r"<!-- failsafe-matrix:begin -->\n(.*?)<!-- failsafe-matrix:end -->", README, re.S)
    assert match is not None, "README.md lost its failsafe matrix markers"
    assert match.group(1) == matrix_markdown(), "regenerate the README's matrix from companion.safety"
    for row in FAILSAFE_MATRIX:
        assert f"`{row.sitl_test}`" in match.group(1)


def test_the_configuration_example_validates() -> None:
    config = load_runtime_config(REPO / "systemd" / "companion.yaml.example")
    assert config.links.mavlink.endpoint.startswith("serial://")
    assert config.rates.arm_thread_rt_priority is not None and config.rates.arm_thread_rt_priority <= 40


def test_run_check_validates_the_example_without_flying() -> None:
    example = REPO / "systemd" / "companion.yaml.example"
    done = subprocess.run(
        [sys.executable, "-m", "companion.cli", "run", "--config", str(example), "--check"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "valid" in done.stdout
