"""Lint and types run with the suite: ruff over the code, mypy over the pure-computation layers.

Both read their configuration from pyproject.toml (rule set, line length, the mypy file list); ``make lint`` runs
the same two commands. The tools are the venv's own (requirements-dev.txt), run as ``python -m`` of the
interpreter that runs the tests.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Keep in step with LINT_PATHS in the Makefile.
LINT_PATHS = ["hi2gsloc_ros", "test", "benchmarks", "launch", "setup.py"]


def _run(*args: str) -> subprocess.CompletedProcess:
    try:
        return subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"{' '.join(args)} ran past {e.timeout} s", pytrace=False)


def _check(proc: subprocess.CompletedProcess, what: str) -> None:
    if proc.returncode != 0:
        pytest.fail(f"{what} failed (exit {proc.returncode}):\n{proc.stdout}{proc.stderr}", pytrace=False)


def test_ruff():
    _check(_run("ruff", "check", *LINT_PATHS), "ruff check " + " ".join(LINT_PATHS))


def test_mypy():
    proc = _run("mypy")
    _check(proc, "mypy (files from pyproject.toml [tool.mypy])")
    # mypy exits 0 on "no files": make sure the configured layers were actually checked.
    assert "Success: no issues found in" in proc.stdout, proc.stdout
