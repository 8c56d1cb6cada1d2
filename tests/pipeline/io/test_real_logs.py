"""The real phone logs in tests/data/real fuse end to end (no truth: sanity and reports)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cli.main import EXIT_OK, main

DATA = Path(__file__).resolve().parents[2] / "data" / "real"
#: the phyphox walk is a 116 m indoor loop (105 s, 168 steps) with 22-669 m GNSS accuracy: its
#: steps (pedestrian dead reckoning) and magnetometer close the loop to 1.2 m (13.2 m without
#: the steps, 20 m without the magnetometer either)
max_loop_gap_m = 4.0


def _project(tmp_path: Path, src: Path, pattern: str) -> Path:
    if not src.exists():
        pytest.skip(f"{src} not available")
    proj = tmp_path / src.name
    (proj / "sensors").mkdir(parents=True)
    for f in src.glob(pattern):
        shutil.copy(f, proj / "sensors" / f.name)
    return proj


def _track(out: Path) -> np.ndarray:
    rows = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    return rows[:, 4:7]


def test_phyphox_walk(tmp_path):
    proj = _project(tmp_path, DATA / "phyphox_indoor_walk", "*.csv")
    assert main(["--quiet", "fuse", str(proj)]) == EXIT_OK
    rep = json.loads((proj / "out" / "report.json").read_text())
    assert rep["logs"][0]["format"] == "phyphox"
    assert rep["sensors"]["accelerometer_samples"] > 10000
    enu = _track(proj / "out")
    assert np.all(np.isfinite(enu))
    assert np.linalg.norm(enu[-1, :2] - enu[0, :2]) < max_loop_gap_m
    steps = rep["steps"]
    assert steps["used"] and 160 <= steps["detected"] <= 176
    # 168 steps of 0.7 m: the fused path is the walk's 116 m (to the default step length's 15 %)
    path = float(np.sum(np.linalg.norm(np.diff(enu[:, :2], axis=0), axis=1)))
    assert 0.85 * 116.0 < path < 1.15 * 116.0
    # no meta/time.csv: the times are not dated, so the declination is WMM-2025's (Toulouse,
    # about +1.7 deg east), not WMM-2010's extrapolated to 1970 (-5.35 deg)
    src = rep["heading"]["source"]
    assert "WMM 2025: the log's times are not dated" in src
    assert 0.5 < float(src.split("declination ")[1].split(" deg")[0]) < 3.0


def test_gnsslogger(tmp_path):
    proj = _project(tmp_path, DATA / "gnsslogger_pixel_sample", "*.txt")
    assert main(["--quiet", "fuse", str(proj)]) == EXIT_OK
    rep = json.loads((proj / "out" / "report.json").read_text())
    assert rep["converged"]
    assert rep["rigid_bodies"] < 200  # sparse IMU rows do not fill a 20 Hz grid
    # the FLP/NLP fixes are counted as not used, not as rejected rows (nor warned about)
    assert sum(rep["rows_unused"].values()) == 95 + 54 and not rep["rows_rejected"]
    html = (proj / "out" / "report.html").read_text()
    assert "log rows not used" in html and "row(s) skipped when reading" not in html
    # ten IMU rows over the drive: the heading's absence is put down to them, not to the motion
    assert rep["heading"]["source"].startswith("none: the accelerometer has 10 samples")
