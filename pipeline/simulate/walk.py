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
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusion_core.graph import AngularRate, PositionFixes, SpecificForce
from fusion_core.rotation import G, exp_so3, log_so3
from pipeline.project import Project, atomic_write

#: Table 1 of the paper: one-sigma noise of the simulated sensors
TABLE1_GNSS_SIGMA_M = np.array([1.0, 1.0, 2.0])
TABLE1_ACCEL_SIGMA_M_S2 = 0.030
TABLE1_GYRO_SIGMA_RAD_S = float(np.deg2rad(0.055))
#: Table 2 of the paper: systematic errors (calibrated = scale * raw + offset)
TABLE2_ACCEL_SCALE = np.array([1.0023, 0.9904, 0.9888])
TABLE2_ACCEL_OFFSET_M_S2 = np.array([0.1149, 0.0889, 0.5064])
TABLE2_GYRO_OFFSET_RAD_S = np.array([0.0019, -0.0032, 0.0017])
#: ratio of a 2-D Gaussian's 68 % radius (what phones report as horizontal accuracy) to its
#: per-axis sigma: sqrt(-2 ln 0.32)
HORIZONTAL_ACCURACY_PER_SIGMA = float(np.sqrt(-2.0 * np.log(0.32)))
#: ``--bias-drift``: bias random walks of a phone IMU after calibration (MEMS parts of the
#: BMI160 / LSM6DS class; the values phone visual-inertial odometry is usually tuned with).
#: Over 2 minutes they drift by one sigma of 0.02 m/s^2 (about the accelerometer's white
#: noise) and 2.2e-4 rad/s (45 deg/h: an unaided heading wanders by 0.9 degrees one-sigma).
PHONE_ACCEL_BIAS_RW = 0.002  # m/s^2 per sqrt(s)
PHONE_GYRO_BIAS_RW = 2e-5  # rad/s per sqrt(s)
#: the ellipse scenario: semi-axes (a 60 m x 35 m loop) and the constant walking speed
ELLIPSE_SEMI_AXES_M = (30.0, 17.5)
ELLIPSE_SPEED_M_S = 1.5
#: the cruise scenario: constant speed, and a 90 degree turn taking 10 s every 40 s
CRUISE_SPEED_M_S = 12.0
CRUISE_TURN_EVERY_S = 40.0
CRUISE_TURN_S = 10.0

SCENARIOS = ("stationary", "walk", "drive", "ellipse", "cruise")


@dataclass
class SimulationOptions:
    """What to simulate (``fusemap simulate`` flags)."""

    scenario: str = "walk"  # stationary | walk | drive | ellipse | cruise
    duration_s: float | None = None  # None: 60 s stationary, 120 s walk/ellipse, 180 s drive/cruise
    seed: int = 0  # random seed
    gnss_hz: float = 1.0  # GNSS fix rate
    accel_hz: float = 100.0  # accelerometer rate
    gyro_hz: float = 200.0  # gyroscope rate
    gnss_sigma_m: tuple[float, float, float] | None = None  # per-axis; None: scenario default
    outlier_fraction: float = 0.0  # share of GNSS fixes moved by outlier_size_m
    outlier_size_m: tuple[float, float] = (30.0, 50.0)  # outlier displacement range, m
    gap: tuple[float, float] | None = None  # (start_s, length_s) with no GNSS fixes
    systematic: bool = False  # apply the paper's Table 2 scale/offset errors to the raw IMU
    jitter_s: float = 0.0  # one-sigma timestamp jitter of every sensor sample, s
    start_unix_s: float = 1780000000.0  # UTC start of the log (2026-05-28)
    origin: tuple[float, float, float] = (-32.00622, 115.89440, 20.0)  # lat, lon, h of start
    # phone top leaning forward from vertical, degrees (walk, ellipse, cruise); None: walk 35
    # (10 with photos), ellipse 20, cruise 10
    hold_pitch_deg: float | None = None
    turn_deg: float = 90.0  # walk: angle of each turn
    photos: bool = False  # render photos from the rear camera (fusemap run projects)
    # standing still before speeding up (over 3 s walking, 8 s driving), s; 0: moving at full
    # speed from the first sample; None: the scenario's own (walk, drive 5; ellipse, cruise 0)
    start_still_s: float | None = None
    # residual IMU biases (device frame, added to the calibrated measurement): a constant ...
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # ... plus a random walk starting at 0 on the first sample (m/s^2, rad/s per sqrt(s))
    accel_bias_rw: float = 0.0
    gyro_bias_rw: float = 0.0

    def resolved_duration(self) -> float:
        if self.duration_s is not None:
            return float(self.duration_s)
        return {"stationary": 60.0, "walk": 120.0, "drive": 180.0, "ellipse": 120.0,
                "cruise": 180.0}[self.scenario]

    def resolved_start_still(self) -> float:
        """Seconds of standing still at the start of the log, before the ramp up to speed
        (0: no standing start and no ramp; stationary: 0, it never moves)."""
        if self.start_still_s is not None:
            return float(self.start_still_s)
        return {"stationary": 0.0, "walk": 5.0, "drive": 5.0, "ellipse": 0.0,
                "cruise": 0.0}[self.scenario]

    def has_imu_bias(self) -> bool:
        """Whether the IMU measurements carry a residual bias (a constant or a drift)."""
        return bool(np.any(np.asarray(self.accel_bias_m_s2) != 0)
                    or np.any(np.asarray(self.gyro_bias_rad_s) != 0)
                    or self.accel_bias_rw > 0 or self.gyro_bias_rw > 0)


