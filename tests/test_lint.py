"""ruff on the whole tree and a type check of the packages run with the tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True)


def test_ruff_is_clean():
    r = run("ruff", "check", ".")
    assert r.returncode == 0, r.stdout + r.stderr


def test_packages_type_check():
    r = run("mypy", "fusion_core", "pipeline", "cli")
    assert r.returncode == 0, r.stdout + r.stderr
