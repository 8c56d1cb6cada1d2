"""The GTSAM baseline on project folders written by an independent simulator (or a real phone).

A project folder holds a Sensor Logger export in ``sensors/`` and, optionally,
``calibration.toml``; a simulated one also holds its ground truth beside them:

* ``truth.csv``: ``time_unix_s,e_m,n_m,u_m,qx,qy,qz,qw``: position (ENU metres about
  ``truth.json``'s ``enu_origin``) and the world_from_device quaternion (ENU world);
* ``truth.json``: ``enu_origin``, the simulator's noise figures, residual biases and the
  anchors (``anchors_rmse_m``) other solvers reached.

:func:`load_project` reads the folder with fusemap's own reader (``pipeline.stages.fuse.load_log``:
format detection, calibration) and its GNSS conversion (``pipeline.stages.fuse.gnss_enu``: ENU
about the
first fix, horizontal accuracy read as a 68 % radius); :func:`gtsam_on_project` runs
:func:`benchmarks.gtsam_baseline.solve` on it and scores the result against the truth.

GNSS sigma convention (``gnss_sigma``): ``"fusemap"`` takes fusemap's per-axis sigmas
(horizontal = ``horizontalAccuracy / 1.51``, the 68 % radius of a 2-D Gaussian; vertical =
``verticalAccuracy``); ``"accuracy"`` takes the reported accuracies as per-axis sigmas
(horizontal = ``horizontalAccuracy``), which is what some simulators write.

From the repository root (it imports ``benchmarks.gtsam_baseline``):

    python -m benchmarks.independent DATA/independent/walk_arc_biased
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
from scipy.spatial.transform import Rotation

from benchmarks import gtsam_baseline
from pipeline.project import Project
from pipeline.stages.fuse import FuseOptions, gnss_enu, load_log

GNSS_SIGMA_CONVENTIONS = ("fusemap", "accuracy")


def _ecef_from_enu(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Rotation whose columns are the local east, north and up axes in ECEF."""
    la, lo = np.deg2rad(lat_deg), np.deg2rad(lon_deg)
    sl, cl, so, co = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
    return np.array([[-so, -sl * co, cl * co],
                     [co, -sl * so, cl * so],
                     [0.0, cl, sl]])


def _read_truth(root: Path, origin: dict[str, float]) -> tuple[dict | None, dict | None]:
    """``truth.csv`` moved into the fusion's ENU frame (about ``origin``), and ``truth.json``."""
    meta = None
    if (root / "truth.json").is_file():
        meta = json.loads((root / "truth.json").read_text())
    if not (root / "truth.csv").is_file():
        return None, meta
    rows = np.loadtxt(root / "truth.csv", delimiter=",", skiprows=1, ndmin=2)
    t, enu, quat = rows[:, 0], rows[:, 1:4], rows[:, 4:8]
    world_from_device = Rotation.from_quat(quat).as_matrix()  # scipy: (x, y, z, w)
    o = (meta or {}).get("enu_origin", origin)
    if o != origin:
        lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2],
                                           o["lat_deg"], o["lon_deg"], o["h_m"])
        e, n, u = pymap3d.geodetic2enu(lat, lon, h, origin["lat_deg"], origin["lon_deg"],
                                       origin["h_m"])
        enu = np.column_stack([e, n, u])
        # the two tangent planes differ by a small rotation: carry the orientations along
        fus_from_truth = (_ecef_from_enu(origin["lat_deg"], origin["lon_deg"]).T
                          @ _ecef_from_enu(o["lat_deg"], o["lon_deg"]))
        world_from_device = fus_from_truth @ world_from_device
    truth = {"t_s": t, "enu_m": enu, "world_from_device": world_from_device,
             "quat_xyzw": Rotation.from_matrix(world_from_device).as_quat()}
    return truth, meta


