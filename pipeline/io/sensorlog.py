"""Phone sensor logs: one data model, readers that detect the format from content, one writer.

Formats (DESIGN.md, "A project folder"):

- Sensor Logger: a folder or zip of CSVs, or its JSON export (``"sensorlogger"``,
  ``"sensorlogger-json"``);
- phyphox: a folder or zip of CSVs, optional ``meta/time.csv`` (``"phyphox"``);
- Android GnssLogger ``.txt`` (``"gnsslogger"``), GPX 1.1 tracks (``"gpx"``), NMEA 0183 GGA + RMC
  (``"nmea"``);
- GoPro GPMF telemetry in an MP4 (``"gopro-gpmf"``, `pipeline.io.gpmf`).

Every reader reads columns by header name, returns time-sorted streams in UTC seconds in the
Android device frame (x right, y up the screen, z out of the screen) and in SI units (m/s^2, rad/s,
uT), and skips bad rows -- NaN/inf, time going backwards, duplicates, invalid accuracy, lat/lon
(0, 0), out of range, absurd magnitudes, timestamps outside 1980..2100 -- counting each in
`SensorLog.rejected`.  A file it cannot use at all raises `BadInputError` naming the file and the
fix; so does a file of a folder or zip export that is named like one the reader uses (e.g.
Location.csv) but is empty, binary, not UTF-8 or without its header: it is never left out
silently.
"""

from __future__ import annotations

import json
import logging
import math
import re
from bisect import bisect_left
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from functools import partial
from pathlib import Path, PurePosixPath
from xml.etree import ElementTree

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io.files import (
    DEFAULT_ZIP_LIMITS,
    FileSet,
    Table,
    ZipLimits,
    base_name,
    decode_text,
    folder_fileset,
    is_zip,
    norm,
    parse_csv,
    parse_floats,
    s_to_ns,
    single_fileset,
    sniff_text,
    zip_fileset,
)

__all__ = [
    "GnssFixes",
    "SensorLog",
    "Vector3Stream",
    "ZipLimits",
    "read_log",
    "read_logs",
    "write_sensor_logger",
]

logger = logging.getLogger(__name__)

#: standard gravity, m/s^2 (Sensor Logger and phyphox use it for g)
G0_M_S2 = 9.80665
#: timestamps outside [1980-01-01, 2100-01-01) UTC are rejected
MIN_UNIX_S = 315_532_800.0
MAX_UNIX_S = 4_102_444_800.0
_TIME_RANGE_REASON = "timestamp before 1980 or after 2100"
#: rows whose norm exceeds these are rejected (|a| <= 1000 g as in the fusion model; phone gyros
#: saturate near 35 rad/s; the earth's field is 25-65 uT, a magnet next to the phone ~ 1 mT)
MAX_NORM = {"accelerometer": 1000.0 * G0_M_S2, "gravity": 1000.0 * G0_M_S2,
            "gyroscope": 100.0, "magnetometer": 10_000.0}
#: fixes whose height is outside this range (m, ellipsoidal) are rejected: the Dead Sea shore is
#: ~ -400 m, stratospheric balloons fly below 50 km
HEIGHT_RANGE_M = (-1000.0, 100_000.0)
UNITS = {"accelerometer": "m/s^2", "gravity": "m/s^2", "gyroscope": "rad/s",
         "magnetometer": "uT"}
#: an accelerometer that includes gravity has a mean norm within this factor of g
GRAVITY_NORM_RANGE = (0.7, 1.3)
#: a gyroscope whose 90th-percentile rate exceeds this (rad/s) is taken to be in deg/s
GYRO_DEG_S_SUSPECT_RAD_S = 10.0
#: horizontal accuracy assumed per unit of HDOP (m) for NMEA and GPX, a common UERE-like default
HDOP_TO_ACCURACY_M = 5.0
KNOT_M_S = 1852.0 / 3600.0


# ----------------------------------------------------------------------------- data model
@dataclass
class Vector3Stream:
    """One 3-axis sensor in the device frame (Android: x right, y up the screen, z out of it).

    accelerometer: specific force WITH gravity, m/s^2 (+9.81 on the up axis at rest);
    gravity: m/s^2; gyroscope: rad/s; magnetometer: uT.
    """

    name: str  # "accelerometer" | "gyroscope" | "magnetometer" | "gravity"
    t_s: NDArray[np.float64]  # (n,) UTC unix seconds, strictly increasing
    xyz: NDArray[np.float64]  # (n, 3)
    unit: str  # "m/s^2" | "rad/s" | "uT"
    source: str  # the file it came from

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass
class GnssFixes:
    """Position fixes, WGS84.  NaN marks a value the log did not give."""

    t_s: NDArray[np.float64]  # (n,) UTC unix seconds, strictly increasing
    lat_deg: NDArray[np.float64]
    lon_deg: NDArray[np.float64]
    h_m: NDArray[np.float64]  # ellipsoidal height; NaN if unknown
    horizontal_accuracy_m: NDArray[np.float64]  # NaN if unknown
    vertical_accuracy_m: NDArray[np.float64]  # NaN if unknown
    speed_m_s: NDArray[np.float64]  # NaN if unknown
    bearing_deg: NDArray[np.float64]  # clockwise from north, NaN if unknown
    source: str

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass
class SensorLog:
    """Everything fusemap takes from one sensor log."""

    format: str  # "sensorlogger" | "sensorlogger-json" | "phyphox" | "gnsslogger" | "gpx" | "nmea"
    #              | "gopro-gpmf"
    accelerometer: Vector3Stream | None = None
    gyroscope: Vector3Stream | None = None
    magnetometer: Vector3Stream | None = None
    gravity: Vector3Stream | None = None
    gnss: GnssFixes | None = None
    # Sensor Logger's Orientation.csv, quaternions as the app logs them; GnssLogger's
    # OrientationDeg (Android's integer-degree angles) is not converted and stays None
    orientation_t_s: NDArray[np.float64] | None = None
    orientation_wxyz: NDArray[np.float64] | None = None  # (n, 4) unit quaternions w, x, y, z
    metadata: dict[str, str] = field(default_factory=dict)  # device, platform, timezone, ...
    rejected: dict[str, int] = field(default_factory=dict)  # "<file>: <reason>" -> rows skipped
    time_is_utc: bool = True  # False when the format gave only relative time
    source: str = ""

    def streams(self) -> list[Vector3Stream]:
        """The vector streams present."""
        return [s for s in (self.accelerometer, self.gyroscope, self.magnetometer, self.gravity)
                if s is not None]


