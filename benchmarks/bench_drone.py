"""Drone photos: height, levelling and focal length on rendered DJI nadir sets (issue 11).

For each seed: ``fusemap simulate drone`` (20 nadir photos, 640x480, a DJI FC300S flying a
4-line lawnmower pattern 40 m over textured ground with box buildings; geotags with 1.5 m /
2.5 m noise; DJI XMP gimbal attitude with a 0.2 degree common and 0.3 degree per-photo tilt
error, a 4 degree common and 2 degree per-photo yaw error), pycolmap SfM once, then
``fusemap run`` on that model two ways:

* ``gimbal``: the photos as written: levelled by the gimbal attitude (up, 2 degrees a photo)
  and headed by the gimbal yaw, their heights relative to one another from the barometric
  RelativeAltitude (``heights_from``; the absolute height from the geotags);
* ``no_xmp``: the same JPEGs with the XMP removed, so that only EXIF is left: levelled by the
  EXIF orientation flag with the paper's 45 degrees (what fusemap did before issue 11);
* ``radial_0``: the ``gimbal`` route with ``[sfm] refine_radial = false`` (the lens's radial
  term held at 0, right for a pinhole, wrong for a distorted lens: ``--radial-k1``);
* ``gcp``: the photos as written plus ``CONTROL_POINTS`` ground control points on open ground
  (``gcp_list.txt`` in UTM, 2 cm survey noise, marks to 1 px in every photo that sees them):
  what a surveyor adds when the geotags cannot fix a level flight's scale.

Metrics (``pipeline.simulate.drone.score_run``): flying height error (the cameras' height above
the cloud's ground against the truth: the focal-length / scale confound), the ground's absolute
height error and the geotags' mean vertical error (which no photo-only route can remove), up
error (degrees between the model's up and the truth), heading error, camera RMSE, and the SfM
focal length against the truth.  Bars: |flying height error| <= 1 m, up error <= 0.5 degrees
(``gimbal`` route), focal length within 2 %.  One JSON line per seed and route, then a summary.
``--flat N`` adds N sets without buildings (``scene: flat``): nadir photos of flat ground, where
the focal length and the flying height are confounded (field facts: ODM's FC300S set).

``--radial-k1 K`` renders every set through a lens with that radial distortion (COLMAP
SIMPLE_RADIAL k; the simulator's default is a pinhole).

    python benchmarks/bench_drone.py [--seeds 3] [--flat 0] [--radial-k1 0] [--threads 1]
        [--first-seed 0] [--routes gimbal,no_xmp,gcp,radial_0]

``--first-seed`` and ``--routes`` draw more sets on fewer routes: how often a bar is missed,
and whether the flying height's sigma covers its error (the summary's ``flying_height_z``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline import run as run_stage
from pipeline.project import Project
from pipeline.simulate.dji_xmp import insert_xmp
from pipeline.simulate.drone import DroneOptions, score_run, write_drone_project
from pipeline.stages import sfm

#: the issue's bars
MAX_FLYING_HEIGHT_ERROR_M = 1.0
MAX_UP_ERROR_DEG = 0.5
MAX_FOCAL_ERROR_PCT = 2.0
#: the gcp route's control points
CONTROL_POINTS = 5


def _strip_xmp(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.iterdir()):
        (dst / p.name).write_bytes(insert_xmp(p.read_bytes(), None))


ROUTES = ("gimbal", "no_xmp", "gcp", "radial_0")


def bench_seed(seed: int, threads: int = 1, options: DroneOptions | None = None,
               scene: str = "buildings", routes: tuple[str, ...] = ROUTES) -> list[dict]:
    opts = options or DroneOptions(seed=seed)
    opts.control_points = CONTROL_POINTS  # (their own random draws: the photos are the same)
    rows = []
    with tempfile.TemporaryDirectory(prefix="fusemap-bench-drone-") as tmp:
        proj = Project(Path(tmp) / "drone")
        write_drone_project(proj, opts)
        gcp_file = Path(tmp) / "gcp_list.txt"  # out of the project: only the gcp route uses it
        (proj.root / "gcp_list.txt").rename(gcp_file)
        names = sorted(p.name for p in proj.images_dir.iterdir())
        t0 = time.perf_counter()
        res = sfm.run(proj.images_dir, names, Path(tmp) / "work", sfm.SfmOptions(threads=threads))
        t_sfm = time.perf_counter() - t0
        bare = Project(Path(tmp) / "drone_no_xmp")
        _strip_xmp(proj.images_dir, bare.images_dir)
        shutil.copytree(proj.truth_dir(), bare.truth_dir())
        for route in routes:
            p = bare if route == "no_xmp" else proj
            out = Project(p.root, Path(tmp) / f"out_{route}")
            t0 = time.perf_counter()
            ro = run_stage.RunOptions(render_view=False,
                                      control_points=str(gcp_file) if route == "gcp" else "")
            ro.sfm.refine_radial = route != "radial_0"
            rep = run_stage.run(out, ro, sfm_result=res, use_log=False, use_cache=False)
            t_rest = time.perf_counter() - t0
            score = score_run(out.out_dir, p.truth_dir())
            g = rep["georeference"]
            row = {"seed": seed, "scene": scene, "route": route, "radial_k1_true": opts.radial_k1,
                   **{k: _round(v) for k, v in score.items()},
                   "scale_observable": g.get("scale_observable"),
                   # the scale's own one sigma, and the flying height's it implies
                   "scale_sigma_pct": _round(100.0 * g["scale_sigma_rel"]),
                   "flying_height_sigma_m": _round(g["scale_sigma_rel"] * abs(
                       score["flying_height_error_m"] + opts.altitude_m)),
                   **{f"sfm_{k}": rep.get("sfm", {}).get(k)
                      for k in ("focal_held", "focal_rule", "scene_relief", "radial",
                                "radial_rule")},
                   "levelled_with": g["priors"]["up"],
                   "heading_from": g["priors"].get("heading"),
                   "heights_from": g["priors"].get("heights"),
                   "relative_height_residual_rms_m": _round(
                       g.get("relative_height_residual_rms_m")),
                   "up_residual_rms_deg": _round(g.get("up_residual_rms_deg")),
                   "heading_residual_rms_deg": _round(g.get("heading_residual_rms_deg")),
                   "height_ok": abs(score["flying_height_error_m"]) <= MAX_FLYING_HEIGHT_ERROR_M,
                   "up_ok": score["up_error_deg"] <= MAX_UP_ERROR_DEG,
                   "focal_ok": score["focal_error_pct"] is not None
                   and abs(score["focal_error_pct"]) <= MAX_FOCAL_ERROR_PCT,
                   "control_points_used": (rep.get("control_points") or {}).get("used"),
                   "control_residual_rms_m": _round((rep.get("control_points") or {}).get(
                       "residual_rms_m")),
                   "warnings": len(rep["warnings"]),
                   "warning_texts": [w[:200] for w in rep["warnings"]],
                   "seconds_after_sfm": round(t_rest, 3), "sfm_seconds": round(t_sfm, 3)}
            rows.append(row)
    return rows


def _round(v):
    return round(v, 4) if isinstance(v, float) else v


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--flat", type=int, default=0,
                    help="also this many seeds of flat ground without buildings")
    ap.add_argument("--radial-k1", type=float, default=0.0,
                    help="the lens's radial distortion (SIMPLE_RADIAL k; default 0, a pinhole)")
    ap.add_argument("--threads", type=int, default=1,
                    help="pycolmap threads (1: bit-exact, the table can be reproduced)")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="the seeds run are FIRST_SEED .. FIRST_SEED + N - 1 (more draws)")
    ap.add_argument("--routes", default=",".join(ROUTES),
                    help=f"comma-separated, of {', '.join(ROUTES)}")
    a = ap.parse_args()
    routes = tuple(r for r in a.routes.split(",") if r)
    if not routes or set(routes) - set(ROUTES):
        ap.error(f"--routes: choose among {', '.join(ROUTES)}")
    rows = []
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        for row in bench_seed(seed, a.threads, DroneOptions(seed=seed, radial_k1=a.radial_k1),
                              routes=routes):
            rows.append(row)
            print(json.dumps(row), flush=True)
    for seed in range(a.first_seed, a.first_seed + a.flat):
        for row in bench_seed(seed, a.threads, DroneOptions(seed=seed, buildings=0,
                                                            radial_k1=a.radial_k1), "flat",
                              routes):
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary: dict = {"summary": True, "seeds": a.seeds, "flat": a.flat,
                     "first_seed": a.first_seed, "radial_k1": a.radial_k1}
    for scene, route in ((sc, r) for sc in ("buildings", "flat") for r in routes):
        r = [x for x in rows if x["route"] == route and x["scene"] == scene]
        if not r:
            continue
        s: dict = {}
        for k in ("flying_height_error_m", "ground_height_error_m", "up_error_deg",
                  "heading_error_deg", "camera_rmse_m", "focal_error_pct"):
            v = np.array([x[k] for x in r if x[k] is not None], dtype=float)
            s[k] = {"median_abs": round(float(np.median(np.abs(v))), 4),
                    "max_abs": round(float(np.max(np.abs(v))), 4)}
        for k in ("height_ok", "up_ok", "focal_ok"):
            s[k] = f"{sum(x[k] for x in r)}/{len(r)}"
        # does the flying height's own sigma cover its error at the normal rates?
        z = np.array([x["flying_height_error_m"] / x["flying_height_sigma_m"] for x in r
                      if x["flying_height_sigma_m"]], dtype=float)
        if len(z):
            s["flying_height_z"] = {"rms": round(float(np.sqrt(np.mean(z ** 2))), 3),
                                    "within_1_sigma": f"{int((abs(z) <= 1).sum())}/{len(z)}",
                                    "within_2_sigma": f"{int((abs(z) <= 2).sum())}/{len(z)}"}
        summary[route if scene == "buildings" else f"{route}_flat"] = s
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
