"""Simulated phones: a ground-truth motion and the sensor streams a phone would record of it.

Scenarios (``fusemap simulate SCENARIO``):

* ``stationary``: the paper's Section 4.3 set-up, a phone lying still, Table 1 noise, GNSS 1 Hz,
  accelerometer 100 Hz, gyroscope 200 Hz;
* ``walk``: 1.4 m/s with gait (speed surge, vertical bob, sway at the step frequency), the phone
  held in front of the walker with its top pitched forward, around a block with turns; GNSS
  sigma 3 m;
* ``drive``: 10-15 m/s with a phone in a dashboard holder, around a block.

Physics: the truth is analytic (speed and course are smooth functions of time with analytic
derivatives), the specific force is f = R^T (a - g_w) with g_w = (0, 0, -9.81) (errata 2) and
the body rates are w = vee(R^T dR/dt), evaluated by a central difference of the analytic R(t).
Modifiers: GNSS outliers (fraction, size), a GNSS gap, the paper's Table 2 systematic errors
(raw = (true - offset) / scale), and timestamp jitter.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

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

SCENARIOS = ("stationary", "walk", "drive")


@dataclass
class SimulationOptions:
    """What to simulate (``fusemap simulate`` flags)."""

    scenario: str = "walk"  # stationary | walk | drive
    duration_s: float | None = None  # None: 60 s stationary, 120 s walk, 180 s drive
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
    hold_pitch_deg: float | None = None  # walk: phone top leaning forward; None: 35 (10 photos)
    turn_deg: float = 90.0  # walk: angle of each turn
    photos: bool = False  # render photos from the rear camera (fusemap run projects)

    def resolved_duration(self) -> float:
        if self.duration_s is not None:
            return float(self.duration_s)
        return {"stationary": 60.0, "walk": 120.0, "drive": 180.0}[self.scenario]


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
    (world = ENU about the start).  ``gnss_outlier`` flags the fixes that were moved."""

    gnss: PositionFixes
    accel: SpecificForce
    gyro: AngularRate
    truth_t_s: NDArray[np.float64]
    truth_enu_m: NDArray[np.float64]
    truth_world_from_device: NDArray[np.float64]
    truth_velocity_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    gnss_outlier: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    options: SimulationOptions = field(default_factory=SimulationOptions)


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
        v0, f_step, start_still = 1.4, 1.8 + 0.2 * rng.random(), 5.0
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

        def speed(t):
            r, dr, _ = _smoothstep((t - start_still) / 3.0)
            w = 2 * np.pi * f_step
            g = 1 + 0.12 * np.sin(w * t)
            return v0 * r * g, v0 * (dr / 3.0 * g + r * 0.12 * w * np.cos(w * t))

        def vertical(t):
            r, dr, ddr = _smoothstep((t - start_still) / 3.0)
            w = 2 * np.pi * f_step
            A = 0.03
            s, c = np.sin(w * t), np.cos(w * t)
            u = A * r * s
            du = A * (dr / 3 * s + r * w * c)
            ddu = A * (ddr / 9 * s + 2 * dr / 3 * w * c - r * w**2 * s)
            return u, du, ddu

        def orientation(t):
            b, _ = course(t)
            r, _, _ = _smoothstep((t - start_still) / 3.0)
            w = 2 * np.pi * f_step
            sway = np.column_stack([
                np.deg2rad(1.5) * np.sin(w * t + sway_phase[0]),
                np.deg2rad(2.0) * np.sin(w * t + sway_phase[1]),
                np.deg2rad(3.0) * np.sin(w / 2 * t + sway_phase[2])]) * r[:, None]
            return _rot_z(b) @ exp_so3(sway) @ hold

        return _Motion(speed, course, vertical, orientation)
    if opts.scenario == "drive":
        start_still = 5.0
        course0 = rng.uniform(-np.pi, np.pi)
        legs = np.arange(start_still + 25.0, T - 5.0, 30.0)
        angles = [np.pi / 2] * len(legs)
        course = _block_course(list(legs), angles, 6.0, course0)
        hold = _held_orientation(np.deg2rad(10.0))
        f_var = 1 / 40.0

        def speed(t):
            r, dr, _ = _smoothstep((t - start_still) / 8.0)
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
            return r * base * slow, (dr / 8.0 * base * slow + r * dbase * slow
                                     + r * base * dslow)

        def vertical(t):
            z = np.zeros_like(t)
            return z, z, z

        def orientation(t):
            b, _ = course(t)
            return _rot_z(b) @ hold

        return _Motion(speed, course, vertical, orientation)
    raise ValueError(f"unknown scenario {opts.scenario!r}: choose one of {', '.join(SCENARIOS)}")


def simulate(opts: SimulationOptions) -> SimulatedLog:
    """Draw a log of the given scenario (times are seconds from the start of the log)."""
    if opts.scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {opts.scenario!r}: choose one of "
                         f"{', '.join(SCENARIOS)}")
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
    if opts.systematic:
        f = (f - TABLE2_ACCEL_OFFSET_M_S2) / TABLE2_ACCEL_SCALE
        w = w - TABLE2_GYRO_OFFSET_RAD_S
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
    if opts.jitter_s > 0:
        ta = ta + rng.normal(0, opts.jitter_s, ta.size)
        tw = tw + rng.normal(0, opts.jitter_s, tw.size)
        tg = tg + rng.normal(0, opts.jitter_s, tg.size)
    t = np.unique(np.concatenate([tg, ta, tw]))
    truth = motion.truth(t)
    return SimulatedLog(
        PositionFixes(tg, fixes, gsig, outlier_prob=0.05),
        SpecificForce(ta, f, TABLE1_ACCEL_SIGMA_M_S2),
        AngularRate(tw, w, TABLE1_GYRO_SIGMA_RAD_S),
        truth.t_s, truth.enu_m, truth.world_from_device, truth.velocity_m_s, outlier, opts)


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


def write_project(sim: SimulatedLog, project: Project, sensors: bool = True) -> dict:
    """Write the simulated log as a real Sensor Logger export (Android: TotalAcceleration with
    gravity, Accelerometer without, Gravity, Gyroscope, Location, Metadata) into
    ``PROJECT/sensors/`` and the truth beside the project (``PROJECT_truth/``).  Returns the
    truth summary (also in ``truth.json``)."""
    import json

    import pymap3d

    from pipeline.sensorlog import GnssFixes, SensorLog, Vector3Stream, write_sensor_logger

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
    import io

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
    }
    atomic_write(tdir / "truth.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def write_calibration_project(project: Project, seed: int = 0) -> dict:
    """A static 8-pose recording with the paper's Table 2 errors, for ``fusemap calibrate``."""
    from pipeline.sensorlog import SensorLog, Vector3Stream, write_sensor_logger
    from pipeline.simulate_static import simulate_static_poses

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

    from pipeline.exif import write_photo_exif
    from pipeline.render import SceneOptions, build_scene, render_photos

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
    from pipeline.render import CAMERA_FROM_DEVICE

    summary = {"photos": len(truth), "every_s": every_s, "time_offset_s": clock_offset_s,
               "camera_from_device": np.asarray(CAMERA_FROM_DEVICE).tolist(),
               "focal_px": sopt.focal_px, "geotag_sigma_m": list(PHOTO_GEOTAG_SIGMA_M),
               "cameras": truth}
    atomic_write(project.truth_dir() / "cameras.json",
                 (json.dumps(summary, indent=1) + "\n").encode())
    return summary
