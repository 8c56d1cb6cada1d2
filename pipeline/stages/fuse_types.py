"""What the fuse stage is told and what it returns: :class:`FuseOptions` (``[fuse]``),
:class:`FuseResult`, the engine and outcome enums, and the rule that picks the engine.

The enums are :class:`enum.StrEnum` whose values are the strings report.json has always
carried, so a report is unchanged whether it is written from the enum or the string.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion_core import AngularRate, PositionFixes, SpecificForce
from fusion_core.inertial import InertialStatus
from pipeline.options import COUNT, NON_NEGATIVE, POSITIVE, THREADS, Range, option
from pipeline.stages.steps import DEFAULT_STEP_LENGTH_M

__all__ = [
    "FUSE_MODES",
    "MAX_INERTIAL_GNSS_SIGMA_M",
    "MIN_IMU_COVER",
    "MIN_IMU_RATE_HZ",
    "FuseOptions",
    "FuseResult",
    "FusionEngine",
    "FusionMode",
    "FusionStatus",
    "imu_covers",
    "inertial_applies",
]


class FusionMode(enum.StrEnum):
    """``[fuse] mode``: the engine asked for (``FuseOptions.mode`` holds the value)."""

    DEFAULT = "default"  # the joint inertial chain when the log allows it, else the blocks
    BLOCKS = "blocks"  # per-axis mixture blocks, the IMU summarised
    PAPER = "paper"  # per-axis blocks, a rigid body per sample (Hollick et al. 2016)


#: the fusion modes (FuseOptions.mode)
FUSE_MODES = tuple(m.value for m in FusionMode)


class FusionEngine(enum.StrEnum):
    """The engine that fused (report.json's ``engine`` starts with the value)."""

    INERTIAL = "inertial chain (motion, IMU biases, heading mixture)"
    BLOCKS = "per-axis mixture blocks"


class FusionStatus(enum.StrEnum):
    """How a fusion ended, an expected outcome and not an error.  The inertial engine's values
    are :class:`fusion_core.inertial.InertialStatus`'s (report.json's ``status``); the blocks
    report no status of their own, only ``converged``."""

    OK = InertialStatus.OK.value
    RECOVERED = InertialStatus.RECOVERED.value
    DIVERGED = InertialStatus.DIVERGED.value
    MANY_REJECTED = InertialStatus.MANY_REJECTED.value
    NOT_CONVERGED = "not converged"  # the blocks: a solve ran out of sweeps

    @classmethod
    def of_report(cls, report: dict[str, Any]) -> FusionStatus:
        """The status a fusion's report.json part records (a cached fusion's)."""
        if "status" in report:
            return cls(report["status"])
        return cls.OK if report.get("converged", True) else cls.NOT_CONVERGED


@dataclass
class FuseOptions:
    """``[fuse]`` in fusemap.toml."""

    mode: str = option(
        FusionMode.DEFAULT.value,
        'the engine: "default" (joint inertial chain: motion, IMU biases, heading '
        'mixture), "blocks" (per-axis mixture blocks, IMU summarised) or "paper" '
        "(per-axis blocks, a rigid body per sample)")
    rate_hz: float = option(
        10.0, "default / blocks mode: rigid bodies per second (plus every fix)", range=POSITIVE)
    jerk_psd: float = option(
        0.0,
        "white jerk PSD of the motion model, (m/s^3)^2/Hz; 0 = from the data",
        range=NON_NEGATIVE)
    accel_sigma_m_s2: float = option(
        0.03, "accelerometer white noise, one sigma, m/s^2 (paper Table 1)", range=POSITIVE)
    gyro_sigma_rad_s: float = option(
        float(np.deg2rad(0.055)),
        "gyroscope white noise, one sigma, rad/s (paper Table 1)",
        range=POSITIVE)
    gnss_outlier_prob: float = option(
        0.05,
        "prior share of wrong GNSS fixes (the uniform part)",
        range=Range(0.0, True, 1.0, False))
    reject_fix_chi2: float = option(
        16.27,
        "a fix whose 3-D residual exceeds this (chi2, 3 dof) after the first solve is "
        "dropped whole; 0: keep every fix",
        range=NON_NEGATIVE)
    default_gnss_accuracy_m: float = option(
        10.0, "a fix's accuracy when it reports none, m", range=POSITIVE)
    preintegrate: bool = option(
        True, "default mode: IMU-driven motion model (else point summaries)")
    max_imu_gap_s: float = option(
        0.5, "IMU gaps longer than this (s) are not bridged by preintegration", range=POSITIVE)
    zero_velocity: bool = option(True, "default mode: v = 0 where the IMU shows the phone at rest")
    hand_held_still: bool = option(
        True, "default mode: v = 0 +- 0.05 m/s where a hand-held phone is held still (hand "
        "tremor, no turning, GNSS not moving)")
    heading_from_motion: bool = option(True, "resolve the heading from accelerometer + GNSS")
    refine_heading: bool = option(True, "default mode: profile the heading over the whole log")
    refine_rate_hz: float = option(
        5.0, "rigid bodies per second of the heading-profiling graph", range=POSITIVE)
    motion_window_s: float = option(
        30.0, "window of the heading-from-motion fit, s", range=POSITIVE)
    max_iterations: int = option(20, "engine sweeps", range=COUNT)
    threads: int = option(2, "engine threads", range=THREADS)
    kernels: int = option(5, "Gaussian kernels per message (K)", range=Range(1, True, 100))
    accel_bias_sigma_m_s2: float = option(
        0.1, "default mode: prior one sigma of the residual accelerometer bias, m/s^2")
    gyro_bias_sigma_deg_s: float = option(
        0.1, "default mode: prior one sigma of the gyroscope bias, deg/s")
    accel_bias_rw: float = option(
        0.002, "default mode: accelerometer bias drift, m/s^2 per sqrt(s)")
    gyro_bias_rw_deg_s: float = option(
        0.001, "default mode: gyroscope bias drift, deg/s per sqrt(s)")
    heading_kernels: int = option(12, "default mode: kernels of the initial heading mixture")
    gnss_velocity: bool = option(
        True, "default mode: the fixes' speed and bearing as velocity constraints")
    compass: bool = option(
        True, "default mode: headings from the phone's orientation stream or compass")
    compass_check: bool = option(
        True, "default mode: measure the compass's offset from the heading the motion gives "
              "and take it out when it is beyond 3 sigma and 5 deg (a car's body, a magnetic "
              "mount); without a reference, count the compass as one reading")
    steps: bool = option(
        True, "blocks engine, fixes too poor to bound the track (indoors): a walking phone's "
        "steps (accelerometer) and fused heading as velocity constraints (pedestrian dead "
        "reckoning)")
    step_length_m: float = option(
        DEFAULT_STEP_LENGTH_M, "the walker's step length, m (a typical adult's by default)",
        range=POSITIVE)


def _no_fixes() -> NDArray[np.float64]:
    return np.zeros((0, 3))


@dataclass
class FuseResult:
    """What the fusion produced (times are UTC unix seconds, positions ENU metres about
    ``origin``)."""

    t_unix_s: NDArray[np.float64]
    enu_m: NDArray[np.float64]
    sigma_enu_m: NDArray[np.float64]
    velocity_m_s: NDArray[np.float64]
    world_from_device: NDArray[np.float64]
    heading_sigma_rad: NDArray[np.float64]
    origin: dict[str, float]
    report: dict[str, Any] = field(default_factory=dict)
    #: every position fix the fusion saw (log fixes, geotags, SfM centres; UTC) and whether
    #: it was rejected: the one source of the rejected-fix counts and marks
    fix_t_unix_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    fix_rejected: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    #: those fixes in ENU about ``origin``, the one-sigma per axis the fusion gave them (as
    #: stated, before the inertial engine's ``gnss_sigma_scale``), and their residual (fix
    #: minus the fused track at the fix's time, NaN outside the track's span), as
    #: :func:`pipeline.stages.fix_check.fix_agreement` judged them
    fix_enu_m: NDArray[np.float64] = field(default_factory=_no_fixes)
    fix_sigma_m: NDArray[np.float64] = field(default_factory=_no_fixes)
    fix_residual_m: NDArray[np.float64] = field(default_factory=_no_fixes)
    engine: FusionEngine = FusionEngine.BLOCKS
    status: FusionStatus = FusionStatus.OK


#: the inertial chain needs both IMU streams at this rate at least, over this share of the
#: fixes' time span (else the per-axis blocks fuse what there is)
MIN_IMU_RATE_HZ = 5.0
MIN_IMU_COVER = 0.5


#: fixes worse than this (median horizontal sigma, e.g. indoors) cannot bound an inertial
#: chain's drift (a phone's bias integrates to hundreds of metres in a minute): such logs are
#: fused by the per-axis blocks, whose motion prior keeps the track smooth
MAX_INERTIAL_GNSS_SIGMA_M = 10.0


def imu_covers(accel: SpecificForce, gyro: AngularRate, fixes: PositionFixes) -> bool:
    """Whether the log has an IMU the inertial chain can run on: both streams at
    ``MIN_IMU_RATE_HZ`` at least over ``MIN_IMU_COVER`` of the fixes' time span."""
    if min(accel.t_s.size, gyro.t_s.size) < 10:
        return False
    lo, hi = max(accel.t_s[0], gyro.t_s[0]), min(accel.t_s[-1], gyro.t_s[-1])
    rate = min(accel.t_s.size, gyro.t_s.size) / max(hi - lo, 1e-9)
    span = max(float(np.ptp(fixes.t_s)), 1e-9)
    cover = (min(hi, fixes.t_s[-1]) - max(lo, fixes.t_s[0])) / span
    return bool(rate >= MIN_IMU_RATE_HZ and cover >= MIN_IMU_COVER)


def inertial_applies(fixes: PositionFixes, accel: SpecificForce | None,
                     gyro: AngularRate | None, options: FuseOptions) -> bool:
    """The engine choice: the inertial chain in ``default`` mode when the log has an IMU it
    can run on (:func:`imu_covers`) and fixes good enough to bound its drift."""
    return (options.mode == FusionMode.DEFAULT and accel is not None and gyro is not None
            and imu_covers(accel, gyro, fixes)
            and float(np.median(fixes.sigma_m[:, :2])) <= MAX_INERTIAL_GNSS_SIGMA_M)
