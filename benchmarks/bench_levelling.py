"""Levelling on real photos against the vertical lines of their buildings.

``fusemap run`` on the real Mapillary photos (the Lund street, ``sample_projects/lund``; the
three Berlin cathedral photos, ``tests/data/real/mapillary_berlin``), then, for every registered
photo, the world's up from the vanishing point of its vertical edges
(:func:`pipeline.photos.vertical.vertical_up`, through the SfM camera's own intrinsics and
radial distortion) against:

- ``fused``: the up of the levelled camera (``cameras.geojson``);
- ``accelerometer``: the photo's own accelerometer vector as fusemap reads it
  (:meth:`pipeline.stages.timesync.TimeSync.up_from_accelerometer`);
- ``accelerometer_z_flipped``: the same with the sign of its z (pitch) reversed, the reading
  fusemap used before (for the record).

Angles in degrees; ``pitch`` is the signed difference in the elevation of the optical axis
(camera minus lines), ``roll`` about the optical axis.  JSON lines: one per photo, one summary
per set.  The buildings' lines are the only truth here; photos with fewer than 20 inlier
segments are left out.

    python benchmarks/bench_levelling.py [--sets lund,berlin] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SETS = {"lund": ROOT / "sample_projects" / "lund" / "images",
        "berlin": ROOT / "tests" / "data" / "real" / "mapillary_berlin"}
#: photos whose verticals give fewer inlier segments are not judged
MIN_INLIERS = 20


def _elevation_deg(up: np.ndarray) -> float:
    return math.degrees(math.asin(float(np.clip(up[2], -1.0, 1.0))))


def _roll_deg(up: np.ndarray) -> float:
    return math.degrees(math.atan2(float(up[0]), float(-up[1])))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))


def judge(out: Path, images: Path, name: str) -> list[dict]:
    """Per registered photo: its lines' up against the fused and accelerometer ups."""
    import cv2
    import pycolmap

    from pipeline.outputs.geojson import read_cameras_geojson
    from pipeline.photos.exif import read_photo_meta
    from pipeline.photos.vertical import vertical_up
    from pipeline.stages.timesync import (
        PHONE_CAMERA_FROM_DEVICE,
        CameraFromDeviceSource,
        OffsetSource,
        TimeSync,
    )

    cams = read_cameras_geojson(out / "cameras.geojson")
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    camera_of = {im.name: rec.cameras[im.camera_id] for im in rec.images.values()}
    sync = TimeSync(None, OffsetSource.NOT_NEEDED, PHONE_CAMERA_FROM_DEVICE,
                    CameraFromDeviceSource.PHONE_DEFAULT)
    rows = []
    for k, photo in enumerate(cams["names"]):
        grey = cv2.imread(str(images / photo), cv2.IMREAD_GRAYSCALE)
        cam = camera_of[photo]
        s = cam.width / grey.shape[1]  # the SfM camera's grid over this image's

        def to_cam(px: np.ndarray, cam=cam, s=s) -> np.ndarray:
            return np.asarray(cam.cam_from_img(np.asarray(px, dtype=float) * s))

        lines = vertical_up(grey, float(cam.params[0]) / s, to_cam)
        if lines is None or lines.inliers < MIN_INLIERS:
            continue
        fused = cams["world_from_camera"][k].T @ np.array([0.0, 0.0, 1.0])
        row = {"set": name, "photo": photo, "segments": lines.inliers,
               "lines_elevation_deg": round(_elevation_deg(lines.up), 2)}
        ups = {"fused": fused}
        acc = sync.up_from_accelerometer(read_photo_meta(images / photo))
        if acc is not None:
            ups["accelerometer"] = acc
            ups["accelerometer_z_flipped"] = acc * [1.0, 1.0, -1.0]
        for what, up in ups.items():
            row[what] = {"angle_deg": round(_angle_deg(up, lines.up), 2),
                         "pitch_deg": round(_elevation_deg(up) - _elevation_deg(lines.up), 2),
                         "roll_deg": round(_roll_deg(up) - _roll_deg(lines.up), 2)}
        rows.append(row)
    return rows


def summary(name: str, rows: list[dict], report: dict) -> dict:
    out = {"set": name, "summary": True, "photos_judged": len(rows),
           "focal": {k: report["sfm"].get(k) for k in ("focal_px", "focal_exif_px",
                                                        "focal_rule")},
           "up_residual_rms_deg": report["georeference"].get("up_residual_rms_deg"),
           "camera_residual_rms_m": report["georeference"].get("position_residual_rms_m"),
           "radial": report["sfm"].get("radial"),
           "lines_check_deg": report.get("agreement", {}).get("up_vs_vertical_lines_deg"),
           "warnings": [w[:200] for w in report.get("warnings", [])]}
    for what in ("fused", "accelerometer", "accelerometer_z_flipped"):
        got = [r[what] for r in rows if what in r]
        if got:
            out[what] = {"median_angle_deg": round(float(np.median([g["angle_deg"]
                                                                     for g in got])), 2),
                         "mean_pitch_deg": round(float(np.mean([g["pitch_deg"]
                                                                 for g in got])), 2),
                         "mean_roll_deg": round(float(np.mean([g["roll_deg"]
                                                                for g in got])), 2)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", default="lund,berlin")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    for name in args.sets.split(","):
        images = SETS[name]
        with tempfile.TemporaryDirectory(prefix="bench-levelling-") as tmp:
            proj = Path(tmp) / name
            (proj / "images").mkdir(parents=True)
            for p in sorted(images.glob("*.jpg")):
                shutil.copy(p, proj / "images" / p.name)
            out = Path(tmp) / "out"
            done = subprocess.run([sys.executable, "-m", "cli", "--quiet", "run", str(proj),
                                   "--out", str(out), "--threads", str(args.threads),
                                   "--no-view"], cwd=ROOT, capture_output=True, text=True)
            if done.returncode:
                print(json.dumps({"set": name, "exit": done.returncode,
                                  "stderr": done.stderr[-400:]}), flush=True)
                continue
            rows = judge(out, proj / "images", name)
            for r in rows:
                print(json.dumps(r), flush=True)
            report = json.loads((out / "report.json").read_text())
            print(json.dumps(summary(name, rows, report)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
