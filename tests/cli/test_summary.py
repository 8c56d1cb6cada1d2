"""The terminal summaries (cli.summary) draw every count from the report they are given."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cli.summary import points_row, print_run_summary, rejected_rows, unused_rows, widened
from pipeline.project import Project

REPORT = {
    "photos": {"found": 5, "registered": 4, "heic": 1, "matching": "exhaustive",
               "other_models": 0},
    "points": 1234, "sparse_points": 99,
    "sfm": {"focal_px": 480.0, "focal_exif_px": 500.0, "focal_change_rel": -0.04,
            "focal_held": False, "radial": [-0.0123], "refine_radial": True,
            "radial_rule": "refined: holding it at 0 raises the RMS reprojection error 1.000% "
            "(chi^2 200.0, more than the 9.0 its parameters must earn)"},
    "dense": {"points": 1234, "density": {"per_m2_occupied": 52.4}},
    "georeference": {"priors": {"positions": "EXIF geotags",
                                "up": "EXIF orientation flag (45 degrees)"},
                     "position_residual_rms_m": 1.234},
    "time_offset_s": None, "time_offset_method": "no log: not needed",
    "camera_from_device_method": "phone default",
    "warnings": ["a", "b"], "cache": {"reused": ["sfm"]},
    "timings_s": {"sfm": 12.34, "total": 20.0},
    "outputs": ["cloud.ply", "report.json"],
}


def test_run_summary_rows_are_the_reports(tmp_path: Path, capsys) -> None:
    args = argparse.Namespace(quiet=False, log_json=True)
    print_run_summary(args, REPORT, Project(tmp_path))
    line = json.loads(capsys.readouterr().out)
    assert line["summary"] == "fusemap run"
    assert line["images registered"] == "4 of 5 (1 HEIC) (exhaustive matching)"
    assert line["points"] == "1234 dense, 52 per m^2 (sparse: 99)"
    assert line["focal length"] == "480.0 px, self-calibrated (-4.0% from the EXIF's 500.0 px)"
    assert line["lens distortion"] == "k -0.0123, self-calibrated"
    assert line["sensors used"] == "photos only (geotags + orientation)"
    assert line["georeferenced with"] == "EXIF geotags"
    assert line["heading from"] == "the camera positions' layout"  # no log: not "and the log"
    assert line["camera residual"] == "1.23 m RMS"
    assert "camera clock - log clock" not in line  # no log, no offset
    assert line["warnings"] == "2" and line["cached stages reused"] == "sfm"
    assert line["outputs"] == [str(tmp_path / "out" / "cloud.ply"),
                               str(tmp_path / "out" / "report.json")]


def test_rows_and_points() -> None:
    assert rejected_rows({}) == "0"
    assert rejected_rows({"rows_rejected": {"gnss": 2, "accel": 0, "gyro": 1}}) == \
        "3 (gnss 2, gyro 1)"
    assert unused_rows({"rows_unused": {}}) == []
    assert unused_rows({"rows_unused": {"f [Fix]: provider NLP (GPS preferred)": 54}}) == \
        [("rows not used", "54 (f [Fix]: provider NLP (GPS preferred) 54)")]
    assert points_row({"points": 7, "sparse_points": 7, "dense": {"enabled": False}}) == \
        "7 sparse"


def test_the_accuracy_line_says_when_correlated_fixes_widened_the_sigma() -> None:
    white = {"gnss_fix_residuals": {"lag1_autocorrelation": [0.01, -0.1, 0.05],
                                    "sigma_factor": [1.0, 1.0, 1.0]}}
    assert widened(white) == "" and widened({}) == ""
    gopro = {"gnss_fix_residuals": {"lag1_autocorrelation": [0.9513, 0.9835, 0.9787],
                                    "sigma_factor": [6.33, 10.95, 9.65]}}
    assert widened(gopro) == (" (widened: the fixes' errors are correlated in time, lag-1 "
                              "0.95/0.98/0.98)")
