"""Georeferenced cloud accuracy: fusemap against COLMAP's own GPS alignment, on one SfM model.

For each seed: simulate a photo walk (``fusemap simulate walk --photos``: ~30 photos, 640x480,
GPS-tagged with 3 m / 5 m noise, plus the phone's log), run pycolmap SfM once, then align that
model three ways:

* ``colmap``: ``pycolmap.align_reconstruction_to_locations`` to the geotags (RANSAC max error
  2x the GPS sigma), the route COLMAP / OpenSfM users take; its RANSAC is random, so the row is
  the median of 11 seeded draws (their range in ``*_range``);
* ``fusemap_photos``: fusemap without the log (geotags + orientation flags, soft-L1);
* ``fusemap_log``: fusemap with the log (fused trajectory and device orientation at the photo
  times, clock offset and camera_from_device found from the gyro; the geotags join the GNSS
  fixes as constant nodes on rigid bodies at the photo times);
* ``fusemap_log_no_geotags``: the same without the geotags in the fusion.

The fusemap rows also give the scale's relative sigma and whether the positions fix it
(``scale_observable``: on these walks they always should, with no warning), whether the focal
length was held at EXIF, and the run's warning count.

Metrics against the simulator's truth: up-vector error (degrees between the true and estimated
"up" in the SfM frame, the true one from the cameras' rotations; ``up_error_vs_centres_deg``
takes it from Umeyama on the centres instead), camera-centre RMSE (m), scale error (%), and for
the log route the clock offset error (ms) and camera_from_device error (degrees).  One JSON
line per seed and route, then a summary line.  Timings: SfM vs everything else.

    python benchmarks/bench_georef.py [--seeds 3] [--first-seed 0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pymap3d

from fusion_core.rotation import log_so3
from pipeline import run as run_stage
from pipeline.photos import read_photo_meta
from pipeline.project import Project
from pipeline.simulate.options import SimulationOptions
from pipeline.simulate.walk import simulate
from pipeline.simulate.write import PHOTO_GEOTAG_SIGMA_M, write_photos, write_project
from pipeline.stages import sfm
from pipeline.stages.georef import umeyama

#: seeded RANSAC draws of COLMAP's alignment per model (the baseline is their median)
COLMAP_RANSAC_SEEDS = 11


def _true_similarity(res, truth: dict) -> tuple[float, np.ndarray, np.ndarray]:
    """The SfM-to-ENU similarity the truth implies.  Rotation: the chordal mean of the true
    world_from_camera times the SfM camera_from_world over all cameras (SfM rotations are
    good to ~0.15 deg per camera here); scale and translation: least squares on the centres
    with that rotation.  (Umeyama on the centres alone leaves the roll about a nearly straight
    walk poorly fixed: 0.3-0.5 deg off the rotations' answer on these walks.)"""
    by = {c["image"]: c for c in truth["cameras"]}
    ref = np.array([by[n]["centre_enu_m"] for n in res.names])
    Wt = np.array([by[n]["world_from_camera"] for n in res.names])
    M = np.einsum("nij,nkj->ik", Wt, res.world_from_camera)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    c = res.centres - res.centres.mean(0)
    r = ref - ref.mean(0)
    s = float(np.sum((c @ R.T) * r) / np.sum(c * c))
    return s, R, ref.mean(0) - s * R @ res.centres.mean(0)


def _metrics(s, R, t, res, truth, s_true, R_true) -> dict:
    by = {c["image"]: c for c in truth["cameras"]}
    ref = np.array([by[n]["centre_enu_m"] for n in res.names])
    est = s * res.centres @ R.T + t
    up_est, up_true = R.T[:, 2], R_true.T[:, 2]
    _, R_cen, _ = umeyama(res.centres, ref)
    return {
        "up_error_deg": float(np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1)))),
        "up_error_vs_centres_deg": float(np.degrees(np.arccos(np.clip(
            up_est @ R_cen.T[:, 2], -1, 1)))),
        "camera_rmse_m": float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1)))),
        "scale_error_pct": float(100 * abs(s / s_true - 1)),
    }


