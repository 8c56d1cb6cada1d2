"""The README's commands are the ones that work: the demo runs, CI calls the test command."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def readme_commands() -> list[str]:
    block = re.search(r"## Set up and run.*?```\n(.*?)```", README, re.S)
    assert block, "README lost its set-up block"
    return [line.split("#")[0].strip() for line in block.group(1).splitlines() if line.strip()]


def test_readme_has_two_commands_and_ci_runs_the_test_one():
    cmds = readme_commands()
    assert cmds == ["make demo", "make test"]
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_demo_command_runs(tmp_path):
    # the `demo` target runs exactly this command after set-up
    makefile = (ROOT / "Makefile").read_text()
    target = re.search(r"^demo:.*\n\t(.*)$", makefile, re.M)
    assert target and "fusemap demo" in target.group(1)
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "cli", "demo", "--out", str(out), "--duration", "20"],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["converged"]
    assert report["fused_rmse_m"] < report["raw_gnss_rmse_m"]
    assert (out / "scatter.png").stat().st_size > 10_000
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert lines[0].startswith("time_s,e_m,n_m,u_m")
    assert len(lines) == report["rigid_bodies"] + 1


def test_help_names_the_layout_and_an_example():
    r = subprocess.run([sys.executable, "-m", "cli", "--help"], cwd=ROOT, capture_output=True,
                       text=True)
    assert r.returncode == 0
    assert "PROJECT/images/" in r.stdout and "Example" in r.stdout


def test_usage_error_exit_code():
    r = subprocess.run([sys.executable, "-m", "cli", "demo", "--duration", "1"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert "--duration" in r.stderr
