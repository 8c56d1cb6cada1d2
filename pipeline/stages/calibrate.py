"""Accelerometer and gyroscope calibration (paper Section 3.3, eq. 4, Table 2; DESIGN errata 6).

Model, per device axis (eq. 4)::

    accel_calibrated = scale * accel_raw + offset   # [X_C, Y_C, Z_C] = [a X_U, b Y_U, g Z_U] + O
    gyro_calibrated  = gyro_raw + offset            # gyro scale assumed 1 (paper, Table 2)

The accelerometer parameters come from a recording of the phone held still in several
orientations: on every static pose k the calibrated specific force must have length g, so
``scale`` and ``offset`` solve ``min sum_k n_k (|scale * mean_k + offset| - g)^2`` (the segment
means weighted by their sample count).  The gyro offset is minus the mean raw rate over the same
static segments.

A calibration file (``calibration.toml``) holds::

    [accelerometer]
    scale = [1.0023, 0.9904, 0.9888]      # alpha, beta, gamma
    offset_m_s2 = [0.1149, 0.0889, 0.5064]
    [gyroscope]
    offset_rad_s = [0.0019, -0.0032, 0.0017]
    [camera]                              # optional
    camera_from_device = [[...], [...], [...]]   # rows = camera axes in device coordinates
    time_offset_s = 0.0                          # camera clock minus log clock

Every key is optional (a missing one keeps its identity value); an empty file is the identity
calibration and logs a warning.  An unknown section or key is an error that names it.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from fusion_core.rotation import G
from pipeline.errors import BadInputError

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: plausible ranges; a value outside them is a unit mix-up or a failed calibration, not a phone
SCALE_RANGE = (0.5, 2.0)
MAX_ACCEL_OFFSET_M_S2 = 5.0
MAX_GYRO_OFFSET_RAD_S = 0.5
#: tolerance on camera_from_device being a rotation (hand-typed matrices carry ~4 decimals)
ROTATION_TOL = 1e-3
#: two static poses whose mean accelerations differ by less than this angle are one orientation
DISTINCT_POSE_ANGLE_DEG = 10.0
#: the accelerometer model has 6 unknowns; fewer orientations leave it under-determined
MIN_POSES = 6

_SCHEMA: dict[str, tuple[str, ...]] = {
    "accelerometer": ("scale", "offset_m_s2"),
    "gyroscope": ("offset_rad_s",),
    "camera": ("camera_from_device", "time_offset_s"),
}


def _vec3(x: ArrayLike, name: str) -> NDArray[np.float64]:
    v = np.array(x, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {v.shape}")
    return v


@dataclass(eq=False)
class Calibration:
    """Per-axis IMU calibration (eq. 4) and, optionally, the camera's mounting and clock offset.

    Arrays are in device coordinates (Android: x right, y up the screen, z out of it).
    ``eq=False``: compare with :meth:`allclose`, numpy arrays have no truth value.
    """

    accel_scale: NDArray[np.float64] = field(default_factory=lambda: np.ones(3))  # alpha,beta,gamma
    accel_offset_m_s2: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))  # O, m/s^2
    gyro_offset_rad_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))  # rad/s
    camera_from_device: NDArray[np.float64] | None = None  # 3x3; rows = camera axes in device frame
    time_offset_s: float | None = None  # camera clock minus log clock, s

    def __post_init__(self) -> None:
        self.accel_scale = _vec3(self.accel_scale, "accel_scale")
        self.accel_offset_m_s2 = _vec3(self.accel_offset_m_s2, "accel_offset_m_s2")
        self.gyro_offset_rad_s = _vec3(self.gyro_offset_rad_s, "gyro_offset_rad_s")
        if self.camera_from_device is not None:
            self.camera_from_device = np.array(self.camera_from_device, dtype=float)
            if self.camera_from_device.shape != (3, 3):
                raise ValueError(f"camera_from_device must be 3x3, got "
                                 f"{self.camera_from_device.shape}")
        if self.time_offset_s is not None:
            self.time_offset_s = float(self.time_offset_s)

    def apply_accel(self, raw: ArrayLike) -> NDArray[np.float64]:
        """Calibrated specific force (..., 3), m/s^2, from raw readings (..., 3), m/s^2.

        X_C = alpha X_U + O_X (eq. 4), per axis.
        """
        return self.accel_scale * np.asarray(raw, dtype=float) + self.accel_offset_m_s2

    def apply_gyro(self, raw: ArrayLike) -> NDArray[np.float64]:
        """Calibrated body rate (..., 3), rad/s, from raw readings (..., 3), rad/s (scale 1)."""
        return np.asarray(raw, dtype=float) + self.gyro_offset_rad_s

    def is_identity(self) -> bool:
        """True when applying this calibration changes nothing: unit scales, zero offsets and no
        camera section (or an identity camera_from_device and a zero time offset)."""
        imu = (np.all(self.accel_scale == 1.0) and not np.any(self.accel_offset_m_s2)
               and not np.any(self.gyro_offset_rad_s))
        cam = self.camera_from_device is None or np.array_equal(self.camera_from_device, np.eye(3))
        clock = self.time_offset_s is None or self.time_offset_s == 0.0
        return bool(imu and cam and clock)

    def allclose(self, other: Calibration, atol: float = 1e-12) -> bool:
        """Field-by-field comparison with absolute tolerance ``atol``."""
        for a, b in ((self.camera_from_device, other.camera_from_device),
                     (self.time_offset_s, other.time_offset_s)):
            if (a is None) != (b is None):
                return False
            if a is not None and b is not None and not np.allclose(a, b, rtol=0.0, atol=atol):
                return False
        return all(np.allclose(a, b, rtol=0.0, atol=atol) for a, b in (
            (self.accel_scale, other.accel_scale),
            (self.accel_offset_m_s2, other.accel_offset_m_s2),
            (self.gyro_offset_rad_s, other.gyro_offset_rad_s)))

    def problems(self) -> list[tuple[str, str, str]]:
        """Range violations as (key, message, fix); empty when the calibration is plausible."""
        with np.errstate(over="ignore", invalid="ignore"):  # huge values are problems, not noise
            return self._problems()

    def _problems(self) -> list[tuple[str, str, str]]:
        out: list[tuple[str, str, str]] = []
        for key, v in (("accelerometer.scale", self.accel_scale),
                       ("accelerometer.offset_m_s2", self.accel_offset_m_s2),
                       ("gyroscope.offset_rad_s", self.gyro_offset_rad_s)):
            if not np.all(np.isfinite(v)):
                out.append((key, f"non-finite value {v.tolist()}",
                            "write three finite numbers, or delete the key for the identity"))
        lo, hi = SCALE_RANGE
        s = self.accel_scale
        if np.all(np.isfinite(s)) and np.any((s < lo) | (s > hi)):
            out.append(("accelerometer.scale",
                        f"scale {s.tolist()} outside {lo} <= scale <= {hi}",
                        "scales are dimensionless factors near 1 (e.g. 1.0023); recalibrate"))
        o = self.accel_offset_m_s2
        if np.all(np.isfinite(o)) and np.any(np.abs(o) > MAX_ACCEL_OFFSET_M_S2):
            out.append(("accelerometer.offset_m_s2",
                        f"offset {o.tolist()} outside |offset| <= {MAX_ACCEL_OFFSET_M_S2} m/s^2",
                        "offsets are in m/s^2 (not g or mg); recalibrate"))
        w = self.gyro_offset_rad_s
        if np.all(np.isfinite(w)) and np.any(np.abs(w) > MAX_GYRO_OFFSET_RAD_S):
            out.append(("gyroscope.offset_rad_s",
                        f"offset {w.tolist()} outside |offset| <= {MAX_GYRO_OFFSET_RAD_S} rad/s",
                        "offsets are in rad/s (not deg/s); recalibrate"))
        if self.camera_from_device is not None:
            R = self.camera_from_device
            if not np.all(np.isfinite(R)):
                out.append(("camera.camera_from_device", "non-finite value",
                            "write a 3x3 rotation matrix of finite numbers"))
            elif (np.max(np.abs(R @ R.T - np.eye(3))) > ROTATION_TOL
                  or abs(np.linalg.det(R) - 1.0) > ROTATION_TOL):
                out.append(("camera.camera_from_device",
                            f"not a rotation (R R^T = I and det R = 1 to {ROTATION_TOL})",
                            "rows must be the camera's x, y, z axes as unit vectors in device "
                            "coordinates, right-handed"))
        if self.time_offset_s is not None and not math.isfinite(self.time_offset_s):
            out.append(("camera.time_offset_s", f"non-finite value {self.time_offset_s}",
                        "write a finite number of seconds, or delete the key"))
        return out


#: the paper's Table 2 (Galaxy S III)
TABLE2 = Calibration(accel_scale=np.array([1.0023, 0.9904, 0.9888]),
                     accel_offset_m_s2=np.array([0.1149, 0.0889, 0.5064]),
                     gyro_offset_rad_s=np.array([0.0019, -0.0032, 0.0017]))


# --------------------------------------------------------------------------------------------
# calibration.toml


def _number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _float(x: int | float) -> float:
    """A TOML number as a float; an integer too large for a float becomes +-inf (then refused as
    non-finite, like ``inf``)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def read_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read a ``calibration.toml`` (layout in the module docstring).

    Raises :class:`BadInputError` naming the file (and the key or line) for an unreadable file,
    bytes that are not UTF-8, a TOML syntax error, an unknown section or key, a wrong length,
    a non-finite or implausible value (0.5 <= scale <= 2, |accel offset| <= 5 m/s^2,
    |gyro offset| <= 0.5 rad/s, camera_from_device a rotation).
    """
    p = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise BadInputError(f"cannot read calibration file: {e.strerror or e}", path=p,
                            fix="check the path, or run `fusemap calibrate LOG` to make one") from e
    try:
        text = data.decode("utf-8-sig")  # a BOM from Windows editors is harmless
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise BadInputError(f"not UTF-8 text (byte {e.start} on line {line})", path=p,
                            fix="save the file as UTF-8 (plain TOML)") from e
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e).splitlines()[0] if str(e) else "invalid TOML"
        raise BadInputError(f"TOML syntax error: {msg}", path=p,
                            fix="fix the line (see https://toml.io), e.g. `scale = [1.0, 1.0, 1.0]`"
                            ) from e
    except RecursionError as e:
        raise BadInputError("arrays or tables nested too deeply", path=p,
                            fix="write plain arrays, e.g. `scale = [1.0, 1.0, 1.0]`") from e
    except ValueError as e:  # tomllib: an integer of more than 4300 digits
        raise BadInputError(f"unreadable TOML value ({str(e).split(';')[0]})", path=p,
                            fix="write numbers of at most 17 significant digits") from e
    if not doc:
        logger.warning("%s is empty: using the identity calibration", p)
        return Calibration()

    def bad(key: str, what: str, fix: str) -> BadInputError:
        return BadInputError(f"{key}: {what}", path=p, fix=fix)

    known_sections = ", ".join(f"[{s}]" for s in _SCHEMA)
    for section, body in doc.items():
        if section not in _SCHEMA:
            raise bad(section, "unknown section" if isinstance(body, dict) else "unknown key",
                      f"use only the sections {known_sections}")
        if not isinstance(body, dict):
            raise bad(section, "must be a [section], not a value",
                      f"write [{section}] on its own line followed by its keys")
        for key in body:
            if key not in _SCHEMA[section]:
                raise bad(f"{section}.{key}", "unknown key",
                          f"[{section}] takes only: {', '.join(_SCHEMA[section])}")

    def vec(section: str, key: str, default: NDArray[np.float64]) -> NDArray[np.float64]:
        v = doc.get(section, {}).get(key)
        if v is None:
            return default
        if not (isinstance(v, list) and len(v) == 3 and all(_number(x) for x in v)):
            raise bad(f"{section}.{key}", f"expected a list of 3 numbers, got {_short(v)}",
                      f"write e.g. `{key} = [0.0, 0.0, 0.0]` (x, y, z device axes)")
        return np.array([_float(x) for x in v])

    cam = doc.get("camera", {})
    R = cam.get("camera_from_device")
    if R is not None:
        if not (isinstance(R, list) and len(R) == 3 and all(
                isinstance(r, list) and len(r) == 3 and all(_number(x) for x in r) for r in R)):
            raise bad("camera.camera_from_device",
                      f"expected 3 rows of 3 numbers, got {_short(R)}",
                      "write `camera_from_device = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]`")
        R = np.array([[_float(x) for x in r] for r in R])
    dt = cam.get("time_offset_s")
    if dt is not None and not _number(dt):
        raise bad("camera.time_offset_s", f"expected a number of seconds, got {_short(dt)}",
                  "write e.g. `time_offset_s = 0.25`")
    cal = Calibration(accel_scale=vec("accelerometer", "scale", np.ones(3)),
                      accel_offset_m_s2=vec("accelerometer", "offset_m_s2", np.zeros(3)),
                      gyro_offset_rad_s=vec("gyroscope", "offset_rad_s", np.zeros(3)),
                      camera_from_device=R, time_offset_s=None if dt is None else _float(dt))
    problems = cal.problems()
    if problems:
        key, what, fix = problems[0]
        raise bad(key, what, fix)
    return cal


def _fmt(v: ArrayLike) -> str:
    # repr of a Python float is the shortest string that reads back to the same double
    return "[" + ", ".join(repr(float(x)) for x in np.asarray(v).ravel()) + "]"


def write_calibration(cal: Calibration, path: str | os.PathLike[str]) -> None:
    """Write ``cal`` as ``calibration.toml`` atomically (temporary file + os.replace).

    Raises ValueError (and writes nothing) when ``cal`` would not read back, e.g. a NaN offset.
    """
    problems = cal.problems()
    if problems:
        key, what, _ = problems[0]
        raise ValueError(f"refusing to write an invalid calibration: {key}: {what}")
    lines = [
        "# fusemap sensor calibration (Hollick et al. 2016, eq. 4), device axes x, y, z:",
        "#   accel_calibrated = scale * accel_raw + offset_m_s2;  gyro_calibrated = gyro_raw + "
        "offset_rad_s",
        "[accelerometer]",
        f"scale = {_fmt(cal.accel_scale)}  # alpha, beta, gamma",
        f"offset_m_s2 = {_fmt(cal.accel_offset_m_s2)}",
        "",
        "[gyroscope]",
        f"offset_rad_s = {_fmt(cal.gyro_offset_rad_s)}",
    ]
    if cal.camera_from_device is not None or cal.time_offset_s is not None:
        lines += ["", "[camera]"]
        if cal.camera_from_device is not None:
            lines.append("# rows = camera x, y, z axes in device coordinates")
            lines.append("camera_from_device = [")
            lines += [f"    {_fmt(row)}," for row in cal.camera_from_device]
            lines.append("]")
        if cal.time_offset_s is not None:
            lines.append(f"time_offset_s = {float(cal.time_offset_s)!r}  # camera clock minus log "
                         "clock")
    text = "\n".join(lines) + "\n"
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp",
                               dir=target.parent if str(target.parent) else ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


# --------------------------------------------------------------------------------------------
# static-pose detection and estimation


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

    ``log`` is a path (read with ``pipeline.io.sensorlog.read_log``) or an object with
    ``.accelerometer`` and ``.gyroscope`` streams, each None or having ``.t_s`` (s) and ``.xyz``
    (n, 3) in m/s^2 / rad/s.  Nothing is written when estimation fails.
    """
    where: str | None = None
    if isinstance(log, str | os.PathLike):
        from pipeline.io.sensorlog import read_log  # lazy: the reader is optional for array users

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