def load_project(path: str | Path) -> dict[str, Any]:
    """Read a project folder the way fusemap does, plus its truth if it has one.

    Returns a dict (times are UTC unix seconds, ENU is about ``origin``, the first GNSS fix):

    * ``accel_t_s`` (n,), ``accel_m_s2`` (n,3): calibrated specific force, device axes;
    * ``gyro_t_s`` (m,), ``gyro_rad_s`` (m,3): calibrated body rates;
    * ``gnss_t_s`` (k,), ``gnss_enu_m`` (k,3), ``gnss_sigma_m`` (k,3): fixes and fusemap's
      per-axis sigmas (``pipeline.stages.fuse.gnss_enu``); ``gnss_accuracy_m`` (k,2): the reported
      horizontal and vertical accuracies (NaN where the log has none);
    * ``origin``: ``lat_deg``, ``lon_deg``, ``h_m``;
    * ``truth``: ``None`` or ``t_s``, ``enu_m`` (about ``origin``), ``world_from_device``
      (N,3,3) and ``quat_xyzw`` (N,4), ENU world;
    * ``truth_meta``: ``truth.json`` as a dict, or ``None``;
    * ``log_report``: the reader's report part (formats, rejected rows, calibration used).
    """
    project = Project(Path(path))
    streams, part = load_log(project)
    acc, gyr, gnss = streams.accel, streams.gyro, streams.gnss
    if acc is None or gyr is None or gnss is None:
        missing = [k for k, s in (("accel", acc), ("gyro", gyr), ("gnss", gnss)) if s is None]
        raise ValueError(f"{project.root}: the log has no {', '.join(missing)} stream")
    origin, enu, sigma = gnss_enu(gnss, FuseOptions())
    truth, meta = _read_truth(project.root, origin)
    return {
        "path": str(project.root),
        "accel_t_s": np.asarray(acc[0], float),
        "accel_m_s2": np.asarray(acc[1], float),
        "gyro_t_s": np.asarray(gyr[0], float),
        "gyro_rad_s": np.asarray(gyr[1], float),
        "gnss_t_s": np.asarray(gnss.t_s, float),
        "gnss_enu_m": enu,
        "gnss_sigma_m": sigma,
        "gnss_accuracy_m": np.column_stack([gnss.horizontal_accuracy_m,
                                            gnss.vertical_accuracy_m]),
        "origin": origin,
        "truth": truth,
        "truth_meta": meta,
        "log_report": part,
    }


def _gnss_sigmas(data: dict[str, Any], convention: str) -> np.ndarray:
    if convention == "fusemap":
        return data["gnss_sigma_m"]
    if convention != "accuracy":
        raise ValueError(f"gnss_sigma must be one of {GNSS_SIGMA_CONVENTIONS}, not {convention!r}")
    sig = data["gnss_sigma_m"].copy()  # fusemap's fallbacks where an accuracy is missing
    hacc, vacc = data["gnss_accuracy_m"].T
    ok_h = np.isfinite(hacc) & (hacc > 0)
    sig[ok_h, 0] = sig[ok_h, 1] = hacc[ok_h]
    ok_v = np.isfinite(vacc) & (vacc > 0)
    sig[ok_v, 2] = vacc[ok_v]
    return sig


def _interp3(t_src: np.ndarray, x_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, t_src, x_src[:, k]) for k in range(3)])


