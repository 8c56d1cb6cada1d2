"""Fusion accuracy and speed: fusemap's engines against GTSAM (CombinedImuFactor + GPSFactor, LM,
plain and Huber) on the same simulated logs.  One JSON line per (scenario, seed).

fusemap modes (``--modes``): ``default`` (the joint inertial chain: motion, IMU biases as random
walks, heading mixture), ``blocks`` (the previous default engine, per-axis mixture blocks, run at
its old 20 Hz), ``paper`` (a rigid body per sample) and ``nozupt`` (default without
zero-velocity updates).

Per mode ``M`` a row holds (``fusemap_M_*``):

* ``rmse_m`` / ``rmse_h_m`` / ``rmse_v_m``: 3-D, horizontal and vertical position RMSE at the GNSS
  fix times (the fused track linearly interpolated there) against the simulator's truth;
* ``cov2_e`` / ``cov2_n`` / ``cov2_u``: 2-sigma coverage per axis, the share of rigid bodies
  whose |error| < 2 sigma_enu on that axis (truth interpolated at the rigid-body times; the
  Gaussian value is 0.954);
* ``heading_err_end_deg``: |wrapped heading(end) - true heading(end)| (``heading_of``: the
  heading of the device's tilt-free frame), ``heading_sigma_end_deg`` its reported 1-sigma,
  ``heading_resolved`` whether the fusion reported the heading as resolved;
* ``s`` (wall time of ``fuse_local``), ``status``, ``n_warnings``, ``rejected_3d``;
* default mode only: ``accel_bias_end`` / ``gyro_bias_end_rad_s`` (the estimate at the last rigid
  body), the truth at the last IMU sample (``truth_*``) and the error, absolute (norm) and
  relative (norm of the error / norm of the truth; ``None`` when the truth bias is zero).

GTSAM (``gtsam_plain_*`` / ``gtsam_huber_*``): ``benchmarks/gtsam_baseline.solve`` with
``bias_model="combined"`` (a bias node per keyframe, CombinedImuFactor's random walk): the
simulator's random-walk sigmas when it drifts, else the phone defaults; RMSE (3-D, at the fix
times), heading error at the end, seconds.  ``better_gtsam`` = min of the two GTSAM RMSEs,
``ratio`` = fusemap default RMSE / better_gtsam.  Neither solver is given the true orientation.

Plus one row for an independent project folder (``--independent DIR``, or the environment's
``FUSEMAP_INDEPENDENT_LOG``; the row is skipped without one), scored against its ``truth.csv``
the same way; fusemap runs ``pipeline.stages.fuse.fuse_streams`` on ``load_log``'s streams).

From the repository root (it imports ``benchmarks.gtsam_baseline`` and ``benchmarks.independent``):

    python -m benchmarks.bench_fusion [--quick] [--seeds N] [--scenarios A,B] \
        [--modes default,blocks] [--no-gtsam] [--json-out FILE] [--png DIR]

``python benchmarks/fusion_table.py FILE`` renders the rows as a markdown table and checks the bars.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import gtsam_baseline, independent
from fusion_core.rotation import heading_of
from pipeline.project import Project
from pipeline.simulate.walk import (
    PHONE_ACCEL_BIAS_RW,
    PHONE_GYRO_BIAS_RW,
    SimulationOptions,
    simulate,
)
from pipeline.stages.fuse import FuseOptions, fuse_local, fuse_streams, load_log

#: the independent log's folder (a simulator that is not fusemap's, with truth.csv), if set
INDEPENDENT_DEFAULT = Path(os.environ["FUSEMAP_INDEPENDENT_LOG"]) \
    if os.environ.get("FUSEMAP_INDEPENDENT_LOG") else None
INDEPENDENT_NAME = "independent_walk_arc_biased"
ALL_MODES = ("default", "blocks", "paper", "nozupt")

_DEG = float(np.deg2rad(1.0))
_BIAS_A = (0.05, -0.03, 0.02)  # m/s^2
_BIAS_G = tuple(float(np.deg2rad(x)) for x in (0.03, -0.02, 0.01))  # 0.03, -0.02, 0.01 deg/s

#: (name, SimulationOptions keywords, seeds); seeds None = the --seeds default (0, 1, 2)
SCENARIOS: list[tuple[str, dict[str, Any], tuple[int, ...] | None]] = [
    ("stationary_60s", dict(scenario="stationary"), None),
    ("walk_120s", dict(scenario="walk"), None),
    ("walk_120s_outliers10", dict(scenario="walk", outlier_fraction=0.1), None),
    ("walk_120s_gap30", dict(scenario="walk", gap=(50.0, 30.0)), None),
    ("start_in_motion", dict(scenario="walk", start_still_s=0.0), None),
    ("cruise_180s", dict(scenario="cruise"), None),
    ("ellipse_120s", dict(scenario="ellipse"), None),
    ("ellipse_120s_gap35", dict(scenario="ellipse", gap=(60.0, 35.0)), None),
    ("walk_59hz", dict(scenario="walk", accel_hz=59.0, gyro_hz=59.0), None),
    ("walk_bias_const", dict(scenario="walk", accel_bias_m_s2=_BIAS_A, gyro_bias_rad_s=_BIAS_G),
     None),
    ("walk_bias_drift", dict(scenario="walk", accel_bias_m_s2=_BIAS_A, gyro_bias_rad_s=_BIAS_G,
                             accel_bias_rw=PHONE_ACCEL_BIAS_RW, gyro_bias_rw=PHONE_GYRO_BIAS_RW),
     None),
    ("ellipse_bias_0.1", dict(scenario="ellipse", accel_bias_m_s2=(0.1, 0.0, 0.0),
                              gyro_bias_rad_s=(0.0, 0.0, 0.05 * _DEG)), None),
    ("walk_600s", dict(scenario="walk", duration_s=600.0), (0,)),
    # a car around blocks at 10-15 m/s, slowing in the turns (the Galaxy drive's kind of log)
    ("drive_180s", dict(scenario="drive"), None),
    # the same at Galaxy rates, moving from the first sample, with drifting residual biases
    ("drive_59hz_moving_drift", dict(scenario="drive", accel_hz=59.0, gyro_hz=59.0,
                                     start_still_s=0.0, accel_bias_m_s2=_BIAS_A,
                                     gyro_bias_rad_s=_BIAS_G, accel_bias_rw=PHONE_ACCEL_BIAS_RW,
                                     gyro_bias_rw=PHONE_GYRO_BIAS_RW), None),
    # more outliers than the 10 % the fix check allows, no standing start, drifting biases:
    # the status must say "many fixes rejected", not "diverged", when the track is right
    ("walk_outliers15_moving_drift", dict(scenario="walk", outlier_fraction=0.15,
                                          start_still_s=0.0, accel_bias_m_s2=_BIAS_A,
                                          gyro_bias_rad_s=_BIAS_G,
                                          accel_bias_rw=PHONE_ACCEL_BIAS_RW,
                                          gyro_bias_rw=PHONE_GYRO_BIAS_RW), None),
]
#: what --quick runs (seed 0 only)
QUICK = ("stationary_60s", "walk_120s", "walk_120s_outliers10", "walk_120s_gap30",
         "start_in_motion", "ellipse_120s", "walk_bias_const")


# --------------------------------------------------------------------------------------------
# scoring helpers
# --------------------------------------------------------------------------------------------

def _interp(t_src, x_src, t):
    return np.column_stack([np.interp(t, t_src, x_src[:, k]) for k in range(3)])


def _rmse(d: np.ndarray) -> float:
    d = np.asarray(d, float).reshape(len(d), -1)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def _r(x: float | None, nd: int = 3) -> float | None:
    if x is None or not np.isfinite(x):
        return None
    return round(float(x), nd)


def _nearest(t_ref: np.ndarray, t: float) -> int:
    """Index of the sample of t_ref (sorted) nearest to t."""
    i = int(np.clip(np.searchsorted(t_ref, t), 1, t_ref.size - 1))
    return i if abs(t_ref[i] - t) < abs(t_ref[i - 1] - t) else i - 1


def _heading_err_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    d = float(heading_of(R_est)) - float(heading_of(R_true))
    return float(abs(np.degrees(np.angle(np.exp(1j * d)))))


class Truth:
    """Truth track: times (same clock as the solver's), ENU positions, world_from_device."""

    def __init__(self, t_s, enu_m, world_from_device) -> None:
        self.t_s = np.asarray(t_s, float)
        self.enu_m = np.asarray(enu_m, float)
        self.R = np.asarray(world_from_device, float)

    def pos(self, t) -> np.ndarray:
        return _interp(self.t_s, self.enu_m, t)

    def R_at(self, t: float) -> np.ndarray:
        return self.R[_nearest(self.t_s, t)]


def score_track(truth: Truth, t_fix: np.ndarray, t_s: np.ndarray, enu_m: np.ndarray,
                R_end: np.ndarray, sigma_enu_m: np.ndarray | None = None) -> dict[str, Any]:
    """RMSE (3-D, horizontal, vertical) at the fix times, 2-sigma coverage per axis at the
    track's own nodes (those inside the truth's span), heading error at the last node."""
    ref = truth.pos(t_fix)
    d = _interp(t_s, enu_m, t_fix) - ref
    out: dict[str, Any] = {"rmse_m": _r(_rmse(d)), "rmse_h_m": _r(_rmse(d[:, :2])),
                           "rmse_v_m": _r(_rmse(d[:, 2:]))}
    if sigma_enu_m is not None:
        inside = (t_s >= truth.t_s[0]) & (t_s <= truth.t_s[-1])
        e = np.abs(enu_m[inside] - truth.pos(t_s[inside]))
        cov = np.mean(e < 2.0 * np.asarray(sigma_enu_m)[inside], axis=0)
        out.update(cov2_e=_r(cov[0]), cov2_n=_r(cov[1]), cov2_u=_r(cov[2]))
    out["heading_err_end_deg"] = _r(_heading_err_deg(R_end, truth.R_at(float(t_s[-1]))), 2)
    return out


def _bias_vectors(report: dict[str, Any]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The default engine's bias estimates at the end: accelerometer m/s^2, gyro rad/s."""
    b = report.get("imu_biases") or {}
    acc = (b.get("accelerometer") or {}).get("end_m_s2")
    gyr = (b.get("gyroscope") or {})
    gyr_rad = gyr.get("end_rad_s")
    if gyr_rad is None and gyr.get("end_deg_s") is not None:
        gyr_rad = np.radians(np.asarray(gyr["end_deg_s"], float))
    return (None if acc is None else np.asarray(acc, float),
            None if gyr_rad is None else np.asarray(gyr_rad, float))


def _bias_errors(key: str, est: np.ndarray | None, truth: np.ndarray | None,
                 nd: int) -> dict[str, Any]:
    out: dict[str, Any] = {f"{key}_end": None if est is None else np.round(est, nd).tolist(),
                           f"{key}_truth_end": None if truth is None
                           else np.round(truth, nd).tolist()}
    if est is None or truth is None:
        out[f"{key}_abs_err"] = out[f"{key}_rel_err"] = None
        return out
    err = float(np.linalg.norm(est - truth))
    tn = float(np.linalg.norm(truth))
    out[f"{key}_abs_err"] = _r(err, nd)
    out[f"{key}_rel_err"] = _r(err / tn, 3) if tn > 0 else None
    return out


def _fusemap_part(key: str, res, secs: float, truth: Truth, t_fix: np.ndarray,
                  truth_bias: tuple[np.ndarray | None, np.ndarray | None] | None
                  ) -> dict[str, Any]:
    rep = res.report
    sc = score_track(truth, t_fix, res.t_unix_s, res.enu_m, res.world_from_device[-1],
                     res.sigma_enu_m)
    out = {f"{key}_{k}": v for k, v in sc.items()}
    hd = rep.get("heading") or {}
    src = str(hd.get("source", ""))
    resolved = hd.get("resolved")
    if resolved is None:  # the blocks engine reports only a source
        resolved = not src.startswith("none")
    sig_end = hd.get("sigma_deg_end")
    if sig_end is None and res.heading_sigma_rad is not None and len(res.heading_sigma_rad):
        sig_end = float(np.degrees(res.heading_sigma_rad[-1]))
    out[f"{key}_heading_sigma_end_deg"] = _r(sig_end, 2)
    out[f"{key}_heading_resolved"] = bool(resolved)
    out[f"{key}_s"] = _r(secs)
    out[f"{key}_nodes"] = int(res.t_unix_s.size)
    out[f"{key}_status"] = rep.get("status", "converged" if rep.get("converged") else
                                   "not converged")
    out[f"{key}_n_warnings"] = len(rep.get("warnings") or [])
    if rep.get("warnings"):
        out[f"{key}_warnings"] = list(rep["warnings"])
    out[f"{key}_rejected_3d"] = rep.get("gnss_fixes_rejected_3d")
    if truth_bias is not None:
        ea, eg = _bias_vectors(rep)
        ta, tg = truth_bias
        for k, v in _bias_errors("accel_bias", ea, ta, 4).items():
            out[f"{key}_{k}"] = v
        for k, v in _bias_errors("gyro_bias", eg, tg, 6).items():
            out[f"{key}_{k}"] = v
    return out


def _fuse_options(mode: str) -> FuseOptions:
    if mode == "nozupt":
        return FuseOptions(zero_velocity=False)
    if mode == "blocks":
        return FuseOptions(mode="blocks", rate_hz=20.0)  # its old default setting
    return FuseOptions(mode=mode)


def _gtsam_part(truth: Truth, t_fix: np.ndarray, solve_args: tuple, rw: dict[str, float],
                t_shift: float = 0.0) -> dict[str, Any]:
    """CombinedImuFactor GTSAM, plain and Huber; ``t_shift`` = truth clock - solver clock."""
    out: dict[str, Any] = {}
    for robust in (None, "huber"):
        key = "gtsam_huber" if robust else "gtsam_plain"
        try:
            g = gtsam_baseline.solve(*solve_args, robust=robust, bias_model="combined",
                                     accel_bias_rw=rw["accel_bias_rw"],
                                     gyro_bias_rw=rw["gyro_bias_rw"])
        except Exception as e:  # noqa: BLE001 - a benchmark row, not a crash
            out[f"{key}_error"] = f"{type(e).__name__}: {e}"
            out[f"{key}_rmse_m"] = None
            continue
        tf = t_fix[(t_fix >= g.t_s[0] + t_shift - 1e-6) & (t_fix <= g.t_s[-1] + t_shift + 1e-6)]
        sc = score_track(truth, tf, g.t_s + t_shift, g.enu_m, g.world_from_body[-1])
        out[f"{key}_rmse_m"] = sc["rmse_m"]
        out[f"{key}_rmse_h_m"] = sc["rmse_h_m"]
        out[f"{key}_rmse_v_m"] = sc["rmse_v_m"]
        out[f"{key}_heading_err_end_deg"] = sc["heading_err_end_deg"]
        out[f"{key}_heading_sigma_end_deg"] = (None if g.heading_sigma_end_rad is None
                                               else _r(float(np.degrees(g.heading_sigma_end_rad))))
        out[f"{key}_s"] = _r(g.seconds)
        out[f"{key}_iterations"] = g.iterations
    out["gtsam_bias_rw"] = rw
    return out


def _finish(out: dict[str, Any]) -> dict[str, Any]:
    g = [float(x) for x in (out.get("gtsam_plain_rmse_m"), out.get("gtsam_huber_rmse_m"))
         if x is not None]
    out["better_gtsam"] = min(g) if g else None
    d = out.get("fusemap_default_rmse_m")
    out["ratio"] = (_r(d / out["better_gtsam"]) if d is not None and out["better_gtsam"]
                    else None)
    return out


def _run_fusemap(out: dict[str, Any], mode: str, fn, truth: Truth, t_fix: np.ndarray,
                 truth_bias) -> Any:
    key = f"fusemap_{mode}"
    t0 = time.perf_counter()
    try:
        res = fn()
    except Exception as e:  # noqa: BLE001 - report the engine's failure in the row
        out[f"{key}_error"] = f"{type(e).__name__}: {e}"
        out[f"{key}_traceback"] = traceback.format_exc()
        out[f"{key}_s"] = _r(time.perf_counter() - t0)
        print(out[f"{key}_traceback"], file=sys.stderr, flush=True)
        return None
    secs = time.perf_counter() - t0
    try:
        out.update(_fusemap_part(key, res, secs, truth, t_fix,
                                 truth_bias if mode == "default" else None))
    except Exception as e:  # noqa: BLE001 - a malformed result
        out[f"{key}_error"] = f"scoring: {type(e).__name__}: {e}"
        out[f"{key}_traceback"] = traceback.format_exc()
        print(out[f"{key}_traceback"], file=sys.stderr, flush=True)
    return res


# --------------------------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------------------------

def run_case(name: str, sopts: SimulationOptions, modes=("default", "blocks"), gtsam=True,
             png: Path | None = None) -> dict:
    sim = simulate(sopts)
    tg = sim.gnss.t_s
    truth = Truth(sim.truth_t_s, sim.truth_enu_m, sim.truth_world_from_device)
    out: dict[str, Any] = {"scenario": name, "seed": sopts.seed,
                           "duration_s": sopts.resolved_duration(),
                           "raw_gnss_rmse_m": _r(_rmse(sim.gnss.enu_m - truth.pos(tg)))}
    truth_bias = (sim.truth_accel_bias_m_s2[-1], sim.truth_gyro_bias_rad_s[-1])
    for mode in modes:
        res = _run_fusemap(out, mode, lambda m=mode: fuse_local(sim.gnss, sim.accel, sim.gyro,
                                                                _fuse_options(m)),
                           truth, tg, truth_bias)
        if png is not None and res is not None and mode == modes[0]:
            _scatter(png / f"{name}_s{sopts.seed}.png", sim.gnss.enu_m,
                     _interp(res.t_unix_s, res.enu_m, tg), truth.pos(tg), name)
    if gtsam:
        drifts = sopts.accel_bias_rw > 0 or sopts.gyro_bias_rw > 0
        rw = (dict(accel_bias_rw=sopts.accel_bias_rw or gtsam_baseline.DEFAULT_ACCEL_BIAS_RW,
                   gyro_bias_rw=sopts.gyro_bias_rw or gtsam_baseline.DEFAULT_GYRO_BIAS_RW)
              if drifts else dict(accel_bias_rw=gtsam_baseline.DEFAULT_ACCEL_BIAS_RW,
                                  gyro_bias_rw=gtsam_baseline.DEFAULT_GYRO_BIAS_RW))
        out.update(_gtsam_part(truth, tg, (sim.accel.t_s, sim.accel.f_m_s2, sim.gyro.t_s,
                                           sim.gyro.w_rad_s, tg, sim.gnss.enu_m,
                                           sim.gnss.sigma_m), rw))
    return _finish(out)


def run_independent(path: Path, modes=("default", "blocks"), gtsam=True) -> dict:
    data = independent.load_project(path)
    if data["truth"] is None:
        raise ValueError(f"{path}: no truth.csv")
    tr = data["truth"]
    truth = Truth(tr["t_s"], tr["enu_m"], tr["world_from_device"])
    t_fix = data["gnss_t_s"]
    meta = data["truth_meta"] or {}
    rb = meta.get("imu", {}).get("residual_bias_after_calibration") or {}
    # truth.json gives one residual bias (the constant part; the log drifts about it)
    truth_bias = (None if rb.get("acc_bias_m_s2") is None else np.asarray(rb["acc_bias_m_s2"]),
                  None if rb.get("gyro_bias_rad_s") is None else np.asarray(rb["gyro_bias_rad_s"]))
    drifts = meta.get("imu", {}).get("bias_drifts")
    out: dict[str, Any] = {"scenario": INDEPENDENT_NAME, "seed": None, "path": str(path),
                           "duration_s": meta.get("duration_s"),
                           "raw_gnss_rmse_m": _r(independent.raw_gnss_rmse(data)),
                           "truth_bias_note": "truth.json residual bias (constant part; "
                                              f"bias_drifts={drifts})",
                           "anchors_rmse_m": meta.get("anchors_rmse_m")}
    project = Project(Path(path))
    streams = load_log(project)[0]
    for mode in modes:
        opts = _fuse_options(mode)
        res = _run_fusemap(out, mode, lambda o=opts: fuse_streams(streams, o), truth,
                           t_fix, truth_bias)
        if res is not None:
            # score only at the fixes inside the fused span (np.interp would clamp)
            tf = t_fix[(t_fix >= res.t_unix_s[0]) & (t_fix <= res.t_unix_s[-1])]
            if tf.size != t_fix.size:
                sc = score_track(truth, tf, res.t_unix_s, res.enu_m, res.world_from_device[-1])
                for k in ("rmse_m", "rmse_h_m", "rmse_v_m"):
                    out[f"fusemap_{mode}_{k}"] = sc[k]
    if gtsam:
        t0 = float(t_fix[0])  # the solver works on times relative to the first fix
        sig = independent._gnss_sigmas(data, "fusemap")
        args = (data["accel_t_s"] - t0, data["accel_m_s2"], data["gyro_t_s"] - t0,
                data["gyro_rad_s"], t_fix - t0, data["gnss_enu_m"], sig)
        rw = dict(accel_bias_rw=gtsam_baseline.DEFAULT_ACCEL_BIAS_RW,
                  gyro_bias_rw=gtsam_baseline.DEFAULT_GYRO_BIAS_RW)
        out.update(_gtsam_part(truth, t_fix, args, rw, t_shift=t0))
    return _finish(out)


def _scatter(path: Path, gnss, fused, truth, title: str) -> None:
    import matplotlib  # heavy: loaded only with --png

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the headless backend

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axs = plt.subplots(1, 2, figsize=(11, 5), dpi=100)
    for ax, (i, j, lab) in zip(axs, [(0, 1, "Y (north)"), (0, 2, "Z (up)")], strict=True):
        ax.scatter(gnss[:, i] - truth[:, i], gnss[:, j] - truth[:, j], marker="x", c="0.6",
                   s=16, label="raw GNSS")
        ax.scatter(fused[:, i] - truth[:, i], fused[:, j] - truth[:, j], marker="+",
                   c="tab:blue", s=16, label="fused")
        ax.set_xlabel("X (east) error, m")
        ax.set_ylabel(f"{lab} error, m")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{title}: errors of raw GNSS and fused positions (cf. paper Fig. 4)")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def _csv(s: str | None) -> list[str] | None:
    return None if s is None else [x.strip() for x in s.split(",") if x.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"seed 0 only, scenarios {', '.join(QUICK)}")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    ap.add_argument("--scenarios", default=None,
                    help="comma-separated scenario names (also " + INDEPENDENT_NAME + ")")
    ap.add_argument("--modes", default="default,blocks",
                    help=f"comma-separated fusemap modes ({', '.join(ALL_MODES)})")
    ap.add_argument("--no-gtsam", action="store_true", help="skip the GTSAM anchor")
    ap.add_argument("--independent", type=Path, default=INDEPENDENT_DEFAULT,
                    help="the independent log's folder (default: $FUSEMAP_INDEPENDENT_LOG; skipped "
                         "if missing)")
    ap.add_argument("--json-out", type=Path, default=None, help="also write all rows here")
    ap.add_argument("--png", type=Path, default=None, help="write scatter plots here")
    a = ap.parse_args()

    modes = tuple(_csv(a.modes) or ())
    bad = [m for m in modes if m not in ALL_MODES]
    if bad:
        ap.error(f"unknown mode(s) {bad}: choose from {ALL_MODES}")
    known = [n for n, _, _ in SCENARIOS] + [INDEPENDENT_NAME]
    wanted = _csv(a.scenarios)
    if wanted is not None:
        bad = [n for n in wanted if n not in known]
        if bad:
            ap.error(f"unknown scenario(s) {bad}: choose from {known}")
    elif a.quick:
        wanted = list(QUICK)
    else:
        wanted = known
    seeds_default = (0,) if a.quick else tuple(range(a.seeds))

    # warm up: load the compiled kernels and start the thread pool before anything is timed
    warm = simulate(SimulationOptions(scenario="walk", duration_s=12.0, seed=99))
    for mode in modes:
        try:
            fuse_local(warm.gnss, warm.accel, warm.gyro, _fuse_options(mode))
        except Exception:  # noqa: BLE001 - the real runs report it
            traceback.print_exc()

    rows: list[dict] = []
    fh = None
    if a.json_out is not None:
        a.json_out.parent.mkdir(parents=True, exist_ok=True)
        fh = a.json_out.open("w")

    def emit(row: dict) -> None:
        rows.append(row)
        line = json.dumps(row)
        print(line, flush=True)
        if fh is not None:
            fh.write(line + "\n")
            fh.flush()

    for name, kw, seeds in SCENARIOS:
        if name not in wanted:
            continue
        for seed in (seeds if seeds is not None and not a.quick else seeds_default):
            emit(run_case(name, SimulationOptions(seed=seed, **kw), modes,
                          gtsam=not a.no_gtsam, png=a.png))
    if INDEPENDENT_NAME in wanted:
        if a.independent is not None and a.independent.is_dir():
            try:
                emit(run_independent(a.independent, modes, gtsam=not a.no_gtsam))
            except Exception as e:  # noqa: BLE001
                emit({"scenario": INDEPENDENT_NAME, "error": f"{type(e).__name__}: {e}",
                      "traceback": traceback.format_exc()})
        else:
            print(f"skipping {INDEPENDENT_NAME}: {a.independent} not found", file=sys.stderr)
    if fh is not None:
        fh.close()


if __name__ == "__main__":
    main()