@dataclass
class Truth:
    """The true motion, sampled at times t_s (seconds from the start of the log)."""

    t_s: NDArray[np.float64]
    enu_m: NDArray[np.float64]
    velocity_m_s: NDArray[np.float64]
    accel_m_s2: NDArray[np.float64]  # world frame, gravity not included
    world_from_device: NDArray[np.float64]


@dataclass
class SimulatedLog:
    """Sensor streams (times from the log start, s) and the truth they were drawn from
    (world = ENU about the start).  ``gnss_outlier`` flags the fixes that were moved.

    Per IMU sample (row k belongs to ``accel.f_m_s2[k]`` / ``gyro.w_rad_s[k]``): the noise-free,
    bias-free specific force and body rate (``truth_specific_force_m_s2``,
    ``truth_angular_rate_rad_s``, before any Table 2 distortion) and the bias that was added
    (``truth_accel_bias_m_s2``, ``truth_gyro_bias_rad_s``), so that without ``systematic`` the
    measurement is truth + bias + white noise."""

    gnss: PositionFixes
    accel: SpecificForce
    gyro: AngularRate
    truth_t_s: NDArray[np.float64]
    truth_enu_m: NDArray[np.float64]
    truth_world_from_device: NDArray[np.float64]
    truth_velocity_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    gnss_outlier: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    options: SimulationOptions = field(default_factory=SimulationOptions)
    truth_specific_force_m_s2: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, 3)))
    truth_angular_rate_rad_s: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, 3)))
    truth_accel_bias_m_s2: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    truth_gyro_bias_rad_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))


# ---------------------------------------------------------------------- smooth building blocks
def _smoothstep(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                 NDArray[np.float64]]:
    """C2 smoothstep 6x^5 - 15x^4 + 10x^3 on [0, 1] and its first two derivatives (in x)."""
    x = np.clip(x, 0.0, 1.0)
    s = x**3 * (10 - 15 * x + 6 * x**2)
    ds = 30 * x**2 * (1 - x) ** 2
    dds = 60 * x * (1 - x) * (1 - 2 * x)
    return s, ds, dds


