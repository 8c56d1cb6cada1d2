"""A conventional GTSAM smoother: the accuracy anchor fusemap's benchmarks compare against.

The graph is what a sensor-fusion engineer would build with GTSAM:

* a ``Pose3`` (``X(k)``) and a velocity (``V(k)``) node per keyframe;
* an ``ImuFactor`` between consecutive keyframes, from ``PreintegratedImuMeasurements`` with
  ``PreintegrationParams.MakeSharedU(9.81)`` (navigation frame = local ENU, z up);
* a ``GPSFactor`` on every keyframe that has a GNSS fix (per-axis sigmas), either plain Gaussian or
  Huber-robust (``noiseModel.Robust`` + ``mEstimator.Huber``);
* the IMU bias (``bias_model``): one constant node ``B(0)`` shared by all ImuFactors
  (``"constant"``, the default); a bias node per keyframe chained by ``BetweenFactorConstantBias``
  random-walk factors (``"between"``); or GTSAM's ``CombinedImuFactor`` (``"combined"``:
  ``PreintegratedCombinedMeasurements``, whose covariance carries the bias random walk from
  ``PreintegrationCombinedParams.setBiasAccCovariance`` / ``setBiasOmegaCovariance``, and which
  ties the bias nodes of consecutive keyframes itself);
* priors on the first pose, velocity and bias; Levenberg-Marquardt.

Run ``python benchmarks/gtsam_baseline.py`` (or ``python -m benchmarks.gtsam_baseline`` from the
repository root) for a self-check on trajectories simulated in this file; it prints JSON lines.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

GRAVITY_M_S2 = 9.81
_G_W = np.array([0.0, 0.0, -GRAVITY_M_S2])

#: body vector whose horizontal projection is taken as the walking direction for the GNSS-track
#: heading: +y - z in Android axes (phone in portrait in front of the walker, flat or upright)
_FORWARD_BODY = np.array([0.0, 1.0, -1.0]) / np.sqrt(2.0)

#: ``bias_model`` values accepted by :func:`solve`
BIAS_MODELS = ("constant", "between", "combined")
#: default bias random walks (bias instability of a phone MEMS IMU), per sqrt(s): accelerometer
#: m/s^2/sqrt(s), gyroscope rad/s/sqrt(s); used by the "between" and "combined" bias models
DEFAULT_ACCEL_BIAS_RW = 2e-3
DEFAULT_GYRO_BIAS_RW = 2e-5


@dataclass
class GtsamResult:
    """Optimised keyframe states (world = local ENU, body = the IMU's frame)."""

    t_s: np.ndarray  # (n,) keyframe times
    enu_m: np.ndarray  # (n,3) optimised positions
    world_from_body: np.ndarray  # (n,3,3)
    velocity_m_s: np.ndarray  # (n,3)
    seconds: float  # wall time of preintegration, graph building and optimisation
    iterations: int
    final_error: float
    accel_bias_m_s2: np.ndarray | None = None  # (n,3) estimated accelerometer bias
    gyro_bias_rad_s: np.ndarray | None = None  # (n,3) estimated gyro bias
    has_gnss: np.ndarray | None = None  # (n,) bool: keyframe carries a GPSFactor
    bias_model: str = "constant"  # the bias model solved with (see ``solve``)
    #: GTSAM's own one-sigma of the heading (rotation about world up) at the last keyframe,
    #: from its marginal covariance at the solution (None if the marginal failed)
    heading_sigma_end_rad: float | None = None


# --------------------------------------------------------------------------------------------
# small rotation helpers (vectorised)
# --------------------------------------------------------------------------------------------

def _hat(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, float)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return K


def _exp_so3(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _hat(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def _log_so3(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, float)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.sin(th)
    scale = np.where(s < 1e-8, 0.5, th / (2.0 * np.where(s < 1e-8, 1.0, s)))
    return v * scale[..., None]  # (angles near pi are not needed here)


def _rotz(a: np.ndarray | float) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _level_from_accel(f_body: np.ndarray) -> np.ndarray:
    """Smallest rotation world_from_body taking the measured 'up' (f / |f|) onto world +z."""
    u = f_body / np.linalg.norm(f_body)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s, c = np.linalg.norm(axis), float(u @ z)
    if s < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return _exp_so3(axis / s * np.arctan2(s, c))


def _azimuth_of_forward(R: np.ndarray) -> float | None:
    d = R @ _FORWARD_BODY
    if np.hypot(d[0], d[1]) < 1e-3:
        return None
    return float(np.arctan2(d[1], d[0]))


# --------------------------------------------------------------------------------------------
# the smoother
# --------------------------------------------------------------------------------------------

def _keyframe_times(gnss_t: np.ndarray, t_lo: float, t_hi: float,
                    keyframe_dt_s: float | None) -> np.ndarray:
    tg = gnss_t[(gnss_t >= t_lo) & (gnss_t <= t_hi)]
    if tg.size < 2:
        raise ValueError("need at least two GNSS fixes inside the IMU time span")
    if keyframe_dt_s is None:
        dts = np.diff(tg)
        gap = max(1.5 * float(np.median(dts)), 1.0 + 1e-6)
        extra = []
        for a, b in zip(tg[:-1], tg[1:], strict=True):
            if b - a > gap:  # a GNSS gap: keyframes continue every 1 s
                extra.extend(np.arange(a + 1.0, b - 0.5, 1.0))
        kt = np.concatenate([tg, np.asarray(extra, float)])
    else:
        grid = np.arange(tg[0], tg[-1] + 1e-9, float(keyframe_dt_s))
        # drop grid points that would make a sliver interval next to a GNSS keyframe
        near = np.min(np.abs(grid[:, None] - tg[None, :]), axis=1) < min(0.05, keyframe_dt_s / 4)
        kt = np.concatenate([tg, grid[~near]])
    return np.unique(kt)


def _pair_imu(accel_t, accel, gyro_t, gyro, t_knots):
    """Integration steps on the union of accel, gyro and keyframe times (see ``solve``)."""
    t0, t1 = t_knots[0], t_knots[-1]
    grid = np.unique(np.concatenate([accel_t, gyro_t, t_knots]))
    grid = grid[(grid >= t0) & (grid <= t1)]
    mid = 0.5 * (grid[:-1] + grid[1:])
    dt = np.diff(grid)
    a = np.stack([np.interp(mid, accel_t, accel[:, i]) for i in range(3)], axis=1)
    w = np.stack([np.interp(mid, gyro_t, gyro[:, i]) for i in range(3)], axis=1)
    seg = np.searchsorted(t_knots, mid, side="right") - 1  # keyframe interval of each step
    return a, w, dt, seg


def _fit_velocities(kt: np.ndarray, gt: np.ndarray, gp: np.ndarray,
                    half_window_s: float = 3.0) -> np.ndarray:
    """Per keyframe: slope of a straight line through the GNSS fixes within +-half_window_s
    (in a gap: the chord between the fixes either side)."""
    v = np.zeros((kt.size, 3))
    for k, t in enumerate(kt):
        m = np.abs(gt - t) <= half_window_s
        if m.sum() >= 3:
            tt = gt[m] - gt[m].mean()
            v[k] = (tt @ (gp[m] - gp[m].mean(axis=0))) / (tt @ tt)
        else:
            j = int(np.clip(np.searchsorted(gt, t), 1, gt.size - 1))
            v[k] = (gp[j] - gp[j - 1]) / max(gt[j] - gt[j - 1], 1e-3)
    return v


def _lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 100):
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-6)
    params.setAbsoluteErrorTol(1e-6)
    params.setVerbosityLM("SILENT")
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    return result, int(opt.iterations()), float(graph.error(result))


def solve(accel_t_s, accel_m_s2, gyro_t_s, gyro_rad_s, gnss_t_s, gnss_enu_m, gnss_sigma_m,
          *, robust: str | None = None,
          huber_k: float = 1.345,
          accel_sigma_m_s2: float = 0.03, gyro_sigma_rad_s: float = float(np.deg2rad(0.055)),
          accel_bias_sigma: float = 0.1, gyro_bias_sigma: float = 0.01,
          keyframe_dt_s: float | None = None,
          init_world_from_body: np.ndarray | None = None,
          init_velocity_m_s=None,
          init_rotation_sigma_rad: float | None = None,
          bias_model: str | None = None,
          accel_bias_rw: float | None = None, gyro_bias_rw: float | None = None,
          heading_window_s: float = 60.0,
          max_iterations: int = 100) -> GtsamResult:
    """Smooth IMU + GNSS with GTSAM (ImuFactor + GPSFactor, Levenberg-Marquardt).

    Frames: world = local ENU metres (z up, gravity (0, 0, -9.81)); body = the IMU's frame.  The
    accelerometer gives specific force ``f = R^T (a - g_w)`` (reads +9.81 up at rest), the gyro
    body rates in rad/s.  ``gnss_sigma_m`` is (3,) or (n, 3) per-axis one-sigma.

    Noise: ``accel_sigma_m_s2`` / ``gyro_sigma_rad_s`` are the white noise of ONE sample at the
    stream's own rate; GTSAM wants a density, so its covariance is ``sigma**2 * median sample
    period`` of that stream.  ``accel_bias_sigma`` / ``gyro_bias_sigma`` are the prior sigmas of
    the (zero-mean) bias on the first bias node.

    Bias model (``bias_model``, one of :data:`BIAS_MODELS`):

    * ``"constant"``: one bias node ``B(0)`` shared by every ``ImuFactor``;
    * ``"between"``: a bias node per keyframe, ``ImuFactor(..., B(k))`` and a
      ``BetweenFactorConstantBias(B(k), B(k+1))`` with sigmas ``rw * sqrt(dt)``;
    * ``"combined"``: a bias node per keyframe and a
      ``CombinedImuFactor(X(k), V(k), X(k+1), V(k+1), B(k), B(k+1))``; the random walk enters
      as the continuous-time covariances ``setBiasAccCovariance(accel_bias_rw**2 I)`` and
      ``setBiasOmegaCovariance(gyro_bias_rw**2 I)`` (GTSAM multiplies them by the interval).

    ``accel_bias_rw`` (m/s^2/sqrt(s)) / ``gyro_bias_rw`` (rad/s/sqrt(s)) are the random-walk
    densities of those two models (a missing one takes :data:`DEFAULT_ACCEL_BIAS_RW` /
    :data:`DEFAULT_GYRO_BIAS_RW`).  ``bias_model=None`` keeps the historical rule: ``"between"``
    if either random walk is given, else ``"constant"``.

    IMU pairing: the streams may have different rates and clock offsets.  Integration runs on
    the sorted union of accel, gyro and keyframe times; each step [t_i, t_i+1] uses both signals
    linearly interpolated at its midpoint and the actual dt, so every sample of both streams is
    used and keyframe boundaries are exact (before the first / after the last sample the nearest
    sample is held).

    Keyframes: ``keyframe_dt_s=None`` puts a keyframe at every GNSS fix inside the IMU span and,
    in a GNSS gap (longer than 1.5x the median fix interval and 1 s), one every 1 s.  A number puts
    a keyframe every ``keyframe_dt_s`` seconds; the fix times stay keyframes too (a GPSFactor needs
    a state at its time), grid points closer than min(0.05 s, dt/4) to a fix are dropped.

    Initial values: positions = GNSS linearly interpolated at keyframes; velocities = slope of a
    line fitted to the fixes within +-3 s (``init_velocity_m_s`` replaces the first one and gets a
    0.1 m/s prior); orientations = a first orientation propagated by the gyro (zero bias).  The
    first orientation is:

    * ``init_world_from_body`` if given -- a benchmark can hand in the TRUE initial orientation
      (a generous baseline).  By default it is only the starting point (prior: roll/pitch 5 deg,
      heading 180 deg, i.e. practically free -- 10 deg if the GNSS track does not move); pass
      ``init_rotation_sigma_rad`` (e.g. 1 deg) to also make it a tight prior.
    * otherwise: levelled from the mean accelerometer reading of the first 0.25 s (assumes the
      device is not accelerating much) and a heading chosen as follows.  If the GNSS track does
      not move (median distance from the median fix < 3 sigma), heading 0 (it is unobservable).
      If it moves, the "track" candidate puts the horizontal projection of the body vector
      +y - z (Android axes: phone held in portrait in front of the walker, flat or upright) along
      the direction of a line fitted to the fixes of the first 10 s; GTSAM is then run on the
      first ``heading_window_s`` seconds from that candidate and from headings every 45 deg, and
      the candidate whose solution has the lowest graph error is kept (the track candidate wins
      ties, since heading is unobservable while the device does not accelerate horizontally).
      The first orientation of the winning window solution starts the full solve.

    Heading is only observable through horizontal accelerations that change direction relative
    to the body (speed changes, turns both ways): in a steady turn a heading error is matched by a
    small constant tilt (g * tilt = heading error * centripetal acceleration), so e.g. on a
    constant-rate circle the heading stays wherever it was started (positions are unaffected).

    ``robust="huber"`` wraps each GPS noise model in a Huber m-estimator with threshold
    ``huber_k`` (in sigmas).
    """
    t_start = time.perf_counter()
    if robust not in (None, "huber"):
        raise ValueError(f"robust must be None or 'huber', not {robust!r}")
    if bias_model is None:
        bias_model = ("between" if accel_bias_rw is not None or gyro_bias_rw is not None
                      else "constant")
    if bias_model not in BIAS_MODELS:
        raise ValueError(f"bias_model must be one of {BIAS_MODELS}, not {bias_model!r}")
    accel_bias_rw = DEFAULT_ACCEL_BIAS_RW if accel_bias_rw is None else float(accel_bias_rw)
    gyro_bias_rw = DEFAULT_GYRO_BIAS_RW if gyro_bias_rw is None else float(gyro_bias_rw)
    if accel_bias_rw <= 0.0 or gyro_bias_rw <= 0.0:
        raise ValueError("accel_bias_rw and gyro_bias_rw must be positive")
    at = np.asarray(accel_t_s, float)
    af = np.asarray(accel_m_s2, float).reshape(-1, 3)
    wt = np.asarray(gyro_t_s, float)
    wf = np.asarray(gyro_rad_s, float).reshape(-1, 3)
    oa, ow = np.argsort(at, kind="stable"), np.argsort(wt, kind="stable")
    at, af, wt, wf = at[oa], af[oa], wt[ow], wf[ow]
    gt = np.asarray(gnss_t_s, float)
    gp = np.asarray(gnss_enu_m, float).reshape(-1, 3)
    gs = np.broadcast_to(np.asarray(gnss_sigma_m, float), gp.shape).copy()
    order = np.argsort(gt, kind="stable")
    gt, gp, gs = gt[order], gp[order], gs[order]
    keep = np.concatenate([[True], np.diff(gt) > 1e-6])
    gt, gp, gs = gt[keep], gp[keep], gs[keep]

    period = max(float(np.median(np.diff(at))), float(np.median(np.diff(wt))))
    t_lo = max(at[0], wt[0]) - period
    t_hi = min(at[-1], wt[-1]) + period
    kt = _keyframe_times(gt, t_lo, t_hi, keyframe_dt_s)
    n = kt.size
    fix_of = np.full(n, -1)
    idx = np.searchsorted(gt, kt)
    for k in range(n):
        for j in (idx[k] - 1, idx[k]):
            if 0 <= j < gt.size and abs(gt[j] - kt[k]) < 1e-6:
                fix_of[k] = j

    # ---- preintegration (zero bias linearisation point) -------------------------------------
    combined = bias_model == "combined"
    params: Any  # PreintegrationCombinedParams (a PreintegrationParams) or PreintegrationParams
    if combined:
        params = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY_M_S2)
        params.setBiasAccCovariance(np.eye(3) * accel_bias_rw**2)
        params.setBiasOmegaCovariance(np.eye(3) * gyro_bias_rw**2)
    else:
        params = gtsam.PreintegrationParams.MakeSharedU(GRAVITY_M_S2)
    params.setAccelerometerCovariance(
        np.eye(3) * accel_sigma_m_s2**2 * float(np.median(np.diff(at))))
    params.setGyroscopeCovariance(np.eye(3) * gyro_sigma_rad_s**2 * float(np.median(np.diff(wt))))
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    zero_bias = gtsam.imuBias.ConstantBias()
    a_s, w_s, dt_s, seg = _pair_imu(at, af, wt, wf, kt)
    pim_type = (gtsam.PreintegratedCombinedMeasurements if combined
                else gtsam.PreintegratedImuMeasurements)
    pims: list[Any] = [pim_type(params, zero_bias) for _ in range(n - 1)]
    for a, w, dt, k in zip(a_s, w_s, dt_s, seg, strict=True):
        pims[k].integrateMeasurement(a, w, dt)
    dR = [p.deltaRij().matrix() for p in pims]

    # ---- initial values ---------------------------------------------------------------------
    p_init = np.stack([np.interp(kt, gt, gp[:, i]) for i in range(3)], axis=1)
    v_init = _fit_velocities(kt, gt, gp)
    if init_velocity_m_s is not None:
        v_init[0] = np.asarray(init_velocity_m_s, float)

    def propagate(R0: np.ndarray, upto: int) -> list[np.ndarray]:
        Rs = [R0]
        for k in range(upto - 1):
            Rs.append(Rs[-1] @ dR[k])
        return Rs

    gps_noise = []
    for k in range(n):
        if fix_of[k] < 0:
            gps_noise.append(None)
            continue
        base = gtsam.noiseModel.Diagonal.Sigmas(gs[fix_of[k]])
        if robust == "huber":
            base = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(huber_k), base)
        gps_noise.append(base)

    rw = bias_model != "constant"  # a bias node per keyframe

    def bias_key(k: int) -> int:
        return B(k) if rw else B(0)

    def build(R0: np.ndarray, m: int, rot_sigma_world: np.ndarray):
        """Graph and initial values over the first m keyframes, first orientation R0."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        Rs = propagate(R0, m)
        # prior on the first pose: world-frame rotation sigmas mapped to GTSAM's body tangent
        cov = np.zeros((6, 6))
        cov[:3, :3] = R0.T @ np.diag(rot_sigma_world**2) @ R0
        cov[3:, 3:] = np.eye(3) * 10.0**2
        graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3(R0), p_init[0]),
                                         gtsam.noiseModel.Gaussian.Covariance(cov)))
        v_sig = 0.1 if init_velocity_m_s is not None else 10.0
        graph.add(gtsam.PriorFactorVector(V(0), v_init[0], gtsam.noiseModel.Isotropic.Sigma(3,
                                                                                          v_sig)))
        graph.add(gtsam.PriorFactorConstantBias(
            B(0), zero_bias, gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[np.full(3, accel_bias_sigma), np.full(3, gyro_bias_sigma)])))
        values.insert(B(0), zero_bias)
        for k in range(m):
            values.insert(X(k), gtsam.Pose3(gtsam.Rot3(Rs[k]), p_init[k]))
            values.insert(V(k), v_init[k])
            if gps_noise[k] is not None:
                graph.add(gtsam.GPSFactor(X(k), gp[fix_of[k]], gps_noise[k]))
            if k == 0:
                continue
            if combined:
                graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k),
                                                  pims[k - 1]))
            else:
                graph.add(gtsam.ImuFactor(X(k - 1), V(k - 1), X(k), V(k), bias_key(k - 1),
                                          pims[k - 1]))
            if bias_model == "between":
                dt = kt[k] - kt[k - 1]
                sig = np.r_[np.full(3, accel_bias_rw * np.sqrt(dt)),
                            np.full(3, gyro_bias_rw * np.sqrt(dt))]
                graph.add(gtsam.BetweenFactorConstantBias(
                    B(k - 1), B(k), zero_bias, gtsam.noiseModel.Diagonal.Sigmas(sig)))
            if rw:
                values.insert(B(k), zero_bias)
        return graph, values

    sig_h = float(np.median(gs[:, :2]))
    med = np.median(gp[:, :2], axis=0)
    moving = float(np.median(np.linalg.norm(gp[:, :2] - med, axis=1))) > 3.0 * sig_h
    # heading prior: practically free when moving; 10 deg about the start when the track does not
    # move (heading is then unobservable and a free gauge only makes LM crawl)
    loose = np.deg2rad([5.0, 5.0, 180.0 if moving else 10.0])
    rot_sigma = loose
    if init_world_from_body is not None:
        R0 = np.asarray(init_world_from_body, float)
        if init_rotation_sigma_rad is not None:
            rot_sigma = np.full(3, float(init_rotation_sigma_rad))
    else:
        f0 = af[at <= at[0] + 0.25].mean(axis=0)
        R_level = _level_from_accel(f0)
        R0 = R_level
        if moving:
            candidates = [R_level]
            m0 = np.abs(gt - gt[0]) <= 10.0
            tt = gt[m0] - gt[m0].mean()
            v_track = (tt @ (gp[m0, :2] - gp[m0, :2].mean(axis=0))) / (tt @ tt)
            az_fwd = _azimuth_of_forward(R_level)
            track = az_fwd is not None and np.hypot(*v_track) > 0.2
            if track:
                candidates = [_rotz(np.arctan2(v_track[1], v_track[0]) - az_fwd) @ R_level]
            candidates += [_rotz(np.deg2rad(h)) @ R_level for h in range(0, 360, 45)]
            m = int(max(3, np.searchsorted(kt, kt[0] + heading_window_s, side="right")))
            m = min(m, n)
            trials = []
            for Rc in candidates:
                graph, values = build(Rc, m, rot_sigma)
                res, _, err = _lm(graph, values, max_iterations=50)
                trials.append((err, res.atPose3(X(0)).rotation().matrix()))
            errs = np.array([e for e, _ in trials])
            best = int(np.argmin(errs))
            if track and errs[0] - errs[best] <= max(1.0, 0.01 * errs[best]):
                best = 0
            R0 = trials[best][1]

    graph, values = build(R0, n, rot_sigma)
    res, iters, err = _lm(graph, values, max_iterations=max_iterations)

    poses = [res.atPose3(X(k)) for k in range(n)]
    heading_sigma_end = None
    try:
        # Pose3's tangent is (rotation, translation) in the body frame: rotate the rotation
        # block to the world and read its up axis
        cov = gtsam.Marginals(graph, res).marginalCovariance(X(n - 1))[:3, :3]
        Rn = poses[-1].rotation().matrix()
        heading_sigma_end = float(np.sqrt(max((Rn @ cov @ Rn.T)[2, 2], 0.0)))
    except RuntimeError:
        pass
    biases = [res.atConstantBias(bias_key(k)) for k in range(n)]
    return GtsamResult(
        t_s=kt,
        enu_m=np.array([p.translation() for p in poses]),
        world_from_body=np.array([p.rotation().matrix() for p in poses]),
        velocity_m_s=np.array([res.atVector(V(k)) for k in range(n)]),
        seconds=time.perf_counter() - t_start,
        iterations=iters,
        final_error=err,
        accel_bias_m_s2=np.array([b.accelerometer() for b in biases]),
        gyro_bias_rad_s=np.array([b.gyroscope() for b in biases]),
        has_gnss=fix_of >= 0,
        bias_model=bias_model,
        heading_sigma_end_rad=heading_sigma_end,
    )


# --------------------------------------------------------------------------------------------
# self-check: a small simulator and a few scenarios
# --------------------------------------------------------------------------------------------

@dataclass
class _Sim:
    accel_t: np.ndarray
    accel: np.ndarray
    gyro_t: np.ndarray
    gyro: np.ndarray
    gnss_t: np.ndarray
    gnss: np.ndarray
    gnss_sigma: np.ndarray
    truth_p: object  # t -> (n,3)
    truth_R: object  # t -> (n,3,3)


def _simulate(duration_s: float, *, speed: float, turn_rate: float = 0.0,
              turns: tuple[tuple[float, float], ...] = (), bob_m: float = 0.02,
              gnss_sigma=(3.0, 3.0, 3.0), outlier_frac: float = 0.0,
              gap: tuple[float, float] | None = None, seed: int = 0) -> _Sim:
    """A walker with a phone held in portrait in front of him, screen tilted 30 deg up.

    Heading theta(t) = turn_rate t + smooth 3 s turns (start time, angle); position integrated
    from speed (cos theta, sin theta) plus a vertical walking bob.  The phone yaws along with the
    walker (+y forward) with a small sway.  f = R^T (a - g_w); body rates w = vee(R^T Rdot) by
    central differences of R(t); noise 0.03 m/s^2 (100 Hz, 1.3 ms clock offset) and 0.055 deg/s
    (200 Hz); constant biases; GNSS 1 Hz with the given sigma, optional outliers (30-50 m) and gap.
    """
    rng = np.random.default_rng(seed)
    bob_hz, sway_hz, T_turn = 1.8, 0.9, 3.0
    moving = speed > 0.0

    def theta(t):
        t = np.asarray(t, float)
        th = turn_rate * t
        for t0, ang in turns:
            u = np.clip((t - t0) / T_turn, 0.0, 1.0)
            th = th + ang * (u - np.sin(2 * np.pi * u) / (2 * np.pi))
        return th

    def theta_dot(t):
        t = np.asarray(t, float)
        d = np.full_like(t, turn_rate)
        for t0, ang in turns:
            u = (t - t0) / T_turn
            inside = (u > 0) & (u < 1)
            d = d + np.where(inside, ang / T_turn * (1 - np.cos(2 * np.pi * u)), 0.0)
        return d

    fine_t = np.arange(0.0, duration_s + 1.0, 1e-3)
    th_f = theta(fine_t)
    vxy = speed * np.stack([np.cos(th_f), np.sin(th_f)], axis=1)
    pxy = np.concatenate([np.zeros((1, 2)),
                          np.cumsum(0.5 * (vxy[1:] + vxy[:-1]) * 1e-3, axis=0)])
    bob = bob_m if moving else 0.0

    def truth_p(t):
        t = np.asarray(t, float)
        return np.stack([np.interp(t, fine_t, pxy[:, 0]), np.interp(t, fine_t, pxy[:, 1]),
                         bob * np.sin(2 * np.pi * bob_hz * t)], axis=-1)

    tilt = _exp_so3(np.array([np.deg2rad(30.0), 0.0, 0.0]))
    yaw0 = rng.uniform(-np.pi, np.pi) if not moving else 0.0

    def truth_R(t):
        t = np.asarray(t, float)
        sway = 0.05 * np.sin(2 * np.pi * sway_hz * t) if moving else 0.0 * t
        return _rotz(theta(t) - np.pi / 2 + sway + yaw0) @ tilt

    def accel_w(t):
        th, thd = theta(t), theta_dot(t)
        w2 = (2 * np.pi * bob_hz) ** 2
        return np.stack([-speed * thd * np.sin(th), speed * thd * np.cos(th),
                         -bob * w2 * np.sin(2 * np.pi * bob_hz * t)], axis=-1)

    ta = np.arange(0.0013, duration_s, 0.01)
    tw = np.arange(0.0, duration_s, 0.005)
    Ra = truth_R(ta)
    f = np.einsum("nji,nj->ni", Ra, accel_w(ta) - _G_W)
    h = 1e-4
    w = _log_so3(np.einsum("nji,njk->nik", truth_R(tw - h), truth_R(tw + h))) / (2 * h)
    ba, bg = np.array([0.03, -0.02, 0.04]), np.array([0.002, -0.001, 0.0015])
    f = f + ba + rng.normal(0.0, 0.03, f.shape)
    w = w + bg + rng.normal(0.0, np.deg2rad(0.055), w.shape)

    tg = np.arange(0.0, duration_s, 1.0)
    sig = np.asarray(gnss_sigma, float)
    pg = truth_p(tg) + rng.normal(0.0, 1.0, (tg.size, 3)) * sig
    if outlier_frac > 0:
        bad = rng.random(tg.size) < outlier_frac
        d = rng.normal(size=(bad.sum(), 3))
        d[:, 2] *= 0.3
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pg[bad] += d * rng.uniform(30.0, 50.0, (bad.sum(), 1))
    if gap is not None:
        keep = (tg < gap[0]) | (tg >= gap[1])
        tg, pg = tg[keep], pg[keep]
    return _Sim(ta, f, tw, w, tg, pg, sig, truth_p, truth_R)


def _rmse(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d**2, axis=-1))))


def _report(name: str, sim: _Sim, res: GtsamResult, **extra) -> dict:
    pt = sim.truth_p(res.t_s)
    Rt = sim.truth_R(res.t_s)
    err_R = np.einsum("nij,nkj->nik", res.world_from_body, Rt)  # world-frame rotation error
    ang = np.linalg.norm(_log_so3(err_R), axis=1)
    yaw = np.arctan2(err_R[:, 1, 0], err_R[:, 0, 0])
    up_est = res.world_from_body[:, 2, :]  # world up seen in the body frame (R^T e_z)
    up_true = Rt[:, 2, :]
    tilt = np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1.0, 1.0))
    raw = sim.gnss - sim.truth_p(sim.gnss_t)
    row = {
        "case": name,
        "rmse_m": round(_rmse(res.enu_m - pt), 3),
        "rmse_h_m": round(_rmse((res.enu_m - pt)[:, :2]), 3),
        "gnss_rmse_m": round(_rmse(raw), 3),
        "gnss_rmse_h_m": round(_rmse(raw[:, :2]), 3),
        "rot_rmse_deg": round(float(np.rad2deg(np.sqrt(np.mean(ang**2)))), 3),
        "tilt_rmse_deg": round(float(np.rad2deg(np.sqrt(np.mean(tilt**2)))), 3),
        "final_yaw_err_deg": round(float(np.rad2deg(yaw[-1])), 3),
        "keyframes": int(res.t_s.size),
        "seconds": round(res.seconds, 3),
        "iterations": res.iterations,
        "final_error": round(res.final_error, 2),
        **extra,
    }
    print(json.dumps(row), flush=True)
    return row


def _run(name, sim, **kw):
    res = solve(sim.accel_t, sim.accel, sim.gyro_t, sim.gyro, sim.gnss_t, sim.gnss,
                sim.gnss_sigma, **kw)
    return _report(name, sim, res, robust=kw.get("robust"), bias_model=res.bias_model)


def main() -> None:
    ap = argparse.ArgumentParser(description="GTSAM baseline self-check (prints JSON lines)")
    ap.add_argument("--all", action="store_true",
                    help="also stationary, 120 s walk (outliers, gap) and 10-minute walk")
    args = ap.parse_args()

    # 60 s circle, radius 20 m at 1.4 m/s
    circle = _simulate(60.0, speed=1.4, turn_rate=1.4 / 20.0, seed=1)
    rows = [_run("circle60", circle), _run("circle60", circle, robust="huber"),
            _run("circle60", circle, bias_model="combined"),
            _run("circle60", circle, bias_model="combined", robust="huber")]
    R_true0 = circle.truth_R(np.array([0.0]))[0]
    _run("circle60_init_true", circle, init_world_from_body=R_true0)
    # on a constant-rate circle heading is unobservable (it trades against a ~0.4 deg tilt), so
    # these stay at the heading they start from; the walk with left and right turns (--all)
    # shows convergence from 30 and 90 deg
    _run("circle60_init_yaw_err30", circle,
         init_world_from_body=_rotz(np.deg2rad(30.0)) @ R_true0)
    _run("circle60_init_yaw_err90", circle,
         init_world_from_body=_rotz(np.deg2rad(90.0)) @ R_true0)
    ok = all(r["rmse_m"] < 0.5 * r["gnss_rmse_m"] for r in rows)
    if args.all:
        turns = tuple((t0, np.deg2rad(90.0) * (1 if i % 3 else -1))
                      for i, t0 in enumerate(np.arange(15.0, 600.0, 20.0)))
        _run("stationary60", _simulate(60.0, speed=0.0, gnss_sigma=(1.0, 1.0, 2.0), seed=2))
        walk = _simulate(120.0, speed=1.4, turns=turns, seed=3)
        _run("walk120", walk)
        _run("walk120", walk, robust="huber")
        _run("walk120", walk, bias_model="between")
        _run("walk120", walk, bias_model="combined")
        _run("walk120", walk, bias_model="combined", robust="huber")
        Rw0 = walk.truth_R(np.array([0.0]))[0]
        for e in (30.0, 90.0):
            _run(f"walk120_init_yaw_err{e:.0f}", walk,
                 init_world_from_body=_rotz(np.deg2rad(e)) @ Rw0)
        out = _simulate(120.0, speed=1.4, turns=turns, outlier_frac=0.1, seed=4)
        _run("walk120_outliers10", out)
        _run("walk120_outliers10", out, robust="huber")
        _run("walk120_gap30", _simulate(120.0, speed=1.4, turns=turns, gap=(50.0, 80.0),
                                        seed=5))
        long = _simulate(600.0, speed=1.4, turns=turns, seed=6)
        _run("walk600", long)
        _run("walk600", long, robust="huber")
    print(json.dumps({"sanity_rmse_below_half_gnss": ok}))


if __name__ == "__main__":
    main()
