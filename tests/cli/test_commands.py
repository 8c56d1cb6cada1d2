"""The commands end to end: simulate a project, fuse it, calibrate; outputs checked against
the truth and pymap3d."""

from __future__ import annotations

import csv
import json

import numpy as np
import pymap3d
import pytest

from cli.main import EXIT_BAD_INPUT, EXIT_OK, EXIT_USAGE, main
from pipeline.stages.calibrate import TABLE2, read_calibration

max_geodetic_mismatch_m = 1e-3
max_fused_rmse_m = 2.5  # 60 s walk, GNSS sigma 3 m per axis
calibration_scale_tol = 1e-3


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_simulate_then_fuse(tmp_path):
    proj = tmp_path / "walk"
    assert main(["--quiet", "simulate", "walk", "--out", str(proj), "--duration", "60",
                 "--seed", "2"]) == EXIT_OK
    assert (proj / "sensors" / "TotalAcceleration.csv").exists()
    assert (proj / "sensors" / "Location.csv").exists()
    truth_dir = tmp_path / "walk_truth"
    assert (truth_dir / "trajectory.csv").exists()
    assert not (proj / "truth").exists()  # the truth stays beside the project
    assert main(["--quiet", "fuse", str(proj)]) == EXIT_OK
    out = proj / "out"
    rep = json.loads((out / "report.json").read_text())
    assert {"enu_origin", "sensors", "rows_rejected", "iterations", "converged"} <= set(rep)
    assert "timings_s" not in rep  # wall-clock times go to timings.json: equal bytes per input
    assert json.loads((out / "timings.json").read_text())["timings_s"]["total"] > 0
    rows = _rows(out / "trajectory.csv")
    need = ("time_unix_s,lat_deg,lon_deg,h_m,e_m,n_m,u_m,sigma_e_m,sigma_n_m,sigma_u_m,qw,qx,qy,"
            "qz,ve_m_s,vn_m_s,vu_m_s").split(",")
    assert set(need) <= set(rows[0])
    t = np.array([float(r["time_unix_s"]) for r in rows])
    geo = np.array([[float(r[k]) for k in ("lat_deg", "lon_deg", "h_m")] for r in rows])
    enu = np.array([[float(r[k]) for k in ("e_m", "n_m", "u_m")] for r in rows])
    o = rep["enu_origin"]
    e, n, u = pymap3d.geodetic2enu(geo[:, 0], geo[:, 1], geo[:, 2], o["lat_deg"], o["lon_deg"],
                                   o["h_m"])
    assert np.abs(np.column_stack([e, n, u]) - enu).max() < max_geodetic_mismatch_m
    q = np.array([[float(r[k]) for k in ("qw", "qx", "qy", "qz")] for r in rows])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    # accuracy against the truth (in the truth's own geodetic coordinates)
    tr = _rows(truth_dir / "trajectory.csv")
    tt = np.array([float(r["time_unix_s"]) for r in tr])
    tgeo = np.array([[float(r[k]) for k in ("lat_deg", "lon_deg", "h_m")] for r in tr])
    te, tn, tu = pymap3d.geodetic2enu(tgeo[:, 0], tgeo[:, 1], tgeo[:, 2], o["lat_deg"],
                                      o["lon_deg"], o["h_m"])
    ref = np.column_stack([np.interp(t, tt, c) for c in (te, tn, tu)])
    rmse = np.sqrt(np.mean(np.sum((enu - ref) ** 2, axis=1)))
    assert rmse < max_fused_rmse_m
    gj = json.loads((out / "trajectory.geojson").read_text())
    assert gj["features"][0]["geometry"]["type"] == "LineString"


