"""The inertial engine driver (the ``default`` mode): one joint chain of rigid bodies with
position, velocity, orientation and both IMU biases, the heading a mixture
(:mod:`fusion_core.inertial`), fed the fixes, zero-velocity and gyro-at-rest nodes, the fixes'
velocities and the headings; and its part of report.json.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion_core import AngularRate, Headings, PositionFixes, SpecificForce
from fusion_core.graph import VelocityFixes
from fusion_core.inertial import (
    ImuSamples,
    InertialEngine,
    InertialMeasurements,
    InertialOptions,
    InertialStatus,
)
from fusion_core.rotation import heading_of
from fusion_core.summarise import hand_held_still, zero_velocity
from pipeline.progress import progress
from pipeline.stages.fix_check import fix_agreement, widen_for_correlation
from pipeline.stages.fuse_types import FuseOptions, FuseResult, FusionEngine, FusionStatus
from pipeline.stages.steps import detect_steps

__all__ = ["fuse_inertial", "gyro_at_rest"]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: the steps that make a log a walker's (then a phone held still is the walker standing)
MIN_WALK_STEPS = 10


def gyro_at_rest(gyro: AngularRate, t_s: NDArray[np.float64], sigma_rad_s: float,
                 half_window_s: float = 0.25, floor_rad_s: float = float(np.radians(0.002))
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Where the phone is at rest its gyro reads its own bias: the mean reading of the
    window around each rest node, one-sigma sigma / sqrt(n) (and a floor for slow motion the
    rest test cannot see).  Nodes closer than the window to the previous one are skipped so
    that no sample counts twice."""
    keep: list[int] = []
    last = -np.inf
    for i, t in enumerate(t_s):
        if t - last >= 2 * half_window_s:
            keep.append(i)
            last = t
    ts = t_s[keep]
    lo = np.searchsorted(gyro.t_s, ts - half_window_s)
    hi = np.searchsorted(gyro.t_s, ts + half_window_s)
    n = hi - lo
    ok = n >= 5
    cs = np.vstack([np.zeros((1, 3)), np.cumsum(gyro.w_rad_s, axis=0)])
    mean = (cs[hi] - cs[lo]) / np.maximum(n, 1)[:, None]
    sig = np.sqrt(sigma_rad_s**2 / np.maximum(n, 1) + floor_rad_s**2)
    return ts[ok], mean[ok], np.repeat(sig[ok, None], 3, axis=1)




def _overruled(zv: VelocityFixes, velocities: VelocityFixes | None) -> VelocityFixes:
    """``zv`` without the nodes within 1.5 s of a fix's velocity: a fix showing speed
    overrules a quiet IMU (a smooth drive is not rest)."""
    if velocities is None or not velocities.t_s.size or not zv.t_s.size:
        return zv
    near = np.abs(velocities.t_s[np.clip(np.searchsorted(velocities.t_s, zv.t_s), 0,
                                         velocities.t_s.size - 1)] - zv.t_s) < 1.5
    sig = zv.sigma_m_s if np.ndim(zv.sigma_m_s) == 1 else zv.sigma_m_s[~near]
    return VelocityFixes(zv.t_s[~near], zv.enu_m_s[~near], sig)


