"""The sensor calibration (paper Section 3.3, eq. 4, Table 2) and its file, ``calibration.toml``.

Model, per device axis (eq. 4)::

    accel_calibrated = scale * accel_raw + offset   # [X_C, Y_C, Z_C] = [a X_U, b Y_U, g Z_U] + O
    gyro_calibrated  = gyro_raw + offset            # gyro scale assumed 1 (paper, Table 2)

:class:`Calibration` holds it (and the camera's mounting and clock offset); every stage that
reads a log applies one.  :mod:`pipeline.stages.calibrate` estimates one from a static-pose
recording.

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
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.errors import BadInputError
from pipeline.project import atomic_write

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: plausible ranges; a value outside them is a unit mix-up or a failed calibration, not a phone
SCALE_RANGE = (0.5, 2.0)
MAX_ACCEL_OFFSET_M_S2 = 5.0
MAX_GYRO_OFFSET_RAD_S = 0.5
#: tolerance on camera_from_device being a rotation (hand-typed matrices carry ~4 decimals)
ROTATION_TOL = 1e-3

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
    """Write ``cal`` as ``calibration.toml`` atomically (:func:`pipeline.project.atomic_write`).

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
    atomic_write(Path(path), text.encode("utf-8"))