def bench_seed(seed: int, duration_s: float = 66.0) -> list[dict]:
    import pycolmap  # heavy: loaded only for the COLMAP baseline

    out = []
    with tempfile.TemporaryDirectory(prefix="fusemap-bench-") as tmp:
        proj = Project(Path(tmp) / "walk")
        sim = simulate(SimulationOptions(scenario="walk", seed=seed, duration_s=duration_s,
                                         photos=True, turn_deg=20.0))
        write_project(sim, proj)
        write_photos(sim, proj)
        truth = json.loads((proj.truth_dir() / "cameras.json").read_text())
        names = sorted(p.name for p in proj.images_dir.iterdir())
        t0 = time.perf_counter()
        # one thread: pycolmap is bit-exact only there, so the table can be reproduced
        res = sfm.run(proj.images_dir, names, Path(tmp) / "work", sfm.SfmOptions(threads=1))
        t_sfm = time.perf_counter() - t0
        s_true, R_true, _ = _true_similarity(res, truth)
        o = sim.options.origin
        # COLMAP: align to the geotags (the photos' EXIF, in the simulator's ENU)
        geo = []
        for n in res.names:
            m = read_photo_meta(proj.images_dir / n)
            geo.append(pymap3d.geodetic2enu(m.lat_deg, m.lon_deg, m.alt_m, *o))
        geo = np.array(geo)
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = 2.0 * PHOTO_GEOTAG_SIGMA_M[0]
        # COLMAP's RANSAC draws from pycolmap's global generator: one unseeded draw moved seed
        # 2's scale error between 1.4 and 3.6 % from run to run, so the baseline is the median
        # of COLMAP_RANSAC_SEEDS seeded alignments (its range is kept)
        t0 = time.perf_counter()
        draws = []
        for k in range(COLMAP_RANSAC_SEEDS):
            pycolmap.set_random_seed(k)
            sim3 = pycolmap.align_reconstruction_to_locations(res.reconstruction, res.names,
                                                              geo, 3, ransac)
            if sim3 is not None:
                M = np.asarray(sim3.matrix())
                sc = float(np.cbrt(np.linalg.det(M[:, :3])))
                draws.append(_metrics(sc, M[:, :3] / sc, M[:, 3], res, truth, s_true, R_true))
        t_colmap = (time.perf_counter() - t0) / COLMAP_RANSAC_SEEDS
        if not draws:
            out.append({"seed": seed, "route": "colmap", "failed": True})
        else:
            # (every metric is an error >= 0)
            med = {k: float(np.median([d[k] for d in draws])) for k in draws[0]}
            spread = {f"{k}_range": [round(min(d[k] for d in draws), 3),
                                     round(max(d[k] for d in draws), 3)]
                      for k in ("scale_error_pct", "camera_rmse_m")}
            out.append({"seed": seed, "route": "colmap", "registered": len(res.names), **med,
                        "ransac_seeds": len(draws),
                        "failed_draws": COLMAP_RANSAC_SEEDS - len(draws), **spread,
                        "seconds_after_sfm": round(t_colmap, 3)})
        for route, use_log, geotags in (("fusemap_photos", False, False),
                                        ("fusemap_log", True, True),
                                        ("fusemap_log_no_geotags", True, False)):
            opts = run_stage.RunOptions(render_view=False, geotags_in_fusion=geotags)
            p2 = Project(proj.root, Path(tmp) / f"out_{route}")
            t0 = time.perf_counter()
            rep = run_stage.run(p2, opts, sfm_result=res, use_log=use_log, use_cache=False)
            t_rest = time.perf_counter() - t0
            # the run's similarity maps SfM to ENU about its own origin; express it in the
            # simulator's ENU (the truth's frame) through geodetic coordinates
            cams = json.loads((p2.out_dir / "cameras.geojson").read_text())["features"]
            by_name = {f["properties"]["image"]: f for f in cams}
            est = []
            for n in res.names:
                lon, lat, h = by_name[n]["geometry"]["coordinates"]
                est.append(pymap3d.geodetic2enu(lat, lon, h, *o))
            est = np.array(est)
            s, R, t = umeyama(res.centres, est)  # exact: est is a similarity of the centres
            # the cameras' own sigma (cameras.geojson) against their error, per axis
            sig = np.array([[by_name[n]["properties"][k] for k in ("sigma_e_m", "sigma_n_m",
                                                                   "sigma_u_m")]
                            for n in res.names])
            by_true = {c["image"]: c for c in truth["cameras"]}
            err = est - np.array([by_true[n]["centre_enu_m"] for n in res.names])
            row = {"seed": seed, "route": route, "registered": len(res.names),
                   **_metrics(s, R, t, res, truth, s_true, R_true),
                   "seconds_after_sfm": round(t_rest, 3), "sfm_seconds": round(t_sfm, 3),
                   # issue 11: the scale's own sigma and whether the positions fix it, and the
                   # focal-length rule (pipeline.photos.intrinsics)
                   "scale_sigma_rel": round(rep["georeference"]["scale_sigma_rel"], 5),
                   "scale_observable": rep["georeference"]["scale_observable"],
                   "focal_held": rep["sfm"].get("focal_held"),
                   "focal_refined_px": rep["sfm"].get("focal_refined_px"),
                   "radial": rep["sfm"].get("radial"),
                   "focal_px": rep["sfm"].get("focal_px"),
                   "warnings": len(rep["warnings"]),
                   "camera_sigma_median_m": np.median(sig, axis=0).round(3).tolist(),
                   "camera_cov2": np.mean(np.abs(err) <= 2 * sig, axis=0).round(3).tolist(),
                   "camera_mean_error_m": err.mean(axis=0).round(3).tolist(),
                   "camera_error_spread_m": err.std(axis=0).round(3).tolist(),
                   "camera_shared_error_m": rep["georeference"].get(
                       "position_shared_error_m")}
            if use_log:
                row["time_offset_error_ms"] = round(
                    1000 * abs(rep["time_offset_s"] - truth["time_offset_s"]), 3)
                C = np.asarray(rep["camera_from_device"])
                Ct = np.asarray(truth["camera_from_device"])
                row["camera_from_device_error_deg"] = round(
                    float(np.degrees(np.linalg.norm(log_so3(C @ Ct.T)))), 4)
            out.append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3, help="how many seeds")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="the first seed (the issue's sets are 0, 1 and 2)")
    a = ap.parse_args()
    rows = []
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        for row in bench_seed(seed):
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary: dict = {"summary": True}
    for route in ("colmap", "fusemap_photos", "fusemap_log", "fusemap_log_no_geotags"):
        r = [x for x in rows if x["route"] == route and not x.get("failed")]
        if r:
            summary[route] = {k: round(float(np.median([x[k] for x in r])), 4) for k in (
                "up_error_deg", "camera_rmse_m", "scale_error_pct")}
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
