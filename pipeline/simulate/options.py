"""The phone simulator's options, the paper's noise tables and the simulated log it returns
(:func:`pipeline.simulate.walk.simulate` draws it, :mod:`pipeline.simulate.write` writes it)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusion_core.graph import AngularRate, PositionFixes, SpecificForce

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
    # also write the phone's rotation vector (Orientation.csv), its heading turned by this from
    # magnetic north (a car's body, a magnetic mount), degrees; None: no orientation stream
    compass_turn_deg: float | None = None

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
