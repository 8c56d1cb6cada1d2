"""The simulator's true motions: analytic speed, course, height and orientation of each
scenario (``walk``, ``drive``, ``ellipse``, ``cruise``, ``stationary``; the scenarios are
described in :mod:`pipeline.simulate.walk`), sampled as a :class:`Truth`.

The speed and course are smooth functions of time with analytic derivatives, so velocity and
acceleration are exact; the horizontal position is their integral on a fine grid and the body
rates are a central difference of the analytic orientation R(t).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion_core.rotation import exp_so3, log_so3
from pipeline.simulate.options import SCENARIOS, SimulationOptions

#: the ellipse scenario: semi-axes (a 60 m x 35 m loop) and the constant walking speed
ELLIPSE_SEMI_AXES_M = (30.0, 17.5)
ELLIPSE_SPEED_M_S = 1.5
#: the cruise scenario: constant speed, and a 90 degree turn taking 10 s every 40 s
CRUISE_SPEED_M_S = 12.0
CRUISE_TURN_EVERY_S = 40.0
CRUISE_TURN_S = 10.0


@dataclass
class Truth:
    """The true motion, sampled at times t_s (seconds from the start of the log)."""

    t_s: NDArray[np.float64]
    enu_m: NDArray[np.float64]
    velocity_m_s: NDArray[np.float64]
    accel_m_s2: NDArray[np.float64]  # world frame, gravity not included
    world_from_device: NDArray[np.float64]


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
class Motion:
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


def scenario_motion(opts: SimulationOptions, rng: np.random.Generator) -> Motion:
    """The true motion of ``opts.scenario``; its random parts (course, gait, the phone's tilt)
    are drawn from ``rng`` in a fixed order."""
    T = opts.resolved_duration()
    if opts.scenario == "stationary":
        R = exp_so3(np.array([0.1, -0.05, 0.0]) + rng.normal(0, 0.05, 3)) @ exp_so3(
            np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))

        def zero2(t):
            return np.zeros_like(t), np.zeros_like(t)

        return Motion(zero2, zero2, lambda t: (np.zeros_like(t),) * 3,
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

        return Motion(speed, course, vertical, orientation)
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

        return Motion(speed, course, vertical, orientation)
    raise ValueError(f"unknown scenario {opts.scenario!r}: choose one of {', '.join(SCENARIOS)}")


def _level(t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                             NDArray[np.float64]]:
    z = np.zeros_like(t)
    return z, z, z


def _ellipse_motion(opts: SimulationOptions, rng: np.random.Generator) -> Motion:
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

    return Motion(speed, course, vertical, orientation)


def _cruise_motion(opts: SimulationOptions, rng: np.random.Generator) -> Motion:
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

    return Motion(speed, course, _level, orientation)