def fuse_inertial(fixes: PositionFixes, accel: SpecificForce, gyro: AngularRate,
                  options: FuseOptions, t0: float, origin: dict[str, float],
                  headings: Headings | None = None, headings_source: str = "external headings",
                  velocities: VelocityFixes | None = None) -> FuseResult:
    """The default fusion: one joint chain of rigid bodies (position, velocity, orientation
    and both IMU biases) with the heading as a mixture (:mod:`fusion_core.inertial`)."""
    t_start = time.perf_counter()
    io_ = InertialOptions(
        rate_hz=options.rate_hz, accel_sigma_m_s2=options.accel_sigma_m_s2,
        gyro_sigma_rad_s=options.gyro_sigma_rad_s,
        accel_bias_sigma_m_s2=options.accel_bias_sigma_m_s2,
        gyro_bias_sigma_rad_s=float(np.radians(options.gyro_bias_sigma_deg_s)),
        accel_bias_rw=options.accel_bias_rw,
        gyro_bias_rw=float(np.radians(options.gyro_bias_rw_deg_s)),
        gnss_outlier_prob=options.gnss_outlier_prob, n_headings=options.heading_kernels,
        max_imu_gap_s=options.max_imu_gap_s, threads=options.threads,
        heading_outlier_prob=headings.outlier_prob if headings is not None else 0.05)
    imu = ImuSamples(accel.t_s, accel.f_m_s2, gyro.t_s, gyro.w_rad_s)
    # zero-velocity constant nodes where the IMU is quiet and the GNSS does not move
    vt, vz, vs = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    n_zv = n_hh = 0
    gt, gz, gs = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    if options.zero_velocity:
        lo, hi = max(accel.t_s[0], gyro.t_s[0]), min(accel.t_s[-1], gyro.t_s[-1])
        grid = np.arange(lo, hi, 1.0 / options.rate_hz)
        zv = _overruled(zero_velocity(accel, gyro, grid, fixes=fixes), velocities)
        # a hand-held phone held still (its walker standing) is near rest too, looser; only
        # in a walker's log (steps found, looked for only then): a smooth slow ride looks
        # held still too
        hh = VelocityFixes(np.zeros(0), np.zeros((0, 3)), np.zeros(3))
        if options.hand_held_still:
            held = _overruled(hand_held_still(accel, gyro, grid, fixes=fixes,
                                              exclude_s=zv.t_s), velocities)
            if held.t_s.size and \
                    detect_steps(accel.t_s, accel.f_m_s2).count >= MIN_WALK_STEPS:
                hh = held
        o = np.argsort(np.r_[zv.t_s, hh.t_s], kind="stable")
        vt = np.r_[zv.t_s, hh.t_s][o]
        vz = np.zeros((vt.size, 3))
        vs = np.vstack([np.broadcast_to(zv.sigma_m_s, zv.enu_m_s.shape),
                        np.broadcast_to(hh.sigma_m_s, hh.enu_m_s.shape)])[o]
        n_zv, n_hh = zv.t_s.size, hh.t_s.size
        gt, gz, gs = gyro_at_rest(gyro, zv.t_s, options.gyro_sigma_rad_s)
    n_gv = 0
    if velocities is not None and velocities.t_s.size:
        n_gv = velocities.t_s.size
        vt = np.concatenate([vt, velocities.t_s])
        vz = np.vstack([vz, velocities.enu_m_s])
        vs = np.vstack([vs, velocities.sigma_m_s])
        o = np.argsort(vt, kind="stable")
        vt, vz, vs = vt[o], vz[o], vs[o]
    meas = InertialMeasurements(
        fixes.t_s, fixes.enu_m, fixes.sigma_m, vt, vz, np.ascontiguousarray(vs), gt, gz, gs,
        *((headings.t_s, headings.heading_rad, np.asarray(headings.sigma_rad, dtype=float))
          if headings is not None
          else (np.zeros(0), np.zeros(0), np.zeros(0))))
    engine = InertialEngine(imu, meas, io_)
    t_prep = time.perf_counter() - t_start

    def on_pass(i: int, n: int) -> None:
        progress("fusion sweeps", i, n, "passes")

    r = engine.solve(on_pass)
    t_solve = time.perf_counter() - t_start - t_prep
    rejected = r.fix_rejected
    outside = r.fix_node < 0
    ok = ~outside
    # the engine's own account of a failed first solve; when only the rejected share fails,
    # the fix check's warning below says it with the counts, and the account goes to the log
    warnings: list[str] = []
    if r.status in (InertialStatus.RECOVERED, InertialStatus.DIVERGED):
        warnings += r.messages
    elif r.status is InertialStatus.MANY_REJECTED:
        for m in r.messages:
            log.info("fusion: %s", m)
    if not r.gn_converged and r.status in (InertialStatus.OK, InertialStatus.MANY_REJECTED):
        warnings += [m for m in r.messages if m.startswith("the Gauss-Newton")]
    if r.status is InertialStatus.DIVERGED:
        warnings.append("the fused track diverged from the GNSS fixes: positions are not "
                        "trustworthy (check the log's IMU rates, calibration.toml and the "
                        "fixes' accuracy)")
    check = fix_agreement(fixes, r.t_s, r.enu_m, r.sigma_enu_m, rejected, ok,
                          r.fix_sigma_scale, io_.max_rejected_share)
    warnings += check.warnings
    agrees = check.agrees and r.status is not InertialStatus.DIVERGED
    if np.any(r.fix_sigma_scale >= io_.max_variance_factor):
        agrees = False
        warnings.append(f"the GNSS fixes scatter about the track more than "
                        f"{io_.max_variance_factor:g}x their stated accuracy: their sigmas "
                        "were scaled by that much, and the track may still be off")
    elif np.any(r.fix_sigma_scale > 1.0):
        log.info("fusion: the fixes scatter %.2fx (horizontal) and %.2fx (vertical) their "
                 "stated accuracy: their sigmas were scaled", r.fix_sigma_scale[0],
                 r.fix_sigma_scale[2])
    if outside.any():
        warnings.append(f"{int(outside.sum())} GNSS fixes lie outside the IMU's time span "
                        "and were not used")
    hd_end = float(np.degrees(heading_of(r.world_from_device[-1:]))[0])
    heading_part: dict[str, Any] = {
        "resolved": r.heading_resolved,
        "sigma_deg": round(float(np.degrees(np.median(r.heading_sigma_rad))), 4),
        "sigma_deg_end": round(float(np.degrees(r.heading_sigma_rad[-1])), 4),
        "end_deg": round(hd_end, 3),
        "kernels": io_.n_headings,
        "belief": None if r.heading_belief is None else {
            "kind": "bounded circular Gaussian mixture (eq. 5), Runnalls-reduced",
            "means_deg": np.degrees(r.heading_belief.means).round(3).tolist(),
            "sigmas_deg": np.degrees(np.sqrt(r.heading_belief.variances)).round(3).tolist(),
            "weights": np.round(r.heading_belief.weights, 6).tolist()},
        "modes": [{"heading_deg": round(float(np.degrees(m.heading_rad)), 3),
                   "sigma_deg": round(float(np.degrees(m.sigma_rad)), 3),
                   "weight": round(m.weight, 6)} for m in r.heading_modes[:6]],
    }
    if r.heading_resolved:
        heading_part["source"] = ("motion (IMU + GNSS) in the graph" if headings is None
                                  else headings_source)
    else:
        heading_part["source"] = (f"none: unobservable in this log ({len(r.heading_modes)} "
                                  "modes of the heading mixture remain)")
        heading_part.pop("sigma_deg")
    if headings is not None:
        heading_part["constant_nodes"] = int(headings.t_s.size)
    # the fixes' errors correlated in time: the track knows less than they count for
    sx = widen_for_correlation(r.sigma_enu_m, check, fixes.sigma_m * r.fix_sigma_scale)

    def bias_part(b: NDArray[np.float64], s: NDArray[np.float64], scale: float,
                  unit: str) -> dict[str, Any]:
        return {f"mean_{unit}": (b.mean(axis=0) * scale).round(6).tolist(),
                f"start_{unit}": (b[0] * scale).round(6).tolist(),
                f"end_{unit}": (b[-1] * scale).round(6).tolist(),
                f"sigma_end_{unit}": (s[-1] * scale).round(6).tolist()}

    report = {
        "enu_origin": origin,
        "mode": options.mode,
        "engine": FusionEngine.INERTIAL.value,
        "rigid_bodies": int(r.t_s.size),
        "sensors": {"gnss_fixes": int(fixes.t_s.size),
                    "accelerometer_samples": int(accel.t_s.size),
                    "gyroscope_samples": int(gyro.t_s.size)},
        "constant_nodes": {"gnss_fixes": int(ok.sum()), "zero_velocity": int(n_zv),
                           "hand_held_still": int(n_hh), "gnss_velocity": int(n_gv),
                           "headings": 0 if headings is None else int(headings.t_s.size)},
        "gnss_fixes_rejected_3d": int(rejected.sum()),
        "gnss_sigma_scale": r.fix_sigma_scale.round(4).tolist(),
        "gnss_fixes_outside_imu": int(outside.sum()),
        "gnss_fix_residuals": check.summary,
        "sigma_median_m": np.median(sx, axis=0).round(4).tolist(),
        "iterations": [r.passes],
        "converged": r.status is not InertialStatus.DIVERGED,
        "track_agrees_with_fixes": agrees,
        "status": r.status.value,
        "heading": heading_part,
        "imu_biases": {
            "accelerometer": bias_part(r.accel_bias_m_s2, r.sigma_accel_bias_m_s2, 1.0, "m_s2"),
            "gyroscope": bias_part(r.gyro_bias_rad_s, r.sigma_gyro_bias_rad_s,
                                   float(np.degrees(1.0)), "deg_s")},
        "warnings": warnings,
        "timings_s": {"prepare": round(t_prep, 4), "solves": [round(t_solve, 4)],
                      "total": round(time.perf_counter() - t_start, 4)},
        "options": asdict(options),
    }
    return FuseResult(r.t_s + t0, r.enu_m, sx, r.velocity_m_s, r.world_from_device,
                      r.heading_sigma_rad, origin, report, fixes.t_s + t0, rejected,
                      fix_enu_m=fixes.enu_m, fix_sigma_m=fixes.sigma_m,
                      fix_residual_m=check.residual_m, engine=FusionEngine.INERTIAL,
                      status=FusionStatus(r.status.value))