def _rmse(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def _bias_summary(b: np.ndarray | None) -> dict[str, list[float]] | None:
    """First, mean and last keyframe value of an (n,3) bias track."""
    if b is None:
        return None
    return {"first": b[0].tolist(), "mean": b.mean(axis=0).tolist(), "last": b[-1].tolist()}


def raw_gnss_rmse(path_or_data: str | Path | dict[str, Any]) -> float:
    """3-D RMSE of the raw GNSS fixes against the truth (needs ``truth.csv``)."""
    data = path_or_data if isinstance(path_or_data, dict) else load_project(path_or_data)
    truth = data["truth"]
    if truth is None:
        raise ValueError(f"{data['path']}: no truth.csv")
    ref = _interp3(truth["t_s"], truth["enu_m"], data["gnss_t_s"])
    return _rmse(data["gnss_enu_m"] - ref)


def gtsam_on_project(path_or_data: str | Path | dict[str, Any], robust: str | None = None,
                     bias_model: str = "constant", *, gnss_sigma: str = "fusemap",
                     **solve_kw: Any) -> dict[str, Any]:
    """Run the GTSAM baseline on a project folder and score it against its truth.

    ``path_or_data``: a project folder or what :func:`load_project` returned for one (to read
    it once for several runs).  ``robust`` (``None`` / ``"huber"``), ``bias_model``
    (:data:`benchmarks.gtsam_baseline.BIAS_MODELS`) and ``solve_kw`` go to
    :func:`benchmarks.gtsam_baseline.solve`; ``gnss_sigma`` is the GNSS sigma convention
    (:data:`GNSS_SIGMA_CONVENTIONS`, see the module docstring).  The solver gets no truth.

    Returns a dict: ``rmse_m`` (3-D, at the GNSS fix times inside the solved span, against the
    truth linearly interpolated; ``None`` without truth), ``raw_gnss_rmse_m`` (the same fixes,
    unfused), ``n_fixes``, ``accel_bias_m_s2`` / ``gyro_bias_rad_s`` (``first``, ``mean``,
    ``last`` keyframe value; all equal for the constant model), ``truth_residual_bias``
    (``truth.json``'s, if any), ``seconds`` (GTSAM's preintegration + build + optimisation),
    ``iterations``, ``final_error``, ``keyframes`` and the settings used.
    """
    data = path_or_data if isinstance(path_or_data, dict) else load_project(path_or_data)
    t0 = float(data["gnss_t_s"][0])  # solve on times relative to the first fix
    res = gtsam_baseline.solve(
        data["accel_t_s"] - t0, data["accel_m_s2"], data["gyro_t_s"] - t0, data["gyro_rad_s"],
        data["gnss_t_s"] - t0, data["gnss_enu_m"], _gnss_sigmas(data, gnss_sigma),
        robust=robust, bias_model=bias_model, **solve_kw)
    tg = data["gnss_t_s"] - t0
    inside = (tg >= res.t_s[0] - 1e-6) & (tg <= res.t_s[-1] + 1e-6)
    out: dict[str, Any] = {
        "path": data["path"],
        "bias_model": res.bias_model,
        "robust": robust,
        "gnss_sigma": gnss_sigma,
        "rmse_m": None,
        "raw_gnss_rmse_m": None,
        "n_fixes": int(inside.sum()),
    }
    truth = data["truth"]
    if truth is not None:
        ref = _interp3(truth["t_s"] - t0, truth["enu_m"], tg[inside])
        out["rmse_m"] = _rmse(_interp3(res.t_s, res.enu_m, tg[inside]) - ref)
        out["raw_gnss_rmse_m"] = _rmse(data["gnss_enu_m"][inside] - ref)
    out["accel_bias_m_s2"] = _bias_summary(res.accel_bias_m_s2)
    out["gyro_bias_rad_s"] = _bias_summary(res.gyro_bias_rad_s)
    meta = data["truth_meta"] or {}
    out["truth_residual_bias"] = meta.get("imu", {}).get("residual_bias_after_calibration")
    out.update(seconds=res.seconds, iterations=res.iterations, final_error=res.final_error,
               keyframes=int(res.t_s.size))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description="GTSAM baseline on an independent project folder "
                                             "(prints JSON lines)")
    ap.add_argument("project", type=Path)
    ap.add_argument("--gnss-sigma", choices=GNSS_SIGMA_CONVENTIONS, default="fusemap")
    args = ap.parse_args()
    t = time.perf_counter()
    data = load_project(args.project)
    load_s = time.perf_counter() - t
    anchors = (data["truth_meta"] or {}).get("anchors_rmse_m")
    head = {"project": data["path"], "load_s": round(load_s, 3), "anchors_rmse_m": anchors}
    if data["truth"] is not None:
        head["raw_gnss_rmse_m"] = round(raw_gnss_rmse(data), 3)
    print(json.dumps(head), flush=True)
    for bias_model in gtsam_baseline.BIAS_MODELS:
        for robust in (None, "huber"):
            r = gtsam_on_project(data, robust, bias_model, gnss_sigma=args.gnss_sigma)
            row = {k: r[k] for k in ("bias_model", "robust", "gnss_sigma", "rmse_m", "n_fixes",
                                     "seconds", "iterations", "keyframes")}
            row["rmse_m"] = None if r["rmse_m"] is None else round(r["rmse_m"], 3)
            row["seconds"] = round(r["seconds"], 3)
            row["accel_bias_mean_m_s2"] = np.round(r["accel_bias_m_s2"]["mean"], 4).tolist()
            row["gyro_bias_mean_rad_s"] = np.round(r["gyro_bias_rad_s"]["mean"], 6).tolist()
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
