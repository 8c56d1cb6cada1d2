"""The real Lund set end to end: photos only (geotags + the photos' accelerometer vectors)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import laspy
import numpy as np
import pytest

from cli.main import EXIT_OK, main

LUND = Path(__file__).resolve().parents[2] / "sample_projects" / "lund"
min_registered = 20
#: geotags are whole metres with 5-10 m accuracy: the fitted cameras must agree to that
max_camera_residual_m = 12.0
#: the photos' own accelerometer vectors against the levelled cameras (hand-held)
max_up_residual_deg = 10.0


@pytest.fixture(scope="module")
def lund_run(tmp_path_factory):
    if not LUND.exists():
        pytest.skip("sample_projects/lund missing")
    proj = tmp_path_factory.mktemp("lund")
    shutil.copytree(LUND / "images", proj / "images")
    # a messy folder: a non-image, a corrupt "JPEG", a photo with its EXIF stripped
    (proj / "images" / "notes.txt").write_text("not a photo\n")
    (proj / "images" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    import cv2

    img = cv2.imread(str(LUND / "images" / "29.jpg"))
    cv2.imwrite(str(proj / "images" / "30_noexif.jpg"), img)
    # one thread: pycolmap on two is not bit-exact, and an unlucky model fits its geotags worse
    assert main(["--quiet", "run", str(proj), "--max-image-size", "800",
                 "--threads", "1"]) == EXIT_OK
    return proj / "out"


def test_bad_photos_are_reported_not_fatal(lund_run):
    rep = json.loads((lund_run / "report.json").read_text())
    text = "\n".join(rep["warnings"])
    assert "notes.txt" in text and "broken.jpg" in text
    assert rep["photos"]["found"] == 30  # the 29 + the photo without EXIF


def test_outputs(lund_run):
    rep = json.loads((lund_run / "report.json").read_text())
    assert rep["photos"]["registered"] >= min_registered
    g = rep["georeference"]
    assert g["position_residual_rms_m"] < max_camera_residual_m
    assert g["up_residual_rms_deg"] < max_up_residual_deg
    las = laspy.read(lund_run / "cloud.las")
    crs = las.header.parse_crs()
    assert crs.is_projected and len(crs.axis_info) == 3  # heights stated in the CRS
    assert crs.to_2d().to_epsg() == 32633  # Lund is in UTM zone 33N
    assert len(las.points) == rep["points"]
    cams = json.loads((lund_run / "cameras.geojson").read_text())
    lon, lat = np.array([f["geometry"]["coordinates"][:2] for f in cams["features"]]).T
    assert np.all(np.abs(lat - 55.7) < 0.05) and np.all(np.abs(lon - 13.19) < 0.05)
    assert (lund_run / "sparse").is_dir()
    assert (lund_run / "view.png").stat().st_size > 10_000
