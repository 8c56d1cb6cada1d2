"""Simulated phones: a ground-truth motion and the sensor streams a phone would record of it.

Scenarios (``fusemap simulate SCENARIO``):

* ``stationary``: the paper's Section 4.3 set-up, a phone lying still, Table 1 noise, GNSS 1 Hz,
  accelerometer 100 Hz, gyroscope 200 Hz;
* ``walk``: 1.4 m/s with gait (speed surge, vertical bob, sway at the step frequency), the phone
  held in front of the walker with its top pitched forward, around a block with turns; GNSS
  sigma 3 m;
* ``drive``: 10-15 m/s with a phone in a dashboard holder, around a block;
* ``ellipse``: a walk around a 60 m x 35 m ellipse at a constant 1.5 m/s path speed, moving from
  the first sample, with gait bob and sway, the phone held in portrait pitched 20 degrees;
* ``cruise``: a car at a constant 12 m/s from the first sample, the phone fixed in a holder (no
  vibration), a 90 degree turn over 10 s every 40 s, alternately left and right.

These last two break the usual assumptions of a fusion: no standing start to level on and no
zero-velocity interval, and a constant path speed (no along-track acceleration: the
accelerometer sees gravity, the centripetal part and, walking, the gait).  ``start_still_s``
moves the standing start of any moving scenario (0: none).

Physics: the truth is analytic (speed and course are smooth functions of time with analytic
derivatives), the specific force is f = R^T (a - g_w) with g_w = (0, 0, -9.81) (errata 2) and
the body rates are w = vee(R^T dR/dt), evaluated by a central difference of the analytic R(t).
Modifiers: GNSS outliers (fraction, size), a GNSS gap, the paper's Table 2 systematic errors
(raw = (true - offset) / scale), timestamp jitter, and residual IMU biases (a constant plus a
random walk, in the device frame, as left after a calibration on a real phone).

Modules: the options and tables in :mod:`pipeline.simulate.options`, the true motions in
:mod:`pipeline.simulate.motion`, the sensor streams drawn here, the project written by
:mod:`pipeline.simulate.write`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fusion_core.graph import AngularRate, PositionFixes, SpecificForce
from fusion_core.rotation import G, exp_so3
from pipeline.simulate.motion import scenario_motion
from pipeline.simulate.options import (
    HORIZONTAL_ACCURACY_PER_SIGMA,
    PHONE_ACCEL_BIAS_RW,
    PHONE_GYRO_BIAS_RW,
    SCENARIOS,
    TABLE1_ACCEL_SIGMA_M_S2,
    TABLE1_GNSS_SIGMA_M,
    TABLE1_GYRO_SIGMA_RAD_S,
    TABLE2_ACCEL_OFFSET_M_S2,
    TABLE2_ACCEL_SCALE,
    TABLE2_GYRO_OFFSET_RAD_S,
    SimulatedLog,
    SimulationOptions,
)
from pipeline.simulate.write import write_calibration_project, write_photos, write_project

#: the simulator's API in one place (``fusemap simulate`` uses it through this module): the
#: options and tables, drawing a log, and writing it as a project
__all__ = [
    "HORIZONTAL_ACCURACY_PER_SIGMA", "PHONE_ACCEL_BIAS_RW", "PHONE_GYRO_BIAS_RW", "SCENARIOS",
    "TABLE1_ACCEL_SIGMA_M_S2", "TABLE1_GNSS_SIGMA_M", "TABLE1_GYRO_SIGMA_RAD_S",
    "TABLE2_ACCEL_OFFSET_M_S2", "TABLE2_ACCEL_SCALE", "TABLE2_GYRO_OFFSET_RAD_S",
    "SimulatedLog", "SimulationOptions", "simulate", "simulate_stationary",
    "write_calibration_project", "write_photos", "write_project",
]


def _bias_series(t: NDArray[np.float64], constant: tuple[float, float, float], rw: float,
                 steps: NDArray[np.float64]) -> NDArray[np.float64]:
    """A residual sensor bias at the sample times t (n, 3): the constant plus a random walk
    (a Wiener process of intensity rw per sqrt(s)) that is 0 at the first sample,
    b_k = b_0 + rw sum_{j <= k} sqrt(t_j - t_{j-1}) n_j with n_j ~ N(0, I) (``steps``, (n, 3))."""
    dt = np.diff(t, prepend=t[:1])
    walk = np.cumsum(np.sqrt(dt)[:, None] * steps, axis=0) * rw
    return np.asarray(np.asarray(constant, dtype=float) + walk, dtype=np.float64)


def _check_options(opts: SimulationOptions) -> None:
    if opts.scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {opts.scenario!r}: choose one of "
                         f"{', '.join(SCENARIOS)}")
    for name in ("gnss_hz", "accel_hz", "gyro_hz"):
        if not getattr(opts, name) > 0:
            raise ValueError(f"{name} must be positive")
    if opts.start_still_s is not None and not opts.start_still_s >= 0:
        raise ValueError("start_still_s must be >= 0 (0: moving from the first sample)")
    if not (opts.accel_bias_rw >= 0 and opts.gyro_bias_rw >= 0):
        raise ValueError("bias random walks must be >= 0")


def simulate(opts: SimulationOptions) -> SimulatedLog:
    """Draw a log of the given scenario (times are seconds from the start of the log).

    Measurements: f = f_true + b_a(t) + n_a, w = w_true + b_w(t) + n_w, with white noise n of
    Table 1 and the residual biases b (constant + random walk, device frame); ``systematic``
    then distorts these calibrated values into raw ones by Table 2.  The biases' random walks
    are drawn after every other random number, so a seed gives the same log without them.
    """
    _check_options(opts)
    rng = np.random.default_rng(opts.seed)
    T = opts.resolved_duration()
    motion = scenario_motion(opts, rng)
    default_sigma = (1.0, 1.0, 2.0) if opts.scenario == "stationary" else (3.0, 3.0, 5.0)
    gsig = np.asarray(opts.gnss_sigma_m or default_sigma, dtype=float)
    # each sensor on its own clock: a few ms apart, as on a phone
    tg = np.arange(0.0, T, 1.0 / opts.gnss_hz)
    ta = np.arange(0.0013, T, 1.0 / opts.accel_hz)
    tw = np.arange(0.0, T, 1.0 / opts.gyro_hz)
    if opts.gap is not None:
        g0, glen = opts.gap
        tg = tg[(tg < g0) | (tg >= g0 + glen)]
    truth_g = motion.truth(tg)
    truth_a = motion.truth(ta)
    f_true = np.einsum("nji,nj->ni", truth_a.world_from_device,
                       truth_a.accel_m_s2 + np.array([0.0, 0.0, G]))
    w_true = motion.body_rates(tw)
    f = f_true + rng.normal(0, TABLE1_ACCEL_SIGMA_M_S2, f_true.shape)
    w = w_true + rng.normal(0, TABLE1_GYRO_SIGMA_RAD_S, w_true.shape)
    fixes = truth_g.enu_m + rng.normal(0, 1, truth_g.enu_m.shape) * gsig
    outlier = np.zeros(tg.size, dtype=bool)
    if opts.outlier_fraction > 0 and tg.size:
        k = int(round(opts.outlier_fraction * tg.size))
        idx = rng.choice(tg.size, size=k, replace=False)
        outlier[idx] = True
        size = rng.uniform(*opts.outlier_size_m, k)
        ang = rng.uniform(-np.pi, np.pi, k)
        fixes[idx, 0] += size * np.cos(ang)
        fixes[idx, 1] += size * np.sin(ang)
    # the nominal sample times (the biases evolve on the sensor's clock, not the jittered stamps)
    ta_nominal, tw_nominal = ta, tw
    if opts.jitter_s > 0:
        ta = ta + rng.normal(0, opts.jitter_s, ta.size)
        tw = tw + rng.normal(0, opts.jitter_s, tw.size)
        tg = tg + rng.normal(0, opts.jitter_s, tg.size)
    # last draws: the bias random walks' steps (always drawn, so that a seed gives the same
    # drift shape whatever its size, and the accelerometer's whether the gyro drifts or not)
    bias_a = _bias_series(ta_nominal, opts.accel_bias_m_s2, opts.accel_bias_rw,
                          rng.normal(0, 1, f.shape))
    bias_w = _bias_series(tw_nominal, opts.gyro_bias_rad_s, opts.gyro_bias_rw,
                          rng.normal(0, 1, w.shape))
    if opts.has_imu_bias():
        f = f + bias_a
        w = w + bias_w
    if opts.systematic:
        f = (f - TABLE2_ACCEL_OFFSET_M_S2) / TABLE2_ACCEL_SCALE
        w = w - TABLE2_GYRO_OFFSET_RAD_S
    t = np.unique(np.concatenate([tg, ta, tw]))
    truth = motion.truth(t)
    return SimulatedLog(
        PositionFixes(tg, fixes, gsig, outlier_prob=0.05),
        SpecificForce(ta, f, TABLE1_ACCEL_SIGMA_M_S2),
        AngularRate(tw, w, TABLE1_GYRO_SIGMA_RAD_S),
        truth.t_s, truth.enu_m, truth.world_from_device, truth.velocity_m_s, outlier, opts,
        truth_specific_force_m_s2=f_true, truth_angular_rate_rad_s=w_true,
        truth_accel_bias_m_s2=bias_a, truth_gyro_bias_rad_s=bias_w)


def simulate_stationary(duration_s: float = 60.0, rng: np.random.Generator | None = None,
                        gnss_hz: float = 1.0, accel_hz: float = 100.0, gyro_hz: float = 200.0,
                        accel_phase_s: float = 0.0013, gyro_phase_s: float = 0.0) -> SimulatedLog:
    """The paper's Section 4.3 set-up: a phone lying still, Table 1 noise, no offsets.

    The phone lies tilted a little (a random orientation near face-up) at the ENU origin.  The
    accelerometer reads f = R^T (a - g_w) with a = 0, g_w = (0, 0, -9.81); the gyro reads 0 (the
    earth's rotation is below the noise).  Sensor clocks are offset by a few ms (phones sample
    each sensor on its own clock), so every sample is its own rigid body in the paper's graph.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    R = exp_so3(np.array([0.1, -0.05, 0.0]) + rng.normal(0, 0.05, 3)) @ exp_so3(
        np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
    tg = np.arange(0.0, duration_s, 1.0 / gnss_hz)
    ta = np.arange(accel_phase_s, duration_s, 1.0 / accel_hz)
    tw = np.arange(gyro_phase_s, duration_s, 1.0 / gyro_hz)
    gnss = PositionFixes(tg, rng.normal(0.0, TABLE1_GNSS_SIGMA_M, (tg.size, 3)),
                         TABLE1_GNSS_SIGMA_M, outlier_prob=0.05)
    f_true = R.T @ np.array([0.0, 0.0, G])
    accel = SpecificForce(ta, f_true + rng.normal(0, TABLE1_ACCEL_SIGMA_M_S2, (ta.size, 3)),
                          TABLE1_ACCEL_SIGMA_M_S2)
    gyro = AngularRate(tw, rng.normal(0, TABLE1_GYRO_SIGMA_RAD_S, (tw.size, 3)),
                       TABLE1_GYRO_SIGMA_RAD_S)
    t = np.unique(np.concatenate([tg, ta, tw]))
    return SimulatedLog(gnss, accel, gyro, t, np.zeros((t.size, 3)),
                        np.broadcast_to(R, (t.size, 3, 3)).copy())