def _rot_z(a: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    R[..., 2, 2] = 1.0
    return R


def _start_ramp(t: NDArray[np.float64], still_s: float, ramp_s: float) -> tuple[
        NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Speed factor r(t) of a standing start: 0 until ``still_s``, a C2 smoothstep up to 1 over
    ``ramp_s``, then 1.  Returns r, dr/dt, d2r/dt2 and the distance factor D(t) = int_0^t r, so
    that a cruising speed v gives speed v r, acceleration v dr/dt and distance v D.  The
    smoothstep integrates to ramp_s (x^6 - 3 x^5 + 5/2 x^4), x = (t - still_s) / ramp_s, which is
    ramp_s / 2 at the end of the ramp.  ``still_s`` = 0: no standing start and no ramp, the
    motion is at full speed from the first sample (r = 1, D = t)."""
    if still_s <= 0:
        return np.ones_like(t), np.zeros_like(t), np.zeros_like(t), np.asarray(t, dtype=float)
    x = (t - still_s) / ramp_s
    r, dr, ddr = _smoothstep(x)
    xc = np.clip(x, 0.0, 1.0)
    dist = ramp_s * (xc**4 * (2.5 - 3 * xc + xc**2) + np.maximum(x - 1.0, 0.0))
    return r, dr / ramp_s, ddr / ramp_s**2, dist


def _gait_bob(t: NDArray[np.float64], f_step: float, r: NDArray[np.float64],
              dr: NDArray[np.float64], ddr: NDArray[np.float64]) -> tuple[
        NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Vertical bob of a phone held by a walker: u = A r(t) sin(w t), A = 3 cm, w = 2 pi f_step,
    faded in by the start ramp r; returns u and its first two time derivatives."""
    w = 2 * np.pi * f_step
    A = 0.03
    s, c = np.sin(w * t), np.cos(w * t)
    u = A * r * s
    du = A * (dr * s + r * w * c)
    ddu = A * (ddr * s + 2 * dr * w * c - r * w**2 * s)
    return u, du, ddu


def _gait_sway(t: NDArray[np.float64], f_step: float, phase: NDArray[np.float64],
               r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Sway of a hand-held phone as a rotation vector (device frame, applied before the hold):
    1.5 and 2 degrees about x and y at the step frequency, 3 degrees about z at the stride
    frequency (half of it), faded in by the start ramp r."""
    w = 2 * np.pi * f_step
    return np.column_stack([
        np.deg2rad(1.5) * np.sin(w * t + phase[0]),
        np.deg2rad(2.0) * np.sin(w * t + phase[1]),
        np.deg2rad(3.0) * np.sin(w / 2 * t + phase[2])]) * r[:, None]


class _EllipseArc:
    """Arc length along the ellipse p(theta) = (a cos theta, b sin theta) (theta: the eccentric
    anomaly, counter-clockwise) and its inverse, to walk it at a constant path speed.

    The arc length S(theta) = int_0^theta sqrt(a^2 sin^2 + b^2 cos^2) is an incomplete elliptic
    integral of the second kind.  It is tabulated at n equal steps of theta by 8-point
    Gauss-Legendre quadrature (the integrand is analytic, so each step is exact to rounding),
    evaluated between table points by the same rule on the partial step, and inverted by
    Newton's method (dS/dtheta is the integrand), also to rounding: the course it gives is
    smooth enough to be differentiated by the body-rate central difference.
    """

    def __init__(self, a: float, b: float, n: int = 256) -> None:
        self.a, self.b = float(a), float(b)
        self._x, self._w = np.polynomial.legendre.leggauss(8)
        self._theta = np.linspace(0.0, 2 * np.pi, n + 1)
        self._h = 2 * np.pi / n
        steps = self._quad(self._theta[:-1], self._theta[1:])
        self._s = np.concatenate([[0.0], np.cumsum(steps)])
        self.perimeter = float(self._s[-1])

    def ds_dtheta(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.hypot(self.a * np.sin(theta), self.b * np.cos(theta))

    def _quad(self, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.float64]:
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        nodes = mid[..., None] + half[..., None] * self._x
        return np.asarray(half * (self.ds_dtheta(nodes) @ self._w), dtype=np.float64)

    def arc_length(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """S(theta) for any theta (a full turn adds one perimeter)."""
        laps = np.floor(theta / (2 * np.pi))
        rest = theta - laps * 2 * np.pi
        k = np.clip((rest / self._h).astype(int), 0, self._theta.size - 2)
        return laps * self.perimeter + self._s[k] + self._quad(self._theta[k], rest)

    def anomaly(self, s: NDArray[np.float64], iterations: int = 3) -> NDArray[np.float64]:
        """theta with S(theta) = s: a table look-up, then Newton steps, each squaring the error
        (about 4e-5 rad after the look-up, 5e-10 after one step, rounding after two)."""
        laps = np.floor(s / self.perimeter)
        rest = s - laps * self.perimeter
        theta = np.interp(rest, self._s, self._theta)
        for _ in range(iterations):
            theta = theta - (self.arc_length(theta) - rest) / self.ds_dtheta(theta)
        return np.asarray(laps * 2 * np.pi + theta, dtype=np.float64)

    def course(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """Direction of the tangent p'(theta) = (-a sin, b cos), from the x axis, continuous in
        theta: theta + pi/2 plus its angle from the circle's tangent u = (-sin, cos).  On u and
        on u turned left, (-cos, -sin), the tangent has the parts a sin^2 + b cos^2 > 0 and
        (a - b) sin cos, so the correction stays within +-pi/2."""
        sn, cs = np.sin(theta), np.cos(theta)
        return theta + np.pi / 2 + np.arctan2((self.a - self.b) * sn * cs,
                                              self.a * sn**2 + self.b * cs**2)

    def curvature(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """d(course)/d(arc length) = a b / (a^2 sin^2 + b^2 cos^2)^(3/2)."""
        return self.a * self.b / self.ds_dtheta(theta) ** 3


@dataclass
class _Motion:
    """Analytic motion: speed s(t) along course beta(t) (ENU, from east, counter-clockwise),
    vertical offset u(t), and the device orientation R(t)."""

    speed: Callable[[NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64]]]
    course: Callable[[NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64]]]
    vertical: Callable[[NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64],
                                                     NDArray[np.float64]]]
    orientation: Callable[[NDArray[np.float64]], NDArray[np.float64]]

    def truth(self, t: NDArray[np.float64], fine_dt: float = 5e-4) -> Truth:
        s, ds = self.speed(t)
        b, db = self.course(t)
        u, du, ddu = self.vertical(t)
        cb, sb = np.cos(b), np.sin(b)
        vel = np.column_stack([s * cb, s * sb, du])
        acc = np.column_stack([ds * cb - s * db * sb, ds * sb + s * db * cb, ddu])
        # horizontal position: integrate the analytic velocity on a fine grid (trapezoid;
        # the error is O(h^2 * jerk * T), far below a millimetre here)
        T = float(t.max()) if t.size else 0.0
        n = int(np.ceil(T / fine_dt)) + 2
        tf = np.asarray(np.arange(n + 1) * fine_dt, dtype=np.float64)
        sf, _ = self.speed(tf)
        bf, _ = self.course(tf)
        vf = np.column_stack([sf * np.cos(bf), sf * np.sin(bf)])
        cum = np.zeros((n + 1, 2))
        cum[1:] = np.cumsum(fine_dt / 2 * (vf[1:] + vf[:-1]), axis=0)
        k = np.clip(np.searchsorted(tf, t, side="right") - 1, 0, n - 1)
        frac = (t - tf[k])[:, None]
        enu = np.column_stack([cum[k] + frac * (vf[k] + vel[:, :2]) / 2, u])
        return Truth(t, enu, vel, acc, self.orientation(t))

    def body_rates(self, t: NDArray[np.float64], h: float = 1e-4) -> NDArray[np.float64]:
        """w = vee(R^T dR/dt) by a central difference of the analytic orientation."""
        Ra = self.orientation(t - h / 2)
        Rb = self.orientation(t + h / 2)
        return log_so3(np.swapaxes(Ra, -1, -2) @ Rb) / h


def _block_course(turn_times: list[float], turn_angles: list[float], turn_s: float,
                  start: float) -> Callable:
    def course(t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        b = np.full_like(t, start, dtype=float)
        db = np.zeros_like(t, dtype=float)
        for t0, ang in zip(turn_times, turn_angles, strict=True):
            s, ds, _ = _smoothstep((t - t0) / turn_s)
            b = b + ang * s
            db = db + ang * ds / turn_s
        return b, db
    return course


def _held_orientation(pitch_from_vertical_rad: float) -> NDArray[np.float64]:
    """world_from_device of a phone facing east, held upright with its top leaning forward by
    the given angle: rear camera (-z) looks forward and down by that angle."""
    p = pitch_from_vertical_rad
    fwd, up = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    y = np.cos(p) * up + np.sin(p) * fwd
    z = -np.cos(p) * fwd + np.sin(p) * up
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


def _motion(opts: SimulationOptions, rng: np.random.Generator) -> _Motion:
    T = opts.resolved_duration()
    if opts.scenario == "stationary":
        R = exp_so3(np.array([0.1, -0.05, 0.0]) + rng.normal(0, 0.05, 3)) @ exp_so3(
            np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))

        def zero2(t):
            return np.zeros_like(t), np.zeros_like(t)

        return _Motion(zero2, zero2, lambda t: (np.zeros_like(t),) * 3,
                       lambda t: np.broadcast_to(R, t.shape + (3, 3)).copy())
    if opts.scenario == "walk":
        v0, f_step = 1.4, 1.8 + 0.2 * rng.random()
        start_still = opts.resolved_start_still()
        course0 = rng.uniform(-np.pi, np.pi)
        # through a street grid: a 90 degree turn every 15 s, mostly left
        legs = np.arange(start_still + 12.0, T - 5.0, 15.0)
        turn = np.deg2rad(opts.turn_deg)
        angles = [turn if i % 3 != 2 else -turn for i in range(len(legs))]
        course = _block_course(list(legs), angles, 4.0, course0)
        pitch = opts.hold_pitch_deg if opts.hold_pitch_deg is not None else (
            10.0 if opts.photos else 35.0)
        hold = _held_orientation(np.deg2rad(pitch))
        sway_phase = rng.uniform(0, 2 * np.pi, 3)

        def ramp(t):
            return _start_ramp(t, start_still, 3.0)

        def speed(t):
            r, dr, _, _ = ramp(t)
            w = 2 * np.pi * f_step
            g = 1 + 0.12 * np.sin(w * t)  # the speed surges at each step
            return v0 * r * g, v0 * (dr * g + r * 0.12 * w * np.cos(w * t))

        def vertical(t):
            r, dr, ddr, _ = ramp(t)
            return _gait_bob(t, f_step, r, dr, ddr)

        def orientation(t):
            b, _ = course(t)
            return _rot_z(b) @ exp_so3(_gait_sway(t, f_step, sway_phase, ramp(t)[0])) @ hold

        return _Motion(speed, course, vertical, orientation)
    if opts.scenario == "ellipse":
        return _ellipse_motion(opts, rng)
    if opts.scenario == "cruise":
        return _cruise_motion(opts, rng)
    if opts.scenario == "drive":
        start_still = opts.resolved_start_still()
        course0 = rng.uniform(-np.pi, np.pi)
        legs = np.arange(start_still + 25.0, T - 5.0, 30.0)
        angles = [np.pi / 2] * len(legs)
        course = _block_course(list(legs), angles, 6.0, course0)
        hold = _held_orientation(np.deg2rad(10.0))
        f_var = 1 / 40.0

        def speed(t):
            r, dr, _, _ = _start_ramp(t, start_still, 8.0)
            base = 12.5 + 2.5 * np.sin(2 * np.pi * f_var * t)
            dbase = 2.5 * 2 * np.pi * f_var * np.cos(2 * np.pi * f_var * t)
            # slow down in the turns
            slow = np.ones_like(t)
            dslow = np.zeros_like(t)
            for t0 in legs:
                x = (t - t0 + 3.0) / 6.0
                inside = (x > 0) & (x < 1)
                bump = np.where(inside, np.sin(np.pi * np.clip(x, 0, 1)) ** 2, 0.0)
                dbump = np.where(inside, np.pi / 6.0 * np.sin(2 * np.pi * np.clip(x, 0, 1)),
                                 0.0)
                slow = slow - 0.4 * bump
                dslow = dslow - 0.4 * dbump
            return r * base * slow, (dr * base * slow + r * dbase * slow + r * base * dslow)

        def vertical(t):
            z = np.zeros_like(t)
            return z, z, z

        def orientation(t):
            b, _ = course(t)
            return _rot_z(b) @ hold

        return _Motion(speed, course, vertical, orientation)
    raise ValueError(f"unknown scenario {opts.scenario!r}: choose one of {', '.join(SCENARIOS)}")


def _level(t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                             NDArray[np.float64]]:
    z = np.zeros_like(t)
    return z, z, z


def _ellipse_motion(opts: SimulationOptions, rng: np.random.Generator) -> _Motion:
    """A walk counter-clockwise around a 60 m x 35 m ellipse at a constant path speed v.

    Parametrised by the arc length s(t) = v D(t) (D: the start ramp's distance factor, D = t
    without a standing start): the eccentric anomaly is theta(s) = S^-1(S(theta0) + s), the
    course the ellipse's tangent direction at theta (plus the major axis' heading) and the
    course rate v r(t) kappa(theta), kappa the curvature; so the acceleration is purely
    centripetal, v^2 kappa between 1.5^2 * 17.5 / 30^2 = 0.044 and 1.5^2 * 30 / 17.5^2 =
    0.22 m/s^2.  Gait: the walk's vertical bob and sway at a step frequency of 1.8-2 Hz (no
    speed surge: the path speed is constant).  Random: the step frequency, the heading of the
    major axis and the start point theta0 on the ellipse.
    """
    v0, f_step = ELLIPSE_SPEED_M_S, 1.8 + 0.2 * rng.random()
    heading = rng.uniform(-np.pi, np.pi)
    theta0 = rng.uniform(0.0, 2 * np.pi)
    sway_phase = rng.uniform(0, 2 * np.pi, 3)
    start_still = opts.resolved_start_still()
    arc = _EllipseArc(*ELLIPSE_SEMI_AXES_M)
    s0 = float(arc.arc_length(np.array([theta0]))[0])
    pitch = opts.hold_pitch_deg if opts.hold_pitch_deg is not None else 20.0
    hold = _held_orientation(np.deg2rad(pitch))

    def ramp(t):
        return _start_ramp(t, start_still, 3.0)

    def speed(t):
        r, dr, _, _ = ramp(t)
        return v0 * r, v0 * dr

    def course(t):
        r, _, _, dist = ramp(t)
        theta = arc.anomaly(s0 + v0 * dist)
        return heading + arc.course(theta), v0 * r * arc.curvature(theta)

    def vertical(t):
        r, dr, ddr, _ = ramp(t)
        return _gait_bob(t, f_step, r, dr, ddr)

    def orientation(t):
        b, _ = course(t)
        return _rot_z(b) @ exp_so3(_gait_sway(t, f_step, sway_phase, ramp(t)[0])) @ hold

    return _Motion(speed, course, vertical, orientation)


def _cruise_motion(opts: SimulationOptions, rng: np.random.Generator) -> _Motion:
    """A car at a constant 12 m/s, the phone fixed in a holder (no vibration, no sway).

    The course turns by 90 degrees over 10 s (a C2 smoothstep: a peak rate of 15/8 * (pi/2) /
    10 = 0.29 rad/s, a centripetal 3.5 m/s^2) every 40 s, first 20 s after getting going,
    alternately left and right; straight between the turns, where the specific force is
    gravity alone.  Random: the initial course.
    """
    T = opts.resolved_duration()
    v0 = CRUISE_SPEED_M_S
    start_still = opts.resolved_start_still()
    course0 = rng.uniform(-np.pi, np.pi)
    legs = np.arange(start_still + CRUISE_TURN_EVERY_S / 2, T - CRUISE_TURN_S,
                     CRUISE_TURN_EVERY_S)
    angles = [np.pi / 2 if i % 2 == 0 else -np.pi / 2 for i in range(len(legs))]
    course = _block_course(list(legs), angles, CRUISE_TURN_S, course0)
    pitch = opts.hold_pitch_deg if opts.hold_pitch_deg is not None else 10.0
    hold = _held_orientation(np.deg2rad(pitch))

    def speed(t):
        r, dr, _, _ = _start_ramp(t, start_still, 8.0)
        return v0 * r, v0 * dr

    def orientation(t):
        b, _ = course(t)
        return _rot_z(b) @ hold

    return _Motion(speed, course, _level, orientation)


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
    motion = _motion(opts, rng)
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


def _write_bias_truth(path: Path, t_unix_s: NDArray[np.float64], bias: NDArray[np.float64],
                      constant: tuple[float, float, float], rw: float, unit: str,
                      write_csv: bool) -> dict:
    """One sensor's true residual bias for truth.json (its settings and the bias at the first
    and last sample and its mean), and its every sample as CSV (time_unix_s, bx, by, bz) when
    ``write_csv`` (a log with biases; the file is named in the summary, else None)."""
    import io

    out: dict = {"unit": unit, "constant": [float(v) for v in constant],
                 "random_walk_per_sqrt_s": float(rw), "csv": None}
    if bias.shape[0] != t_unix_s.size or not t_unix_s.size:
        return out  # a log without a bias truth (simulate_stationary)
    out.update(start=bias[0].tolist(), end=bias[-1].tolist(), mean=bias.mean(axis=0).tolist())
    if write_csv:
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack([t_unix_s, bias]), delimiter=",", comments="",
                   fmt=["%.6f"] + ["%.9g"] * 3, header="time_unix_s,bx,by,bz")
        atomic_write(path, buf.getvalue().encode())
        out["csv"] = path.name
    return out


def write_project(sim: SimulatedLog, project: Project, sensors: bool = True) -> dict:
    """Write the simulated log as a real Sensor Logger export (Android: TotalAcceleration with
    gravity, Accelerometer without, Gravity, Gyroscope, Location, Metadata) into
    ``PROJECT/sensors/`` and the truth beside the project (``PROJECT_truth/``): ``trajectory.csv``
    (100 Hz), ``truth.json`` (the summary, returned; ``imu_bias`` gives each sensor's residual
    bias: the constant, the random walk's intensity, and the true bias at the first and last
    sample and its mean) and, for a log with biases, ``accel_bias.csv`` and ``gyro_bias.csv``
    (the true bias at every sample, in the device frame)."""
    import io
    import json

    import pymap3d

    from pipeline.io.sensorlog import GnssFixes, SensorLog, Vector3Stream, write_sensor_logger

    o = sim.options
    t0 = o.start_unix_s
    lat0, lon0, h0 = o.origin
    g = sim.gnss
    lat, lon, h = pymap3d.enu2geodetic(g.enu_m[:, 0], g.enu_m[:, 1], g.enu_m[:, 2],
                                       lat0, lon0, h0)
    n = g.t_s.size
    gnss = GnssFixes(t_s=g.t_s + t0, lat_deg=np.asarray(lat), lon_deg=np.asarray(lon),
                     h_m=np.asarray(h),
                     horizontal_accuracy_m=g.sigma_m[:, 0] * HORIZONTAL_ACCURACY_PER_SIGMA,
                     vertical_accuracy_m=g.sigma_m[:, 2].copy(),
                     speed_m_s=np.full(n, np.nan), bearing_deg=np.full(n, np.nan),
                     source="simulated")
    # the phone's own gravity estimate: the true gravity direction in the device frame
    ti = np.clip(np.searchsorted(sim.truth_t_s, sim.accel.t_s), 0, sim.truth_t_s.size - 1)
    grav = np.einsum("nji,j->ni", sim.truth_world_from_device[ti], np.array([0.0, 0.0, G]))
    acc = Vector3Stream("accelerometer", sim.accel.t_s + t0, sim.accel.f_m_s2, "m/s^2",
                        "simulated")
    gyr = Vector3Stream("gyroscope", sim.gyro.t_s + t0, sim.gyro.w_rad_s, "rad/s", "simulated")
    gra = Vector3Stream("gravity", sim.accel.t_s + t0, grav, "m/s^2", "simulated")
    log = SensorLog(format="sensorlogger", accelerometer=acc, gyroscope=gyr, magnetometer=None,
                    gravity=gra, gnss=gnss, orientation_t_s=None, orientation_wxyz=None,
                    metadata={"device name": f"fusemap simulated phone ({o.scenario})",
                              "platform": "android", "recording timezone": "UTC"},
                    rejected={}, time_is_utc=True, source="simulated")
    if sensors:
        write_sensor_logger(log, project.sensors_dir, platform="android")
    # truth at 100 Hz
    tdir = project.truth_dir()
    tdir.mkdir(parents=True, exist_ok=True)
    tt = sim.truth_t_s
    keep = np.unique(np.searchsorted(tt, np.arange(tt[0], tt[-1], 0.01)))
    tlat, tlon, th = pymap3d.enu2geodetic(sim.truth_enu_m[keep, 0], sim.truth_enu_m[keep, 1],
                                          sim.truth_enu_m[keep, 2], lat0, lon0, h0)
    from fusion_core.rotation import quat_from_matrix

    q = quat_from_matrix(sim.truth_world_from_device[keep])
    vel = sim.truth_velocity_m_s[keep] if sim.truth_velocity_m_s.size else np.zeros((keep.size, 3))
    cols = np.column_stack([tt[keep] + t0, tlat, tlon, th, sim.truth_enu_m[keep], q, vel])
    buf = io.StringIO()
    np.savetxt(buf, cols, delimiter=",", comments="",
               fmt=["%.6f", "%.9f", "%.9f", "%.4f"] + ["%.5f"] * 3 + ["%.8f"] * 4 + ["%.5f"] * 3,
               header="time_unix_s,lat_deg,lon_deg,h_m,e_m,n_m,u_m,qw,qx,qy,qz,ve_m_s,vn_m_s,"
                      "vu_m_s")
    atomic_write(tdir / "trajectory.csv", buf.getvalue().encode())
    summary = {
        "scenario": o.scenario, "seed": o.seed, "duration_s": o.resolved_duration(),
        "enu_origin": {"lat_deg": lat0, "lon_deg": lon0, "h_m": h0},
        "start_unix_s": t0, "gnss_sigma_m": g.sigma_m[0].tolist(),
        "gnss_outliers": int(sim.gnss_outlier.sum()),
        "gnss_outlier_times_unix_s": (g.t_s[sim.gnss_outlier] + t0).tolist(),
        "gap": o.gap, "systematic_table2": o.systematic, "jitter_s": o.jitter_s,
        "noise": {"accel_sigma_m_s2": TABLE1_ACCEL_SIGMA_M_S2,
                  "gyro_sigma_rad_s": TABLE1_GYRO_SIGMA_RAD_S},
        "rates_hz": {"gnss": o.gnss_hz, "accelerometer": o.accel_hz, "gyroscope": o.gyro_hz},
        "start_still_s": None if o.scenario == "stationary" else o.resolved_start_still(),
    }
    summary["imu_bias"] = {
        "frame": "device", "added_to": "the calibrated measurement (before any Table 2 errors)",
        "accelerometer": _write_bias_truth(tdir / "accel_bias.csv", sim.accel.t_s + t0,
                                           sim.truth_accel_bias_m_s2, o.accel_bias_m_s2,
                                           o.accel_bias_rw, "m/s^2", o.has_imu_bias()),
        "gyroscope": _write_bias_truth(tdir / "gyro_bias.csv", sim.gyro.t_s + t0,
                                       sim.truth_gyro_bias_rad_s, o.gyro_bias_rad_s,
                                       o.gyro_bias_rw, "rad/s", o.has_imu_bias())}
    atomic_write(tdir / "truth.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def write_calibration_project(project: Project, seed: int = 0) -> dict:
    """A static 8-pose recording with the paper's Table 2 errors, for ``fusemap calibrate``."""
    from pipeline.io.sensorlog import SensorLog, Vector3Stream, write_sensor_logger
    from pipeline.simulate.static import simulate_static_poses

    t0 = SimulationOptions().start_unix_s
    ta, fa, tw, fw, truth = simulate_static_poses(np.random.default_rng(seed), t0_s=t0)
    log = SensorLog(format="sensorlogger",
                    accelerometer=Vector3Stream("accelerometer", ta, fa, "m/s^2", "simulated"),
                    gyroscope=Vector3Stream("gyroscope", tw, fw, "rad/s", "simulated"),
                    magnetometer=None, gravity=None, gnss=None, orientation_t_s=None,
                    orientation_wxyz=None,
                    metadata={"device name": "fusemap simulated phone (calibration)",
                              "platform": "android", "recording timezone": "UTC"},
                    rejected={}, time_is_utc=True, source="simulated")
    write_sensor_logger(log, project.sensors_dir, platform="android")
    cal = truth["calibration"]
    summary = {"scenario": "calibration", "seed": seed, "poses": 8,
               "accel_scale": np.asarray(cal.accel_scale).tolist(),
               "accel_offset_m_s2": np.asarray(cal.accel_offset_m_s2).tolist(),
               "gyro_offset_rad_s": np.asarray(cal.gyro_offset_rad_s).tolist()}
    import json

    tdir = project.truth_dir()
    atomic_write(tdir / "truth.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


#: the simulated photos' camera: 640x480, focal 500 px (35 mm equivalent 27 mm), clock offset
PHOTO_EVERY_S = 2.0
PHOTO_CLOCK_OFFSET_S = 0.42  # camera clock minus log clock
PHOTO_GEOTAG_SIGMA_M = (3.0, 3.0, 5.0)
PHOTO_TIMEZONE_H = 8.0  # Perth


def write_photos(sim: SimulatedLog, project: Project, every_s: float = PHOTO_EVERY_S,
                 clock_offset_s: float = PHOTO_CLOCK_OFFSET_S) -> dict:
    """Render the rear camera's photos along the true trajectory into ``PROJECT/images/`` as a
    phone writes them: JPEG with EXIF (noisy geotag with its accuracy, local time + SubSec +
    OffsetTime on the camera's clock, Orientation 1, focal length), and their truth (camera
    centres, world_from_camera, log-clock times) into the truth folder."""
    import datetime as dt
    import json

    import cv2
    import pymap3d

    from pipeline.photos.exif import write_photo_exif
    from pipeline.simulate.render import SceneOptions, build_scene, render_photos

    o = sim.options
    rng = np.random.default_rng(o.seed + 1000)
    sopt = SceneOptions(seed=o.seed)
    scene = build_scene(sim.truth_enu_m, sopt)
    # photos while walking (after the standing start), every every_s
    photos = render_photos(sim, scene, sopt, every_s=every_s, time_offset_s=6.0)
    project.images_dir.mkdir(parents=True, exist_ok=True)
    lat0, lon0, h0 = o.origin
    tz = dt.timezone(dt.timedelta(hours=PHOTO_TIMEZONE_H))
    diag = float(np.hypot(sopt.width, sopt.height))
    f35 = sopt.focal_px / diag * np.hypot(36.0, 24.0)
    truth = []
    for k, ph in enumerate(photos):
        name = f"IMG_{k + 1:04d}.jpg"
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(ph["image"], cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not ok:  # pragma: no cover - cv2 encodes any uint8 image
            raise RuntimeError("JPEG encoding failed")
        noisy = ph["centre_enu_m"] + rng.normal(0, 1, 3) * np.asarray(PHOTO_GEOTAG_SIGMA_M)
        lat, lon, h = pymap3d.enu2geodetic(*noisy, lat0, lon0, h0)
        t_log = o.start_unix_s + float(ph["t_s"])
        t_cam = t_log + clock_offset_s
        write_photo_exif(
            buf.tobytes(), project.images_dir / name, lat_deg=float(lat), lon_deg=float(lon),
            alt_m=float(h), gps_accuracy_m=PHOTO_GEOTAG_SIGMA_M[0] * HORIZONTAL_ACCURACY_PER_SIGMA,
            capture_time=dt.datetime.fromtimestamp(t_cam, tz), orientation=1,
            focal_length_mm=4.0, focal_length_35mm=float(round(f35)),
            make="fusemap", model="simulated phone", width=sopt.width, height=sopt.height)
        truth.append({"image": name, "time_unix_s": t_log, "camera_time_unix_s": t_cam,
                      "centre_enu_m": np.asarray(ph["centre_enu_m"]).tolist(),
                      "world_from_camera": np.asarray(ph["world_from_camera"]).tolist()})
    from pipeline.simulate.render import CAMERA_FROM_DEVICE

    summary = {"photos": len(truth), "every_s": every_s, "time_offset_s": clock_offset_s,
               "camera_from_device": np.asarray(CAMERA_FROM_DEVICE).tolist(),
               "focal_px": sopt.focal_px, "geotag_sigma_m": list(PHOTO_GEOTAG_SIGMA_M),
               "cameras": truth}
    atomic_write(project.truth_dir() / "cameras.json",
                 (json.dumps(summary, indent=1) + "\n").encode())
    return summary
