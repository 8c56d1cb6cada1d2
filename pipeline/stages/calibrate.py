"""Accelerometer and gyroscope calibration from a static-pose log (paper Section 3.3, eq. 4,
Table 2; DESIGN errata 6).

The model and its file are :mod:`pipeline.stages.calibration`'s (per device axis,
``accel_calibrated = scale * accel_raw + offset``, ``gyro_calibrated = gyro_raw + offset``).
The accelerometer parameters come from a recording of the phone held still in several
orientations: on every static pose k the calibrated specific force must have length g, so
``scale`` and ``offset`` solve ``min sum_k n_k (|scale * mean_k + offset| - g)^2`` (the segment
means weighted by their sample count).  The gyro offset is minus the mean raw rate over the same
static segments.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from fusion_core.rotation import G
from pipeline.errors import BadInputError
from pipeline.io import read_log

# the calibration and its file, named from here too (the stage's inputs and outputs)
from pipeline.stages.calibration import (
    TABLE2,
    Calibration,
    read_calibration,
    write_calibration,
)

__all__ = ["TABLE2", "Calibration", "CalibrationReport", "detect_static_segments", "estimate",
           "read_calibration", "run", "write_calibration"]

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: two static poses whose mean accelerations differ by less than this angle are one orientation
DISTINCT_POSE_ANGLE_DEG = 10.0
#: the accelerometer model has 6 unknowns; fewer orientations leave it under-determined
MIN_POSES = 6


@dataclass
class CalibrationReport:
    """What :func:`estimate` used and how well the model fits."""

    static_segments: list[tuple[float, float]]  # (t0, t1) of each static pose, log clock, s
    poses_used: int  # static segments that entered the accelerometer fit
    accel_rms_residual_m_s2: float  # RMS over poses of |calibrated mean| - g, m/s^2
    gyro_samples: int  # gyro samples averaged for the offset
    warnings: list[str] = field(default_factory=list)
    distinct_orientations: int = 0  # poses further apart than DISTINCT_POSE_ANGLE_DEG
    accel_sigma_m_s2: list[float] = field(default_factory=list)  # per-axis noise SD when static
    gyro_sigma_rad_s: list[float] = field(default_factory=list)  # per-axis noise SD when static

    def to_dict(self) -> dict[str, Any]:
        return {
            "static_segments": [[float(a), float(b)] for a, b in self.static_segments],
            "poses_used": self.poses_used,
            "distinct_orientations": self.distinct_orientations,
            "accel_rms_residual_m_s2": self.accel_rms_residual_m_s2,
            "gyro_samples": self.gyro_samples,
            "accel_sigma_m_s2": self.accel_sigma_m_s2,
            "gyro_sigma_rad_s": self.gyro_sigma_rad_s,
            "warnings": list(self.warnings),
        }


def _window_stats(
    t_s: NDArray[np.float64], x: NDArray[np.float64], centres: NDArray[np.float64], half_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int_]]:
    """Mean (m, 3), total SD sqrt(trace cov) (m,) and count (m,) of the samples of ``x`` with
    |t - centre| <= half_s, for every centre; O(n + m log n) with cumulative sums."""
    x = x - np.median(x, axis=0)  # keep the cumulative sums small (cancellation in E[x^2]-E[x]^2)
    c1 = np.vstack([np.zeros((1, 3)), np.cumsum(x, axis=0)])
    c2 = np.concatenate([[0.0], np.cumsum(np.sum(x * x, axis=1))])
    lo = np.searchsorted(t_s, centres - half_s, side="left")
    hi = np.searchsorted(t_s, centres + half_s, side="right")
    n = hi - lo
    nn = np.maximum(n, 1)[:, None]
    s1 = c1[hi] - c1[lo]
    mean = s1 / nn
    var = (c2[hi] - c2[lo]) / nn[:, 0] - np.sum(mean * mean, axis=1)  # E|x|^2 - |E x|^2
    return mean, np.sqrt(np.maximum(var, 0.0)), n


def _noise_floor(sd: NDArray[np.float64], quantile: float) -> float:
    """Robust noise floor: a low quantile of the windowed SDs (a calibration log is mostly still,
    so the quietest windows are the static ones; moving windows only raise the upper tail)."""
    return float(np.quantile(sd, quantile)) if sd.size else 0.0


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) index ranges of the True runs of ``mask``."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(),
                    strict=True))


def _stream(t_s: ArrayLike, x: ArrayLike, name: str,
            t_name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A (n,) time vector and its (n, 3) samples as float arrays; ValueError otherwise."""
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(x, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or t.shape != (v.shape[0],):
        raise ValueError(f"{name} must be (n, 3) with {t_name} (n,), got {v.shape} and {t.shape}")
    if np.any(np.diff(t) < 0):
        raise ValueError(f"{t_name} must be non-decreasing")
    return t, v


def detect_static_segments(
    t_s: ArrayLike, accel: ArrayLike, gyro_t: ArrayLike | None = None,
    gyro: ArrayLike | None = None, *, window_s: float = 1.0, min_duration_s: float = 2.0,
    threshold_factor: float = 2.5, floor_quantile: float = 0.1, trim_s: float = 0.25,
    merge_gap_s: float = 0.5, merge_tol_m_s2: float = 0.1, min_accel_floor_m_s2: float = 0.005,
    min_gyro_floor_rad_s: float = 5e-4,
) -> list[tuple[float, float]]:
    """Time intervals (t0, t1), s, during which the phone was held still.

    A sample at time t is still when, over the window [t - window_s/2, t + window_s/2]:
      * the accelerometer's total SD sqrt(trace cov(a)) (m/s^2) is at most threshold_factor times
        its noise floor -- the vector SD, not only the SD of |a|, so a rotation that keeps |a|
        constant still counts as motion;
      * if a gyro is given: the gyro's total SD (rad/s) is at most threshold_factor times its
        floor, and the window's mean rate minus the still-time median (the bias) is at most
        threshold_factor times the gyro floor (catches slow, steady turns).
    The noise floors are the ``floor_quantile`` quantile of the windowed SDs (robust to motion
    taking up to ~1 - floor_quantile of the log), but at least min_accel_floor_m_s2 and
    min_gyro_floor_rad_s (a quantised sensor can read exactly constant for a whole window; these
    are a few LSB of a phone IMU and well below Table 1's noise).  Still runs separated by at
    most merge_gap_s whose mean accelerations differ by at most merge_tol_m_s2 are merged; each
    run is trimmed by trim_s at both ends; runs shorter than min_duration_s are dropped.

    Parameters: t_s (n,) accelerometer times, s, increasing; accel (n, 3) raw specific force,
    m/s^2; gyro_t (m,) s and gyro (m, 3) rad/s, optional; window_s, min_duration_s, trim_s,
    merge_gap_s in s.
    """
    t, a = _stream(t_s, accel, "accel", "t_s")
    if not (window_s > 0 and min_duration_s >= 0 and threshold_factor > 0):
        raise ValueError("window_s > 0, min_duration_s >= 0 and threshold_factor > 0 required")
    if t.size < 3:
        return []
    half = window_s / 2.0
    _, a_sd, a_n = _window_stats(t, a, t, half)
    a_floor = max(_noise_floor(a_sd[a_n >= 3], floor_quantile), min_accel_floor_m_s2)
    still = (a_n >= 3) & (a_sd <= threshold_factor * a_floor)
    if gyro is not None and gyro_t is not None:
        tg, w = _stream(gyro_t, gyro, "gyro", "gyro_t")
        w_mean, w_sd, w_n = _window_stats(tg, w, t, half)
        ok = w_n >= 3
        w_floor = max(_noise_floor(w_sd[ok], floor_quantile), min_gyro_floor_rad_s)
        still &= ok & (w_sd <= threshold_factor * w_floor)
        if np.any(still):
            bias = np.median(w_mean[still], axis=0)
            still &= np.linalg.norm(w_mean - bias, axis=1) <= threshold_factor * w_floor

    # runs of still samples -> (t0, t1, mean accel); merge, trim, drop the short ones
    segs: list[list[Any]] = []
    for i0, i1 in _runs(still):
        t0, t1 = t[i0], t[i1 - 1]
        m = a[i0:i1].mean(axis=0)
        if (segs and t0 - segs[-1][1] <= merge_gap_s
                and np.linalg.norm(m - segs[-1][2]) <= merge_tol_m_s2):
            segs[-1][1] = t1
            continue
        segs.append([t0, t1, m])
    out = []
    for t0, t1, _ in segs:
        t0, t1 = t0 + trim_s, t1 - trim_s
        if t1 - t0 >= min_duration_s:
            out.append((float(t0), float(t1)))
    return out


def _distinct(directions: NDArray[np.float64], angle_deg: float) -> int:
    """Number of greedy clusters of unit vectors closer than ``angle_deg``."""
    reps: list[NDArray[np.float64]] = []
    cos_tol = math.cos(math.radians(angle_deg))
    for d in directions:
        if all(float(d @ r) < cos_tol for r in reps):
            reps.append(d)
    return len(reps)


def estimate(
    accel_t_s: ArrayLike, accel_raw: ArrayLike, gyro_t_s: ArrayLike | None,
    gyro_raw: ArrayLike | None, *, g: float = G, min_poses: int = MIN_POSES,
    segments: list[tuple[float, float]] | None = None, **detect_options: Any,
) -> tuple[Calibration, CalibrationReport]:
    """Accelerometer scale and offset and gyro offset from a static-pose recording.

    Hold the phone still (a few seconds each) in at least ``min_poses`` different orientations:
    the six faces of a box plus a couple of oblique ones is ideal.

    Parameters: accel_t_s (n,) s and accel_raw (n, 3) m/s^2 raw specific force; gyro_t_s (m,) s
    and gyro_raw (m, 3) rad/s raw rate, or None (gyro offset 0, with a warning); g the local
    gravity, m/s^2 (the paper uses 9.81; a 0.2 % error in g becomes a 0.2 % scale error);
    ``segments`` to skip detection; other keywords go to :func:`detect_static_segments`.

    Accelerometer: with m_k the mean raw vector of static pose k (n_k samples), solve
    min_{alpha, O} sum_k n_k (|alpha * m_k + O| - g)^2 by scipy least_squares from alpha = 1,
    O = 0.  Gyro: offset = -(mean raw rate over all static samples).

    Raises BadInputError when there are fewer than ``min_poses`` distinct orientations, the
    poses do not constrain every axis, or the result is implausible.
    """
    ta = np.asarray(accel_t_s, dtype=float)
    a = np.asarray(accel_raw, dtype=float)
    tg = None if gyro_t_s is None else np.asarray(gyro_t_s, dtype=float)
    w = None if gyro_raw is None else np.asarray(gyro_raw, dtype=float)
    warnings: list[str] = []
    if segments is None:
        segments = detect_static_segments(ta, a, tg, w, **detect_options)

    means, counts, pieces = [], [], []
    for t0, t1 in segments:
        sel = (ta >= t0) & (ta <= t1)
        if np.count_nonzero(sel) >= 3:
            means.append(a[sel].mean(axis=0))
            counts.append(np.count_nonzero(sel))
            pieces.append(a[sel] - means[-1])
    M = np.array(means).reshape(-1, 3)
    n_k = np.array(counts, dtype=float)
    dirs = M / np.maximum(np.linalg.norm(M, axis=1, keepdims=True), 1e-12)
    distinct = _distinct(dirs, DISTINCT_POSE_ANGLE_DEG)
    if distinct < min_poses:
        raise BadInputError(
            f"need >= {min_poses} static poses in different orientations, found {distinct} "
            f"({len(segments)} still segment(s))",
            fix=f"hold the phone still for >= 3 s in each of {min_poses}+ orientations (each face "
                f"down, plus oblique ones) and record again")

    wts = np.sqrt(n_k / n_k.mean())

    def residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return wts * (np.linalg.norm(p[:3] * M + p[3:], axis=1) - g)  # |alpha m_k + O| - g

    sol = least_squares(residual, np.r_[np.ones(3), np.zeros(3)], method="lm",
                        x_scale=np.r_[np.full(3, 0.01), np.full(3, 0.1)])
    s_min, s_max = np.linalg.svd(sol.jac, compute_uv=False)[[-1, 0]]
    if not sol.success or s_min < 1e-6 * s_max:
        raise BadInputError(
            "the static poses do not determine all six accelerometer parameters "
            f"(Jacobian condition {s_max / max(s_min, 1e-300):.1e})",
            fix="include poses with each axis pointing up and down (e.g. the six faces)")
    cal_fit = Calibration(accel_scale=sol.x[:3], accel_offset_m_s2=sol.x[3:])
    rms = float(np.sqrt(np.mean((np.linalg.norm(cal_fit.apply_accel(M), axis=1) - g) ** 2)))
    accel_sigma = np.std(np.vstack(pieces), axis=0, ddof=1) if pieces else np.zeros(3)
    # a pose's mean carries ~sigma/sqrt(n) noise; residuals far above that mean model error
    # (cross-axis misalignment, the phone not quite still, wrong g)
    expected = float(np.linalg.norm(accel_sigma) / np.sqrt(n_k.min()))
    if rms > max(10 * expected, 0.01):
        warnings.append(f"accelerometer fit residual {rms:.4f} m/s^2 is large: poses may not have "
                        "been still, or the axes are not orthogonal")

    gyro_offset = np.zeros(3)
    gyro_sigma = np.zeros(3)
    n_gyro = 0
    if tg is None or w is None or tg.size == 0:
        warnings.append("no gyroscope samples: gyro offset set to 0")
    else:
        sel = np.zeros(tg.size, dtype=bool)
        for t0, t1 in segments:
            sel |= (tg >= t0) & (tg <= t1)
        n_gyro = int(np.count_nonzero(sel))
        if n_gyro == 0:
            warnings.append("no gyroscope samples inside the static segments: gyro offset set to 0")
        else:
            gyro_offset = -w[sel].mean(axis=0)  # calibrated rate at rest is 0
            if n_gyro > 1:
                gyro_sigma = np.std(w[sel], axis=0, ddof=1)
    cal = Calibration(accel_scale=sol.x[:3], accel_offset_m_s2=sol.x[3:],
                      gyro_offset_rad_s=gyro_offset)
    problems = cal.problems()
    if problems:
        key, what, _ = problems[0]
        raise BadInputError(f"estimated {key} is implausible: {what}",
                            fix="record again: the phone must be fully still in each pose and "
                                "the log in m/s^2 and rad/s")
    for msg in warnings:
        logger.warning(msg)
    report = CalibrationReport(
        static_segments=list(segments), poses_used=len(means), accel_rms_residual_m_s2=rms,
        gyro_samples=n_gyro, warnings=warnings, distinct_orientations=distinct,
        accel_sigma_m_s2=accel_sigma.tolist(), gyro_sigma_rad_s=gyro_sigma.tolist())
    return cal, report


class _Stream(Protocol):
    t_s: NDArray[np.float64]
    xyz: NDArray[np.float64]


def run(log: Any, out_path: str | os.PathLike[str]) -> CalibrationReport:
    """Estimate a calibration from a static-pose log and write it to ``out_path`` (TOML).

    ``log`` is a path (read with ``pipeline.io.read_log``) or an object with
    ``.accelerometer`` and ``.gyroscope`` streams, each None or having ``.t_s`` (s) and ``.xyz``
    (n, 3) in m/s^2 / rad/s.  Nothing is written when estimation fails.
    """
    where: str | None = None
    if isinstance(log, str | os.PathLike):
        where = str(log)
        log = read_log(Path(log))
    acc: _Stream | None = getattr(log, "accelerometer", None)
    gyr: _Stream | None = getattr(log, "gyroscope", None)
    if acc is None or len(acc.t_s) == 0:
        raise BadInputError("the log has no accelerometer samples", path=where,
                            fix="record the calibration with the accelerometer enabled")
    try:
        cal, report = estimate(acc.t_s, acc.xyz, None if gyr is None else gyr.t_s,
                               None if gyr is None else gyr.xyz)
    except BadInputError as e:
        if where is None or e.path:
            raise
        raise BadInputError(e.message, path=where, fix=e.fix) from e
    write_calibration(cal, out_path)
    return report