# ----------------------------------------------------------------------------- row screening
class _Rejects:
    """Counts of skipped rows, keyed "<file>: <reason>"."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def add(self, label: str, reason: str, n: int) -> None:
        if n > 0:
            key = f"{label}: {reason}"
            self.counts[key] = self.counts.get(key, 0) + int(n)

    def about(self, label: str) -> str:
        parts = [f"{k[len(label) + 2:]} x{v}" for k, v in self.counts.items()
                 if k.startswith(label + ": ")]
        return ", ".join(parts) if parts else "no rows"


def _screen(rej: _Rejects, label: str, t: NDArray[np.float64], values: NDArray[np.float64],
            checks: Iterable[tuple[NDArray[np.bool_], str]] = (), utc: bool = True
            ) -> NDArray[np.intp]:
    """Indices of the rows to keep, in time order; every other row is counted in `rej`.

    Each row is counted once, under the first reason that applies: the `checks` (bad-row masks)
    in order, then NaN/inf in `t` or `values`, then timestamps outside 1980..2100 (if `utc`), then
    an exact duplicate of the previous row, then a time not after every earlier kept row.
    """
    n = t.size
    keep = np.ones(n, dtype=bool)

    def drop(bad: NDArray[np.bool_], reason: str) -> None:
        b = bad & keep
        rej.add(label, reason, int(b.sum()))
        keep[b] = False

    for bad, reason in checks:
        drop(bad, reason)
    vals = values if values.ndim == 2 else values.reshape(n, 1)
    drop(~np.isfinite(t) | ~np.isfinite(vals).all(axis=1), "NaN or inf value")
    if utc:
        with np.errstate(invalid="ignore"):
            drop((t < MIN_UNIX_S) | (t >= MAX_UNIX_S), _TIME_RANGE_REASON)
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return idx
    tk, vk = t[idx], vals[idx]
    dup = np.zeros(idx.size, dtype=bool)
    dup[1:] = (tk[1:] == tk[:-1]) & (vk[1:] == vk[:-1]).all(axis=1)
    rej.add(label, "duplicate row", int(dup.sum()))
    idx, tk = idx[~dup], tk[~dup]
    # a row is kept if it is later than every earlier kept row; the running maximum over all
    # earlier rows equals that over the kept ones (a skipped row never raises the maximum)
    prev = np.concatenate([[-np.inf], np.maximum.accumulate(tk)[:-1]])
    rej.add(label, "time goes backwards", int((tk < prev).sum()))
    rej.add(label, "repeated timestamp", int((tk == prev).sum()))
    return idx[tk > prev]


def _no_rows(label: str, what: str, n_read: int, rej: _Rejects) -> BadInputError:
    if n_read == 0:
        return BadInputError(f"no {what} rows (the file has only a header)", path=label,
                             fix="record again with this sensor enabled, or delete the file")
    fix = "check the file; every row was skipped"
    if rej.counts.get(f"{label}: {_TIME_RANGE_REASON}", 0) == n_read:
        fix = ("times must be UTC (Sensor Logger: UNIX nanoseconds); check the phone's clock and"
               " the time column's unit")
    return BadInputError(f"no valid {what} rows: all {n_read} rejected ({rej.about(label)})",
                         path=label, fix=fix)


def _check_units(name: str, xyz: NDArray[np.float64], label: str) -> None:
    """Refuse streams whose magnitudes betray other units (deg/s gyro, nT or gauss field)."""
    if xyz.shape[0] == 0:
        return
    with np.errstate(over="ignore", invalid="ignore"):  # absurd rows are screened afterwards
        norms = np.linalg.norm(xyz, axis=1)
        p90 = float(np.percentile(norms, 90))
        med = float(np.median(norms))
    if name == "gyroscope":
        if p90 > GYRO_DEG_S_SUSPECT_RAD_S:
            raise BadInputError(
                f"gyroscope rates are implausible for rad/s (90th percentile {p90:.1f}): they"
                " look like deg/s", path=label,
                fix="export the gyroscope in rad/s, or multiply the values by pi/180")
    elif name == "magnetometer":
        if med > 2000.0:
            raise BadInputError(f"magnetic field median {med:.0f} is implausible for uT: it"
                                " looks like nT", path=label, fix="export the field in uT")
        if med < 1.0:
            raise BadInputError(f"magnetic field median {med:.3g} is implausible for uT: it"
                                " looks like gauss or tesla", path=label,
                                fix="export the field in uT")


def _check_gravity(s: Vector3Stream, fix: str) -> None:
    """An accelerometer that should include gravity must read |a| ~ 9.81 m/s^2 on average."""
    m = float(np.mean(np.linalg.norm(s.xyz, axis=1)))
    lo, hi = GRAVITY_NORM_RANGE
    if lo <= m <= hi:
        raise BadInputError(
            f"mean |{s.name}| = {m:.3f}: the values look like units of g, not m/s^2",
            path=s.source, fix="export in m/s^2 (Sensor Logger: Settings > Standardise Units &"
            " Frames)")
    if not lo * G0_M_S2 <= m <= hi * G0_M_S2:
        raise BadInputError(f"mean |{s.name}| = {m:.2f} m/s^2 is not near 9.81: gravity seems"
                            " to be missing", path=s.source, fix=fix)


def _vector(label: str, name: str, t: NDArray[np.float64], xyz: NDArray[np.float64],
            rej: _Rejects, utc: bool = True) -> Vector3Stream:
    """A checked stream: units plausible, bad rows skipped and counted, at least one row left."""
    finite = np.isfinite(t) & np.isfinite(xyz).all(axis=1)
    _check_units(name, xyz[finite], label)
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.linalg.norm(xyz, axis=1)  # inf where finite values overflow: too big too
        too_big = np.isfinite(xyz).all(axis=1) & ~(norms <= MAX_NORM[name])
    limit = {"gyroscope": "100 rad/s", "magnetometer": "10000 uT"}.get(name, "1000 g")
    keep = _screen(rej, label, t, xyz, [(too_big, f"norm > {limit}")], utc)
    if keep.size == 0:
        raise _no_rows(label, name, t.size, rej)
    return Vector3Stream(name, t[keep], xyz[keep], UNITS[name], label)


def _fixes(label: str, t: NDArray[np.float64], lat: NDArray[np.float64],
           lon: NDArray[np.float64], h: NDArray[np.float64], hacc: NDArray[np.float64],
           vacc: NDArray[np.float64], speed: NDArray[np.float64], bearing: NDArray[np.float64],
           rej: _Rejects, utc: bool = True,
           checks: Iterable[tuple[NDArray[np.bool_], str]] = ()) -> GnssFixes:
    """Checked fixes: bad rows skipped and counted; unknown optional values set to NaN.

    A horizontal accuracy <= 0 marks an invalid fix (Sensor Logger writes -1), so does a height
    outside `HEIGHT_RANGE_M` (NaN, unknown, is kept); a negative vertical accuracy, speed or
    bearing (apps write -1) means "unknown" and becomes NaN.
    """
    with np.errstate(invalid="ignore"):
        more = [*checks,
                (np.isfinite(lat) & ((lat < -90) | (lat > 90)), "latitude out of range -90..90"),
                (np.isfinite(lon) & ((lon < -180) | (lon > 180)),
                 "longitude out of range -180..180"),
                ((lat == 0) & (lon == 0), "lat/lon (0, 0): no fix"),
                (hacc <= 0, "horizontal accuracy <= 0 (invalid fix)"),
                ((h < HEIGHT_RANGE_M[0]) | (h > HEIGHT_RANGE_M[1]),
                 f"height out of range {HEIGHT_RANGE_M[0]:.0f}..{HEIGHT_RANGE_M[1]:.0f} m")]
        keep = _screen(rej, label, t, np.column_stack([lat, lon]), more, utc)
        if keep.size == 0:
            raise _no_rows(label, "location", t.size, rej)
        vacc = np.where(vacc > 0, vacc, np.nan)
        speed = np.where(speed >= 0, speed, np.nan)
        bearing = np.where(bearing >= 0, np.mod(bearing, 360.0), np.nan)
        h = np.where(np.isfinite(h), h, np.nan)
        hacc = np.where(np.isfinite(hacc), hacc, np.nan)
    return GnssFixes(t[keep], lat[keep], lon[keep], h[keep], hacc[keep], vacc[keep],
                     speed[keep], bearing[keep], label)


def _field_count_rejects(tables: Iterable[Table], rej: _Rejects) -> None:
    for tb in tables:
        rej.add(tb.label, "wrong number of fields (truncated row?)", tb.bad_field_count)


def _finish(log: SensorLog, rej: _Rejects) -> SensorLog:
    log.rejected = dict(rej.counts)
    for key, n in log.rejected.items():
        level = logging.INFO if key.endswith("preferred)") else logging.WARNING
        logger.log(level, "skipped %d row(s) of %s", n, key)
    logger.info("read %s log %s: %s", log.format, log.source, ", ".join(
        [f"{s.name} {len(s)}" for s in log.streams()]
        + ([f"gnss {len(log.gnss)}"] if log.gnss is not None else [])) or "no streams")
    return log


# ----------------------------------------------------------------------------- Sensor Logger
_SL_APP = "Sensor Logger"
#: file stems (lower case) of Sensor Logger's 3-axis files and the stream each belongs to
_SL_VECTORS = {"totalacceleration": "accelerometer", "accelerometer": "accelerometer",
               "accelerometeruncalibrated": "accelerometer", "gravity": "gravity",
               "gyroscope": "gyroscope", "gyroscopeuncalibrated": "gyroscope",
               "magnetometer": "magnetometer", "magnetometeruncalibrated": "magnetometer"}
#: every file stem (lower case) of a Sensor Logger export that the reader uses
_SL_STEMS = frozenset(_SL_VECTORS) | {"location", "orientation", "metadata"}
_SL_NO_GRAVITY_FIX = ("enable TotalAcceleration (or Gravity) in Sensor Logger and record again;"
                      " Accelerometer.csv alone has gravity removed")
_SL_METADATA_HEADER = ["version", "device name", "recording epoch time", "recording time",
                       "recording timezone", "platform", "appVersion", "device id", "sensors",
                       "sampleRateMs"]
_SL_LOCATION_HEADER = ["time", "seconds_elapsed", "bearingAccuracy", "speedAccuracy",
                       "verticalAccuracy", "horizontalAccuracy", "speed", "bearing", "altitude",
                       "longitude", "latitude"]


def _sl_kind(tb: Table, stem: str) -> str | None:
    """What a Sensor Logger table holds: by its columns first, by its file name for 3-axis
    files (they all share the header time,seconds_elapsed,z,y,x)."""
    if tb.find("latitude") is not None or stem == "location":
        return "location"
    if tb.find("qw") is not None or stem == "orientation":
        return "orientation"
    if tb.find("device name") is not None or stem == "metadata" or (
            tb.find("version") is not None and tb.find("time") is None):
        return "metadata"
    if stem in _SL_VECTORS and tb.find("x") is not None:
        return stem
    return None


def _sl_metadata(tb: Table) -> dict[str, str]:
    if not tb.rows:
        return {}
    raw = {c.strip(): v.strip() for c, v in zip(tb.columns, tb.rows[0], strict=True)}
    out = dict(raw)
    low = {k.lower(): v for k, v in raw.items()}
    for ours, theirs in (("device", "device name"), ("platform", "platform"),
                         ("timezone", "recording timezone"), ("app_version", "appversion")):
        if theirs in low:
            out[ours] = low[theirs].lower() if ours == "platform" else low[theirs]
    return out


def _sensorlogger(tables: dict[str, Table], fmt: str, source: str) -> SensorLog:
    """A SensorLog from Sensor Logger tables keyed by kind ('location', 'gravity', ...)."""
    rej = _Rejects()
    _field_count_rejects(tables.values(), rej)
    meta = _sl_metadata(tables["metadata"]) if "metadata" in tables else {}
    platform = meta.get("platform", "")
    standardised = any(("standardis" in k.lower() or "standardiz" in k.lower())
                       and v.strip().lower() in ("1", "true", "yes", "on")
                       for k, v in meta.items())
    # iOS without "Standardise Units & Frames" flips the sign of accelerations and gravity and
    # gives uncalibrated acceleration in g (awesome-sensor-logger CROSSPLATFORM.md)
    ios_native = platform == "ios" and not standardised
    if ios_native:
        logger.info("%s: iOS log, acceleration and gravity converted to the Android frame", source)

    cache: dict[str, Vector3Stream] = {}

    def vec(kind: str) -> Vector3Stream | None:
        if kind in cache:
            return cache[kind]
        tb = tables.get(kind)
        if tb is None:
            return None
        t = tb.times_ns(tb.require("time"))
        xyz = np.column_stack([tb.floats(tb.require(a)) for a in ("x", "y", "z")])
        name = _SL_VECTORS[kind]
        if ios_native and name in ("accelerometer", "gravity"):
            xyz = -xyz
            if kind == "accelerometeruncalibrated":
                xyz = xyz * G0_M_S2
        cache[kind] = _vector(tb.label, name, t, xyz, rej)
        return cache[kind]

    gravity = vec("gravity")
    accel: Vector3Stream | None = None
    if "totalacceleration" in tables:
        accel = vec("totalacceleration")
    elif "accelerometer" in tables and gravity is not None:
        user = vec("accelerometer")
        accel = None if user is None else _add_gravity(user, gravity, rej)
    else:
        for kind in ("accelerometer", "accelerometeruncalibrated"):
            s = vec(kind)
            if s is None:
                continue
            m = float(np.mean(np.linalg.norm(s.xyz, axis=1)))
            if GRAVITY_NORM_RANGE[0] * G0_M_S2 <= m <= GRAVITY_NORM_RANGE[1] * G0_M_S2:
                accel = s
                break
            if kind == "accelerometer" and "accelerometeruncalibrated" in tables:
                continue
            raise BadInputError(f"no gravity in the accelerometer (mean |a| = {m:.2f} m/s^2)"
                                " and no TotalAcceleration.csv or Gravity.csv", path=s.source,
                                fix=_SL_NO_GRAVITY_FIX)
    if accel is not None:
        _check_gravity(accel, _SL_NO_GRAVITY_FIX)
    if gravity is not None:
        _check_gravity(gravity, "export Gravity.csv again from Sensor Logger")
    gyro = vec("gyroscope") if "gyroscope" in tables else vec("gyroscopeuncalibrated")
    mag = vec("magnetometer") if "magnetometer" in tables else vec("magnetometeruncalibrated")

    gnss = _sl_location(tables["location"], rej) if "location" in tables else None
    q_t, q = _sl_orientation(tables["orientation"], rej) if "orientation" in tables else (None,
                                                                                         None)
    log = SensorLog(fmt, accel, gyro, mag, gravity, gnss, q_t, q, meta, source=source)
    return _finish(log, rej)


def _add_gravity(user: Vector3Stream, gravity: Vector3Stream, rej: _Rejects) -> Vector3Stream:
    """Specific force = user acceleration + gravity (interpolated at the accelerometer's times)."""
    inside = (user.t_s >= gravity.t_s[0]) & (user.t_s <= gravity.t_s[-1])
    rej.add(user.source, f"outside the time span of {PurePosixPath(gravity.source).name}",
            int((~inside).sum()))
    if not inside.any():
        raise BadInputError("no accelerometer row lies within the time span of the gravity file",
                            path=user.source, fix=_SL_NO_GRAVITY_FIX)
    t = user.t_s[inside]
    g = np.column_stack([np.interp(t, gravity.t_s, gravity.xyz[:, k]) for k in range(3)])
    return Vector3Stream("accelerometer", t, user.xyz[inside] + g, "m/s^2",
                         f"{user.source} + {gravity.source}")


def _sl_location(tb: Table, rej: _Rejects) -> GnssFixes:
    t = tb.times_ns(tb.require("time"))
    speed = tb.floats(tb.find("speed"))
    bearing = tb.floats(tb.find("bearing"))
    with np.errstate(invalid="ignore"):
        speed = np.where(tb.floats(tb.find("speedAccuracy")) < 0, np.nan, speed)
        bearing = np.where(tb.floats(tb.find("bearingAccuracy")) < 0, np.nan, bearing)
    return _fixes(tb.label, t, tb.floats(tb.require("latitude")),
                  tb.floats(tb.require("longitude")), tb.floats(tb.find("altitude")),
                  tb.floats(tb.find("horizontalAccuracy")), tb.floats(tb.find("verticalAccuracy")),
                  speed, bearing, rej)


def _sl_orientation(tb: Table, rej: _Rejects) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    t = tb.times_ns(tb.require("time"))
    q = np.column_stack([tb.floats(tb.require(c)) for c in ("qw", "qx", "qy", "qz")])
    with np.errstate(over="ignore", invalid="ignore"):
        not_unit = np.abs(np.linalg.norm(q, axis=1) - 1.0) > 0.01
    keep = _screen(rej, tb.label, t, q, [(not_unit, "not a unit quaternion")])
    if keep.size == 0:
        raise _no_rows(tb.label, "orientation", t.size, rej)
    return t[keep], q[keep]


def _sl_json(text: str, label: str) -> SensorLog:
    """Sensor Logger's JSON export: a list of records, each with a "sensor" field."""
    try:
        records = json.loads(text)
    except json.JSONDecodeError as e:
        raise BadInputError(f"malformed JSON ({e.msg}, column {e.colno})", path=label,
                            row=e.lineno, fix="export the recording again from Sensor Logger"
                            ) from e
    except RecursionError as e:
        raise BadInputError("JSON nested too deeply", path=label,
                            fix="export the recording again from Sensor Logger") from e
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise BadInputError(f"unreadable JSON ({e})", path=label,
                            fix="export the recording again from Sensor Logger") from e
    if not isinstance(records, list):
        raise BadInputError("the JSON is not a list of records", path=label,
                            fix="use Sensor Logger's JSON export (an array of objects)")
    rej = _Rejects()
    groups: dict[str, list[dict]] = {}
    for r in records:
        if isinstance(r, dict) and isinstance(r.get("sensor"), str):
            groups.setdefault(r["sensor"], []).append(r)
        else:
            rej.add(label, "record without a 'sensor' field", 1)
    tables: dict[str, Table] = {}
    for sensor, recs in groups.items():
        cols: dict[str, None] = {}
        for r in recs:
            cols.update(dict.fromkeys(k for k in r if k != "sensor"))
        names = list(cols)
        rows = [[_json_str(r.get(c)) for c in names] for r in recs]
        tb = Table(f"{label} [{sensor}]", names, rows, list(range(1, len(rows) + 1)),
                   app=_SL_APP)
        kind = _sl_kind(tb, sensor.lower())
        if kind is not None:
            tables[kind] = tb
        else:
            logger.debug("%s: ignoring sensor %r", label, sensor)
    if not any(k != "metadata" for k in tables):
        raise BadInputError("no Sensor Logger sensor records (Accelerometer, Location, ...)",
                            path=label, fix="export the recording again from Sensor Logger")
    log = _sensorlogger(tables, "sensorlogger-json", label)
    for k, v in rej.counts.items():
        log.rejected[k] = log.rejected.get(k, 0) + v
    return log


def _json_str(v: object) -> str:
    if v is None or isinstance(v, bool | dict | list):
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


# ----------------------------------------------------------------------------- phyphox
_PX_APP = "phyphox"
_PX_AXIS = re.compile(r"^(?P<label>.*?)\s*\b(?P<axis>[xyz])\s*\((?P<unit>[^)]*)\)$", re.I)
#: phyphox units -> (stream, factor to SI)
_PX_UNITS = {"m/s^2": ("accelerometer", 1.0), "m/s²": ("accelerometer", 1.0),
             "g": ("accelerometer", G0_M_S2), "rad/s": ("gyroscope", 1.0),
             "°/s": ("gyroscope", math.pi / 180.0), "deg/s": ("gyroscope", math.pi / 180.0),
             "µt": ("magnetometer", 1.0), "μt": ("magnetometer", 1.0),
             "ut": ("magnetometer", 1.0), "mt": ("magnetometer", 1000.0)}


#: file stems (lower case) of phyphox exports that the reader uses
_PX_STEMS = frozenset({"accelerometer", "linear accelerometer", "gyroscope", "magnetometer",
                       "location"})


def _px_time_map(tb: Table) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """meta/time.csv: (experiment time, system time) of each START event."""
    ev = tb.strings(tb.require("event"))
    exp_t = tb.floats(tb.require("experiment time"))
    sys_t = tb.floats(tb.require("system time"))
    starts = np.array([e.strip().upper() == "START" for e in ev], dtype=bool)
    ok = starts & np.isfinite(exp_t) & np.isfinite(sys_t)
    if not ok.any():
        raise BadInputError("no START event with experiment and system time", path=tb.label,
                            fix="export the experiment again from phyphox, or delete meta/"
                            " to use relative time")
    order = np.argsort(exp_t[ok], kind="stable")
    return exp_t[ok][order], sys_t[ok][order]


def _phyphox(fs: FileSet, names: list[str]) -> SensorLog:
    rej = _Rejects()
    meta: dict[str, str] = {}
    by_lower = {n.lower(): n for n in fs.names()}
    time_map = None
    if "meta/time.csv" in by_lower:
        n = by_lower["meta/time.csv"]
        time_map = _px_time_map(parse_csv(decode_text(fs.read(n), fs.label_of(n)),
                                          fs.label_of(n), _PX_APP))
    else:
        logger.warning("%s: phyphox export without meta/time.csv: times are experiment seconds,"
                       " not UTC", fs.label)
    if "meta/device.csv" in by_lower:
        n = by_lower["meta/device.csv"]
        dev = parse_csv(decode_text(fs.read(n), fs.label_of(n)), fs.label_of(n), _PX_APP)
        p, v = dev.find("property"), dev.find("value")
        if p is not None and v is not None:
            props = {r[p].strip(): r[v].strip() for r in dev.rows}
            meta.update({f"phyphox {k}": val for k, val in props.items()})
            device = " ".join(props[k] for k in ("deviceBrand", "deviceModel") if props.get(k))
            if device:
                meta["device"] = device
    utc = time_map is not None

    def to_utc(t: NDArray[np.float64]) -> NDArray[np.float64]:
        if time_map is None:
            return t
        exp0, sys0 = time_map
        k = np.clip(np.searchsorted(exp0, t, side="right") - 1, 0, exp0.size - 1)
        return sys0[k] + (t - exp0[k])

    found: dict[str, list[tuple[bool, Vector3Stream]]] = {}
    gnss: GnssFixes | None = None
    tables: list[Table] = []
    for n in names:
        label = fs.label_of(n)
        tb = parse_csv(decode_text(fs.read(n), label), label, _PX_APP)
        tables.append(tb)
        it = tb.find("time")
        if it is None and _claimed(n, "phyphox"):
            tb.require("Time (s)")  # named like a sensor file: a missing header is an error
        if it is None:
            logger.debug("%s: no 'Time (s)' column, ignored", label)
            continue
        t = to_utc(tb.floats(it))
        if tb.find("latitude") is not None:
            if gnss is not None:
                logger.warning("%s: a second location file, ignored", label)
                continue
            gnss = _fixes(label, t, tb.floats(tb.require("latitude")),
                          tb.floats(tb.require("longitude")),
                          tb.floats(tb.find("height", "altitude")),
                          tb.floats(tb.find("horizontal accuracy")),
                          tb.floats(tb.find("vertical accuracy")),
                          tb.floats(tb.find("velocity", "speed")),
                          tb.floats(tb.find("direction", "bearing")), rej, utc)
            continue
        groups: dict[tuple[str, str], dict[str, int]] = {}
        for i, c in enumerate(tb.columns):
            m = _PX_AXIS.match(c.strip())
            if m and m.group("unit").strip().lower() in _PX_UNITS:
                key = (m.group("label").strip().lower(), m.group("unit").strip().lower())
                groups.setdefault(key, {})[m.group("axis").lower()] = i
        if _claimed(n, "phyphox") and not any(set(a) == {"x", "y", "z"} for a in groups.values()):
            raise BadInputError(
                "no Latitude column and no X, Y, Z columns with a unit phyphox writes (the"
                f" header has: {', '.join(tb.columns)})", path=label, row=1,
                fix="export the experiment again from phyphox; columns are read by header name")
        for (lab, unit), axes in groups.items():
            if set(axes) != {"x", "y", "z"}:
                continue
            name, factor = _PX_UNITS[unit]
            if factor != 1.0:
                logger.warning("%s: %s converted from %s to %s", label, name, unit, UNITS[name])
                meta[f"units converted {PurePosixPath(n).name}"] = f"{unit} -> {UNITS[name]}"
            xyz = np.column_stack([tb.floats(axes[a]) for a in "xyz"]) * factor
            linear = "linear" in lab or "linear" in n.lower() or "without g" in n.lower()
            found.setdefault(name, []).append((linear, _vector(label, name, t, xyz, rej, utc)))
    _field_count_rejects(tables, rej)

    def pick(name: str) -> Vector3Stream | None:
        cands = found.get(name, [])
        with_g = [s for linear, s in cands if not linear] if name == "accelerometer" else \
            [s for _, s in cands]
        return max(with_g, key=len) if with_g else None

    accel = pick("accelerometer")
    fix = "record phyphox's 'Acceleration (with g)' sensor; 'Linear Acceleration' lacks gravity"
    if accel is None and found.get("accelerometer"):
        raise BadInputError("only linear acceleration (gravity removed) in the export",
                            path=found["accelerometer"][0][1].source, fix=fix)
    if accel is not None:
        _check_gravity(accel, fix)
    gyro, mag = pick("gyroscope"), pick("magnetometer")
    if accel is None and gyro is None and mag is None and gnss is None:
        raise BadInputError("no phyphox sensor data (Time (s) + X/Y/Z or Latitude columns)",
                            path=fs.label, fix="export the experiment again from phyphox")
    log = SensorLog("phyphox", accel, gyro, mag, None, gnss, metadata=meta, time_is_utc=utc,
                    source=fs.label)
    return _finish(log, rej)


# ----------------------------------------------------------------------------- GnssLogger
_GL_APP = "GnssLogger"
_GL_DECL = re.compile(r"^#\s*([A-Za-z][A-Za-z0-9]*)\s*,(.*)$")
#: row type -> (stream, column pattern of the values, of the bias to subtract)
_GL_SENSORS = {"Accel": ("accelerometer", "Accel{}Mps2", None),
               "UncalAccel": ("accelerometer", "UncalAccel{}Mps2", "Bias{}Mps2"),
               "Gyro": ("gyroscope", "Gyro{}RadPerSec", None),
               "UncalGyro": ("gyroscope", "UncalGyro{}RadPerSec", "Drift{}RadPerSec"),
               "Mag": ("magnetometer", "Mag{}MicroT", None),
               "UncalMag": ("magnetometer", "UncalMag{}MicroT", "Bias{}MicroT")}
_GL_FIX_ORDER = ("GPS", "FLP")  # preferred providers; any other (NLP) only if neither is there


def _is_gnsslogger(text: str) -> bool:
    for ln in text[:65536].splitlines()[:200]:
        m = _GL_DECL.match(ln.strip())
        if m and m.group(1) in ("Fix", "Raw", "UncalAccel", "Status", "Accel", "OrientationDeg"):
            return True
    return False


def _gnsslogger(text: str, label: str) -> SensorLog:
    """Google GnssLogger: '# Type,col,...' lines declare the columns of each row type."""
    decl: dict[str, list[str]] = {}
    data: dict[str, tuple[list[list[str]], list[int]]] = {}
    meta = {"platform": "android"}
    for lineno, ln in enumerate(text.splitlines(), start=1):
        s = ln.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = _GL_DECL.match(s)
            if m:
                decl[m.group(1)] = [c.strip() for c in m.group(2).split(",")]
            elif "Version:" in s:
                for k, v in re.findall(r"(Version|Platform|Manufacturer|Model):\s*(.*?)(?=\s+"
                                       r"(?:Version|Platform|Manufacturer|Model):|$)", s[1:]):
                    meta[f"gnsslogger {k.lower()}"] = v.strip()
            continue
        kind, _, rest = s.partition(",")
        if kind == "Fix" or kind in _GL_SENSORS:
            rows, nums = data.setdefault(kind, ([], []))
            rows.append(rest.split(","))
            nums.append(lineno)
    if "gnsslogger manufacturer" in meta or "gnsslogger model" in meta:
        meta["device"] = " ".join(meta[k] for k in ("gnsslogger manufacturer", "gnsslogger model")
                                  if k in meta)
    rej = _Rejects()

    def table(kind: str) -> Table | None:
        if kind not in data:
            return None
        rows, nums = data[kind]
        if kind not in decl:
            rej.add(label, f"{kind} rows without a '# {kind},...' header line", len(rows))
            return None
        cols = decl[kind]
        fitted = [(r + [""] * len(cols))[:len(cols)] for r in rows]  # versions add columns
        return Table(f"{label} [{kind}]", cols, fitted, nums, app=_GL_APP)

    streams: dict[str, Vector3Stream] = {}
    for kind, (name, pattern, bias) in _GL_SENSORS.items():
        if name in streams or kind not in data:  # calibrated rows come first in the dict
            continue
        tb = table(kind)
        if tb is None:
            continue
        t = tb.floats(tb.require("utcTimeMillis")) / 1000.0
        xyz = np.column_stack([tb.floats(tb.require(pattern.format(a))) for a in "XYZ"])
        if bias is not None and all(tb.find(bias.format(a)) is not None for a in "XYZ"):
            b = np.column_stack([tb.floats(tb.find(bias.format(a))) for a in "XYZ"])
            xyz = xyz - np.where(np.isfinite(b), b, 0.0)
            meta[f"gnsslogger {kind}"] = f"{bias.format('XYZ')} subtracted"
        elif bias is not None:
            meta[f"gnsslogger {kind}"] = "raw: no bias columns"
        streams[name] = _vector(tb.label, name, t, xyz, rej)
    if "accelerometer" in streams:
        _check_gravity(streams["accelerometer"], "check the GnssLogger accelerometer rows")

    gnss = None
    tb = table("Fix")
    if tb is not None:
        gnss = _gl_fixes(tb, rej, meta)
    if not streams and gnss is None:
        raise BadInputError("no Fix or sensor rows (UncalAccel, UncalGyro, UncalMag)", path=label,
                            fix="enable Location/Sensors logging in GnssLogger; only Raw"
                            " measurements are not used")
    log = SensorLog("gnsslogger", streams.get("accelerometer"), streams.get("gyroscope"),
                    streams.get("magnetometer"), None, gnss, metadata=meta, source=label)
    return _finish(log, rej)


def _gl_fixes(tb: Table, rej: _Rejects, meta: dict[str, str]) -> GnssFixes:
    provider = [p.strip().upper() for p in tb.strings(tb.require("Provider"))]
    counts: dict[str, int] = {}
    for p in provider:
        counts[p] = counts.get(p, 0) + 1
    meta["gnsslogger fix providers"] = ", ".join(f"{p} {n}" for p, n in sorted(counts.items()))
    chosen = next((p for p in _GL_FIX_ORDER if p in counts), max(counts, key=counts.__getitem__))
    for p, n in counts.items():
        if p != chosen:
            rej.add(tb.label, f"provider {p} not used ({chosen} preferred)", n)
    sel = np.array([p == chosen for p in provider], dtype=bool)
    t = tb.floats(tb.require("UnixTimeMillis", "utcTimeMillis", "(UTC)TimeInMs")) / 1000.0
    cols = [tb.floats(tb.require("LatitudeDegrees", "Latitude")),
            tb.floats(tb.require("LongitudeDegrees", "Longitude")),
            tb.floats(tb.find("AltitudeMeters", "Altitude")),  # Android: WGS84 ellipsoid
            tb.floats(tb.find("AccuracyMeters", "Accuracy")),
            tb.floats(tb.find("VerticalAccuracyMeters")),
            tb.floats(tb.find("SpeedMps", "Speed")),
            tb.floats(tb.find("BearingDegrees", "Bearing"))]
    meta["gnsslogger fix provider used"] = chosen
    lat, lon, h, hacc, vacc, speed, bearing = (c[sel] for c in cols)
    return _fixes(tb.label, t[sel], lat, lon, h, hacc, vacc, speed, bearing, rej)


# ----------------------------------------------------------------------------- GPX
def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _gpx(text: str, label: str) -> SensorLog:
    """GPX 1.0/1.1 track points.  DTDs and entities are refused (no XML entity expansion)."""
    low = text.lower()
    if "<!doctype" in low or "<!entity" in low:
        raise BadInputError("the GPX declares a DTD or entities; refusing it (XML entity attack?)",
                            path=label, fix="remove the <!DOCTYPE ...> block from the file")
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as e:
        raise BadInputError(f"malformed XML ({e})", path=label, row=e.position[0],
                            fix="export the track again as GPX 1.1") from e
    if _local(root.tag) != "gpx":
        raise BadInputError(f"XML root is <{_local(root.tag)}>, not <gpx>", path=label,
                            fix="use a GPX 1.1 track")
    pts = [e for e in root.iter() if _local(e.tag) == "trkpt"]
    n = len(pts)
    vals = np.full((n, 8), np.nan)  # lat, lon, ele, geoidheight, hdop, vdop, speed, course
    t = np.full(n, np.nan)
    bad_time = np.zeros(n, dtype=bool)
    for i, p in enumerate(pts):
        vals[i, :2] = parse_floats([p.get("lat", ""), p.get("lon", "")])
        kids = {_local(c.tag): (c.text or "").strip() for c in p}
        vals[i, 2:] = parse_floats([kids.get(k, "") for k in ("ele", "geoidheight", "hdop",
                                                              "vdop", "speed", "course")])
        try:
            dt = datetime.fromisoformat(kids["time"])
            t[i] = (dt if dt.tzinfo else dt.replace(tzinfo=UTC)).timestamp()
        except (KeyError, ValueError):
            bad_time[i] = True
    rej = _Rejects()
    if n == 0:
        raise BadInputError("no track points (<trkpt>)", path=label,
                            fix="export a track (not only waypoints or a route) as GPX")
    ele, geoid = vals[:, 2], vals[:, 3]
    has_geoid = np.isfinite(geoid)
    meta = {}
    if not has_geoid.all() and np.isfinite(ele).any():
        # GPX <ele> is usually above mean sea level; without <geoidheight> it cannot be made
        # ellipsoidal here, so it is used as is (error up to ~100 m in h; noted in metadata)
        meta["gpx height"] = "<ele> used as ellipsoidal height where <geoidheight> is missing"
        logger.warning("%s: no <geoidheight>: <ele> taken as ellipsoidal height", label)
    with np.errstate(over="ignore"):  # absurd heights are screened in _fixes
        h = np.where(has_geoid, ele + geoid, ele)
    with np.errstate(over="ignore"):  # a huge DOP is an unknown accuracy, made NaN in _fixes
        hacc, vacc = vals[:, 4] * HDOP_TO_ACCURACY_M, vals[:, 5] * HDOP_TO_ACCURACY_M
    gnss = _fixes(label, t, vals[:, 0], vals[:, 1], h, hacc, vacc, vals[:, 6], vals[:, 7], rej,
                  checks=[(bad_time, "missing or unreadable <time>")])
    return _finish(SensorLog("gpx", gnss=gnss, metadata=meta, source=label), rej)


# ----------------------------------------------------------------------------- NMEA 0183
_NMEA_LINE = re.compile(r"^\$[A-Z]{2}[A-Z]{3},")


def _is_nmea(text: str) -> bool:
    lines = [ln.strip() for ln in text[:16384].splitlines()[:50] if ln.strip()]
    hits = sum(bool(_NMEA_LINE.match(ln)) for ln in lines)
    return hits > 0 and hits * 2 >= len(lines)


def _nmea_latlon(v: str, hemi: str, deg_digits: int) -> float:
    if not v:
        return math.nan
    x = float(v[:deg_digits]) + float(v[deg_digits:]) / 60.0
    if hemi not in ("N", "S", "E", "W"):
        raise ValueError(hemi)
    return -x if hemi in ("S", "W") else x


def _nmea_tod(v: str) -> float:
    return int(v[0:2]) * 3600.0 + int(v[2:4]) * 60.0 + float(v[4:])


def _nmea(text: str, label: str) -> SensorLog:
    """GGA + RMC sentences, checksums verified; the date comes from the nearest RMC."""
    rej = _Rejects()
    gga: list[tuple[int, float, list[float]]] = []  # (sequence, time of day, values)
    rmc: list[tuple[int, float, date, list[float], bool]] = []
    for seq, ln in enumerate(text.splitlines()):
        s = ln.strip()
        if not s:
            continue
        if not s.startswith("$"):
            rej.add(label, "not an NMEA sentence", 1)
            continue
        body, star, given = s[1:].partition("*")
        if not star:
            rej.add(label, "no checksum", 1)
            continue
        check = 0
        for ch in body:
            check ^= ord(ch)
        if given.strip()[:2].upper() != f"{check:02X}":
            rej.add(label, "bad checksum", 1)
            continue
        f = body.split(",")
        kind = f[0][2:]
        try:
            if kind == "GGA" and len(f) >= 12:
                if f[6].strip() in ("", "0"):
                    rej.add(label, "GGA without a fix (quality 0)", 1)
                    continue
                lat = _nmea_latlon(f[2], f[3], 2)
                lon = _nmea_latlon(f[4], f[5], 3)
                alt = float(f[9]) if f[9] else math.nan
                sep = float(f[11]) if f[11] else 0.0
                hdop = float(f[8]) if f[8] else math.nan
                # ellipsoidal height = height above MSL + geoid separation (GGA fields 9, 11)
                gga.append((seq, _nmea_tod(f[1]), [lat, lon, alt + sep, hdop]))
            elif kind == "RMC" and len(f) >= 10:
                d = datetime.strptime(f[9], "%d%m%y").date()
                vals = [_nmea_latlon(f[3], f[4], 2), _nmea_latlon(f[5], f[6], 3),
                        float(f[7]) * KNOT_M_S if f[7] else math.nan,
                        float(f[8]) if f[8] else math.nan]
                rmc.append((seq, _nmea_tod(f[1]), d, vals, f[2].strip() == "A"))
            elif kind in ("GGA", "RMC"):
                rej.add(label, f"{kind} with too few fields", 1)
        except (ValueError, IndexError):
            rej.add(label, f"unreadable {kind} fields", 1)
    if not gga and not rmc:
        raise BadInputError("no readable GGA or RMC sentences", path=label,
                            fix="log GGA and RMC sentences (with checksums)")
    if not rmc:
        raise BadInputError("GGA sentences but no RMC: the date is unknown", path=label,
                            fix="log RMC sentences too (they carry the date)")
    rmc_seq = [r[0] for r in rmc]

    def utc(seq: int, tod: float) -> float:
        k = bisect_left(rmc_seq, seq)
        near = [j for j in (k - 1, k) if 0 <= j < len(rmc)]
        same_epoch = [j for j in near if rmc[j][1] == tod]  # the RMC of this fix, if next to it
        j = same_epoch[0] if same_epoch else min(near, key=lambda j: abs(rmc[j][0] - seq))
        day = rmc[j][2]
        if tod - rmc[j][1] > 43200:  # across midnight from the RMC
            day -= timedelta(days=1)
        elif tod - rmc[j][1] < -43200:
            day += timedelta(days=1)
        return datetime(day.year, day.month, day.day, tzinfo=UTC).timestamp() + tod

    seqs: list[int] = []
    fix_rows: list[list[float]] = []  # lat, lon, h, hdop, speed, course
    times: list[float] = []
    first_at: dict[float, int] = {}
    for seq, tod, (lat, lon, h, hdop) in gga:
        t = round(utc(seq, tod), 3)
        first_at.setdefault(t, len(times))
        seqs.append(seq)
        times.append(t)
        fix_rows.append([lat, lon, h, hdop, math.nan, math.nan])
    for seq, tod, _, (lat, lon, speed, course), valid in rmc:
        t = round(utc(seq, tod), 3)
        if t in first_at:  # the same epoch as a GGA: take speed and course from the RMC
            fix_rows[first_at[t]][4:6] = [speed, course]
        elif valid:
            first_at[t] = len(times)
            seqs.append(seq)
            times.append(t)
            fix_rows.append([lat, lon, math.nan, math.nan, speed, course])
        else:
            rej.add(label, "RMC void (status V, no fix)", 1)
    order = np.argsort(np.array(seqs, dtype=np.int64), kind="stable")  # file order
    t_s = np.array(times, dtype=np.float64)[order]
    v = np.array(fix_rows, dtype=np.float64).reshape(-1, 6)[order]
    with np.errstate(over="ignore"):  # a huge HDOP is an unknown accuracy, made NaN in _fixes
        hacc = v[:, 3] * HDOP_TO_ACCURACY_M
    gnss = _fixes(label, t_s, v[:, 0], v[:, 1], v[:, 2], hacc,
                  np.full(t_s.size, np.nan), v[:, 4], v[:, 5], rej)
    return _finish(SensorLog("nmea", gnss=gnss, source=label), rej)


# ----------------------------------------------------------------------------- detection
def _csv_kind(head: bytes) -> str | None:
    """'sensorlogger' or 'phyphox' if the first line is one of their CSV headers (only that line
    is decoded: a bad byte further down is reported with its row when the file is read)."""
    first_bytes = next((ln for ln in head.splitlines() if ln.strip()), b"")
    text = sniff_text(first_bytes)
    if text is None:
        return None
    first = text.strip("\r\n")
    delim = max((",", ";", "\t"), key=first.count)
    cols = [norm(c) for c in first.split(delim)]
    if cols and cols[0] == "time" and "seconds_elapsed" in cols:
        return "sensorlogger"
    if cols and cols[0] == "version" and "device name" in cols:
        return "sensorlogger"  # Metadata.csv
    if cols and base_name(cols[0]) == "time" and "(s)" in cols[0]:
        return "phyphox"
    return None


def _text_kind(text: str) -> str | None:
    s = text.lstrip()
    if s.startswith(("[", "{")):
        return "json"
    if s.startswith("<"):
        return "gpx"
    if _is_gnsslogger(text):
        return "gnsslogger"
    if _is_nmea(text):
        return "nmea"
    return None


_UNKNOWN_FIX = ("supported: a Sensor Logger folder/zip/JSON export, a phyphox export, a"
                " GnssLogger .txt, GPX, NMEA or a GoPro .MP4; move other files out of sensors/")


def _read_text_log(text: str, kind: str, label: str) -> SensorLog:
    if kind == "json":
        return _sl_json(text, label)
    if kind == "gpx":
        return _gpx(text, label)
    if kind == "gnsslogger":
        return _gnsslogger(text, label)
    return _nmea(text, label)


def _read_csv_set(fs: FileSet, names: list[str], kind: str) -> SensorLog:
    if kind == "phyphox":
        return _phyphox(fs, names)
    tables: dict[str, Table] = {}
    for n in sorted(names, key=lambda n: not n.lower().endswith(".csv")):  # .csv first
        label = fs.label_of(n)
        tb = parse_csv(decode_text(fs.read(n), label), label, _SL_APP)
        stem = PurePosixPath(n).stem.lower()
        k = _sl_kind(tb, stem)
        if k is None and stem in _SL_STEMS:  # named like a file fusemap reads: say what is wrong
            for col in ("time", "x", "y", "z"):
                tb.require(col)
        if k is None:
            logger.debug("%s: not a Sensor Logger file fusemap uses, ignored", label)
        elif k in tables:
            logger.warning("%s: a second %s file, ignored", label, k)
        else:
            tables[k] = tb
    if not any(k != "metadata" for k in tables):
        raise BadInputError("no Sensor Logger sensor files (TotalAcceleration.csv, Gyroscope.csv,"
                            " Location.csv, ...)", path=fs.label,
                            fix="export the recording again from Sensor Logger as a zip of CSVs")
    return _sensorlogger(tables, "sensorlogger", fs.label)


def _claimed(name: str, kind: str) -> bool:
    """True if a file of a `kind` export is named like one its reader uses (e.g. Location.csv)."""
    p = PurePosixPath(name)
    if p.suffix.lower() != ".csv":
        return False
    return p.stem.lower() in (_SL_STEMS if kind == "sensorlogger" else _PX_STEMS)


def _csv_set_names(names: list[str], kinds: dict[str, str | None], kind: str) -> list[str]:
    """The files of a `kind` CSV set: those with its header, and those named like its files
    whatever they hold (an empty, binary or header-less Location.csv is then reported, not left
    out)."""
    return [n for n in names if kinds[n] == kind or (kinds[n] is None and _claimed(n, kind))]


def _read_fileset(fs: FileSet) -> SensorLog:
    """A folder or zip: a set of Sensor Logger or phyphox CSVs, or one single-file log."""
    top = [n for n in fs.names() if "/" not in n]
    kinds = {n: _csv_kind(fs.head(n)) for n in top}
    for kind in ("sensorlogger", "phyphox"):
        if kind in kinds.values():
            return _read_csv_set(fs, _csv_set_names(top, kinds, kind), kind)
    singles: list[tuple[str, str]] = []
    for n in fs.names():
        text = sniff_text(fs.head(n))
        single = _text_kind(text) if text is not None else None
        if single is not None:
            singles.append((n, single))
    if len(singles) == 1:
        n, single = singles[0]
        return _read_text_log(decode_text(fs.read(n), fs.label_of(n)), single, fs.label_of(n))
    if len(singles) > 1:
        raise BadInputError(f"{len(singles)} separate logs in one folder/archive", path=fs.label,
                            fix="put each log directly into sensors/ (read_logs reads them all)")
    raise BadInputError("no sensor log found (no Sensor Logger or phyphox CSVs, GnssLogger,"
                        " JSON, GPX or NMEA file)", path=fs.label, fix=_UNKNOWN_FIX)


def read_log(path: str | Path, *, zip_limits: ZipLimits = DEFAULT_ZIP_LIMITS) -> SensorLog:
    """Read one sensor log; the format is detected from content, not from the name.

    Parameters
    ----------
    path : a folder of Sensor Logger / phyphox CSVs, a .zip of one, or a single file (Sensor
        Logger JSON, GnssLogger .txt, GPX, NMEA, one Sensor Logger / phyphox CSV, or a GoPro
        .MP4 with GPMF telemetry: `pipeline.io.gpmf`)
    zip_limits : bounds that refuse zip bombs (total uncompressed bytes, compression ratio)

    Raises
    ------
    BadInputError : the log cannot be used; the message names the file and the fix
    """
    p = Path(path)
    label = str(path)
    if p.is_dir():
        return _read_fileset(folder_fileset(p, label))
    from pipeline.io import gpmf  # imports this module: imported here, not at the top

    if gpmf.is_mp4(p):  # GoPro GPMF telemetry; read by seeks, never loaded whole
        return gpmf.read_gpmf_log(p, label)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise BadInputError(f"cannot read the file ({e.strerror or e})", path=label,
                            fix="check that it exists and is readable") from e
    if is_zip(data):
        return _read_fileset(zip_fileset(data, label, zip_limits))
    text = decode_text(data, label)
    kind = _text_kind(text)
    if kind is not None:
        return _read_text_log(text, kind, label)
    csv_kind = _csv_kind(data[:8192])
    if csv_kind is not None:
        return _read_csv_set(single_fileset(p.name, data, label), [p.name], csv_kind)
    raise BadInputError("not a sensor log fusemap can read", path=label, fix=_UNKNOWN_FIX)


def read_logs(folder: str | Path, *, errors: list[BadInputError] | None = None,
              zip_limits: ZipLimits = DEFAULT_ZIP_LIMITS) -> list[SensorLog]:
    """Every log in a project's sensors/ folder, sorted by name.

    Loose Sensor Logger or phyphox CSVs directly in `folder` count as one log (with `meta/` for
    phyphox); every other file and every sub-folder is one log.  Hidden files are skipped.

    Parameters
    ----------
    folder : the sensors/ folder
    errors : if given, a log that cannot be read is appended here (and logged at debug level: the
        caller reports it) and the others are still read; if None, the first BadInputError is
        raised
    """
    root = Path(folder)
    if not root.is_dir():
        raise BadInputError("not a folder", path=str(folder),
                            fix="pass the project's sensors/ folder")
    fs = folder_fileset(root, str(folder), max_depth=1)
    kinds = {n: _csv_kind(fs.head(n)) for n in fs.names()}
    loose_kind = next((k for k in ("sensorlogger", "phyphox") if k in kinds.values()), None)
    loose = [n for n, k in kinds.items() if k is not None]
    if loose_kind is not None:  # files named like the loose set's belong to it
        loose += [n for n in _csv_set_names(fs.names(), kinds, loose_kind) if n not in loose]
    jobs: list[Callable[[], SensorLog]] = []
    if loose_kind is not None:
        def loose_log() -> SensorLog:
            return _read_fileset(folder_fileset(root, str(folder)))
        jobs.append(loose_log)
    for n in fs.names():
        if n not in loose:
            jobs.append(partial(read_log, root / n, zip_limits=zip_limits))
    for d in sorted(c for c in root.iterdir() if c.is_dir() and not c.name.startswith(".")):
        if d.name.lower() == "meta" and loose_kind == "phyphox":
            continue
        jobs.append(partial(read_log, d, zip_limits=zip_limits))
    logs: list[SensorLog] = []
    for job in jobs:
        try:
            logs.append(job())
        except BadInputError as e:
            if errors is None:
                raise
            logger.debug("%s", e)
            errors.append(e)
    return logs


# ----------------------------------------------------------------------------- writer
def _quat_to_rpy(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """(n, 4) wxyz -> (n, 3) roll, pitch, yaw in radians (z-y'-x'' Tait-Bryan)."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def _num(v: float) -> str:
    return "" if not math.isfinite(v) else repr(float(v))


def _write_csv(path: Path, header: list[str], t_ns: NDArray[np.int64], start_ns: int,
               cols: list[NDArray[np.float64]]) -> None:
    lines = [",".join(header)]
    values = np.column_stack(cols).tolist() if cols else [[] for _ in t_ns]
    for tn, vals in zip(t_ns.tolist(), values, strict=True):
        lines.append(",".join([str(tn), repr((tn - start_ns) / 1e9), *map(_num, vals)]))
    tmp = path.with_name(path.name + ".part")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    tmp.replace(path)


def write_sensor_logger(log: SensorLog, folder: Path, platform: str = "android") -> None:
    """Write `log` as a Sensor Logger CSV export: the files and headers the app writes.

    Files: TotalAcceleration.csv (specific force with gravity), Gravity.csv and Accelerometer.csv
    (gravity removed) when the log has gravity, Gyroscope.csv, Magnetometer.csv, Location.csv,
    Orientation.csv, Metadata.csv.  3-axis files have the header time,seconds_elapsed,z,y,x with
    `time` in UNIX ns.  With platform "ios" the accelerations and gravity are written with the
    app's native iOS sign (without "Standardise Units & Frames"), as `read_log` expects.

    Parameters
    ----------
    log : a log with UTC times (`time_is_utc`)
    folder : created if missing; existing files of the same names are replaced
    platform : "android" or "ios"
    """
    if platform not in ("android", "ios"):
        raise ValueError(f"platform must be 'android' or 'ios', not {platform!r}")
    if not log.time_is_utc:
        raise ValueError("the log's times are not UTC; Sensor Logger files need UNIX times")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sign = -1.0 if platform == "ios" else 1.0
    starts = [s.t_s[0] for s in log.streams() if len(s)]
    if log.gnss is not None and len(log.gnss):
        starts.append(log.gnss.t_s[0])
    if log.orientation_t_s is not None and log.orientation_t_s.size:
        starts.append(log.orientation_t_s[0])
    start_ns = int(s_to_ns(np.array([min(starts)]))[0]) if starts else 0
    zyx = ["time", "seconds_elapsed", "z", "y", "x"]
    files: list[str] = []

    def vec(fname: str, t: NDArray[np.float64], xyz: NDArray[np.float64], s: float) -> None:
        _write_csv(folder / fname, zyx, s_to_ns(t), start_ns,
                   [s * xyz[:, 2], s * xyz[:, 1], s * xyz[:, 0]])
        files.append(fname.removesuffix(".csv"))

    if log.accelerometer is not None:
        a = log.accelerometer
        vec("TotalAcceleration.csv", a.t_s, a.xyz, sign)
        if log.gravity is not None:
            g = log.gravity
            g_at = np.column_stack([np.interp(a.t_s, g.t_s, g.xyz[:, k]) for k in range(3)])
            vec("Accelerometer.csv", a.t_s, a.xyz - g_at, sign)
    if log.gravity is not None:
        vec("Gravity.csv", log.gravity.t_s, log.gravity.xyz, sign)
    if log.gyroscope is not None:
        vec("Gyroscope.csv", log.gyroscope.t_s, log.gyroscope.xyz, 1.0)
    if log.magnetometer is not None:
        vec("Magnetometer.csv", log.magnetometer.t_s, log.magnetometer.xyz, 1.0)
    if log.gnss is not None:
        f = log.gnss
        unknown = -np.ones(len(f))
        _write_csv(folder / "Location.csv", _SL_LOCATION_HEADER, s_to_ns(f.t_s), start_ns,
                   [np.where(np.isfinite(f.bearing_deg), 0.0, unknown),
                    np.where(np.isfinite(f.speed_m_s), 0.0, unknown),
                    np.where(np.isfinite(f.vertical_accuracy_m), f.vertical_accuracy_m, -1.0),
                    f.horizontal_accuracy_m,
                    np.where(np.isfinite(f.speed_m_s), f.speed_m_s, -1.0),
                    np.where(np.isfinite(f.bearing_deg), f.bearing_deg, -1.0),
                    f.h_m, f.lon_deg, f.lat_deg])
        files.append("Location")
    if log.orientation_t_s is not None and log.orientation_wxyz is not None:
        q = log.orientation_wxyz
        rpy = _quat_to_rpy(q)
        _write_csv(folder / "Orientation.csv",
                   ["time", "seconds_elapsed", "qz", "qy", "qx", "qw", "roll", "pitch", "yaw"],
                   s_to_ns(log.orientation_t_s), start_ns,
                   [q[:, 3], q[:, 2], q[:, 1], q[:, 0], rpy[:, 0], rpy[:, 1], rpy[:, 2]])
        files.append("Orientation")
    start = datetime.fromtimestamp(start_ns / 1e9, tz=UTC)
    meta = [log.metadata.get("version", "3"), log.metadata.get("device", "fusemap"),
            str(start_ns // 1_000_000), start.strftime("%Y-%m-%d_%H-%M-%S"),
            log.metadata.get("timezone", "UTC"), platform,
            log.metadata.get("app_version", ""), log.metadata.get("device id", ""),
            "|".join(files), log.metadata.get("sampleRateMs", "")]
    text = ",".join(_SL_METADATA_HEADER) + "\n" + ",".join(_csv_field(v) for v in meta) + "\n"
    (folder / "Metadata.csv").write_text(text, encoding="utf-8")


def _csv_field(v: str) -> str:
    return '"' + v.replace('"', '""') + '"' if any(c in v for c in ',"\n') else v