def test_simulate_new_scenarios_and_imu_flags(tmp_path):
    from pipeline.simulate.walk import PHONE_ACCEL_BIAS_RW, PHONE_GYRO_BIAS_RW

    proj = tmp_path / "ellipse"
    assert main(["--quiet", "simulate", "ellipse", "--out", str(proj), "--duration", "20",
                 "--accel-hz", "59", "--gyro-hz", "59", "--accel-bias", "0.05", "-0.02", "0.1",
                 "--gyro-bias", "0.001", "0", "-0.002", "--bias-drift"]) == EXIT_OK
    truth_dir = tmp_path / "ellipse_truth"
    truth = json.loads((truth_dir / "truth.json").read_text())
    assert truth["scenario"] == "ellipse" and truth["start_still_s"] == 0.0
    assert truth["rates_hz"]["accelerometer"] == truth["rates_hz"]["gyroscope"] == 59.0
    acc, gyr = truth["imu_bias"]["accelerometer"], truth["imu_bias"]["gyroscope"]
    assert acc["constant"] == [0.05, -0.02, 0.1] and gyr["constant"] == [0.001, 0.0, -0.002]
    assert acc["random_walk_per_sqrt_s"] == PHONE_ACCEL_BIAS_RW
    assert gyr["random_walk_per_sqrt_s"] == PHONE_GYRO_BIAS_RW
    assert acc["start"] == [0.05, -0.02, 0.1] and acc["end"] != acc["start"]
    for name, bias in (("TotalAcceleration.csv", acc), ("Gyroscope.csv", gyr)):
        assert len(_rows(proj / "sensors" / name)) == len(_rows(truth_dir / bias["csv"])) == 1180
    cruise = tmp_path / "cruise"
    assert main(["--quiet", "simulate", "cruise", "--out", str(cruise), "--duration", "30",
                 "--start-still", "3"]) == EXIT_OK
    truth = json.loads((tmp_path / "cruise_truth" / "truth.json").read_text())
    assert truth["start_still_s"] == 3.0 and truth["imu_bias"]["accelerometer"]["csv"] is None
    assert not (tmp_path / "cruise_truth" / "accel_bias.csv").exists()
    for bad in (["--start-still", "-1"], ["--accel-hz", "0"]):
        assert main(["--quiet", "simulate", "walk", "--out", str(tmp_path / "bad"),
                     *bad]) == EXIT_USAGE


def test_fuse_reports_bad_input(tmp_path, capsys):
    proj = tmp_path / "bad"
    (proj / "sensors").mkdir(parents=True)
    (proj / "sensors" / "Location.csv").write_bytes(b"\x00\xff garbage \x00")
    assert main(["fuse", str(proj)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Location.csv" in err[0]
    assert not (proj / "out" / "trajectory.csv").exists()


@pytest.mark.parametrize("seed", [0])
def test_calibrate_recovers_table2(tmp_path, seed):
    proj = tmp_path / "calib"
    assert main(["--quiet", "simulate", "calibration", "--out", str(proj),
                 "--seed", str(seed)]) == EXIT_OK
    out = tmp_path / "calibration.toml"
    assert main(["--quiet", "calibrate", str(proj / "sensors"), "--out", str(out)]) == EXIT_OK
    cal = read_calibration(out)
    assert np.abs(cal.accel_scale - TABLE2.accel_scale).max() < calibration_scale_tol
    assert np.abs(cal.accel_offset_m_s2 - TABLE2.accel_offset_m_s2).max() < 0.01
    assert np.abs(cal.gyro_offset_rad_s - TABLE2.gyro_offset_rad_s).max() < 1e-4


def test_geotags_that_repeat_the_logs_fixes_are_left_out_of_the_run(tmp_path, capsys):
    """A phone whose camera app reads the logger's receiver (`simulate --geotags-from-log`):
    the run leaves the geotags out of the fusion (one receiver's error, fused once), and
    report.json, the summary and report.html say so from one place; the fix counts add up."""
    import re

    proj = tmp_path / "walk"
    assert main(["--quiet", "simulate", "walk", "--geotags-from-log", "--out", str(proj)]) \
        == EXIT_USAGE  # needs --photos
    assert main(["--quiet", "simulate", "walk", "--photos", "--geotags-from-log", "--duration",
                 "16", "--seed", "5", "--out", str(proj)]) == EXIT_OK
    assert json.loads((tmp_path / "walk_truth" / "cameras.json").read_text())[
        "geotags_from_log"] is True
    (proj / "fusemap.toml").write_text("[dense]\nenabled = false\n")
    capsys.readouterr()
    assert main(["run", str(proj), "--no-view", "--threads", "1"]) == EXIT_OK
    out = capsys.readouterr().out
    rep = json.loads((proj / "out" / "report.json").read_text())
    tags = rep["log"]["photo_geotags"]
    assert tags["fused"] is False and tags["photos"] == rep["photos"]["registered"] >= 3
    assert tags["median_distance_m"] < 0.2 * tags["median_accuracy_m"]
    assert "photo_geotags" not in rep["log"]["sensors"]
    row = re.search(r"photo geotags\s+left out of the fusion: they repeat the log's GNSS", out)
    assert row, out
    assert "left out of the fusion: they repeat the log" in (proj / "out" /
                                                              "report.html").read_text()
    m = re.search(r"position fixes rejected\s+(\d+) of (\d+) \(GNSS (\d+), SfM cameras (\d+)"
                  r"(?:; (\d+) outside)?", out)
    assert m, out
    _, checked, gnss, cams, outside = (int(g or 0) for g in m.groups())
    assert gnss + cams == checked + outside
    assert "A phone sensor log recorded" not in "\n".join(rep["warnings"])  # it has one
