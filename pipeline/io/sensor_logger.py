"""Sensor Logger (iOS and Android): a folder or zip of CSVs, one of its CSVs, or its JSON export.

Formats "sensorlogger" (CSVs) and "sensorlogger-json".  A CSV of the export is known by its
header (time,seconds_elapsed,... or Metadata.csv's version,device name,...); the 3-axis files
share one header and are told apart by their file names.  iOS logs recorded without "Standardise
Units & Frames" are converted to the Android frame.
"""

from __future__ import annotations

import json
import logging
from pathlib import PurePosixPath

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io.files import FileSet, Probe, Source, Table, decode_text, parse_csv
from pipeline.io.model import G0_M_S2, GnssFixes, SensorLog, Vector3Stream
from pipeline.io.screening import (
    GRAVITY_NORM_RANGE,
    Rejects,
    check_gravity,
    count_bad_field_rows,
    finish,
    fixes,
    no_rows,
    screen,
    vector,
)

__all__ = ["LOCATION_HEADER", "METADATA_HEADER", "NAME", "OWNS", "read", "read_json", "sniff"]

logger = logging.getLogger(__name__)

NAME = "sensorlogger"
_APP = "Sensor Logger"
#: file stems (lower case) of Sensor Logger's 3-axis files and the stream each belongs to
_VECTORS = {"totalacceleration": "accelerometer", "accelerometer": "accelerometer",
            "accelerometeruncalibrated": "accelerometer", "gravity": "gravity",
            "gyroscope": "gyroscope", "gyroscopeuncalibrated": "gyroscope",
            "magnetometer": "magnetometer", "magnetometeruncalibrated": "magnetometer"}
#: every file stem (lower case) of a Sensor Logger export that the reader uses
_STEMS = frozenset(_VECTORS) | {"location", "orientation", "metadata"}
#: the export's files that belong to it whatever they hold (an empty Location.csv is an error)
OWNS = frozenset(f"{s}.csv" for s in _STEMS)
_NO_GRAVITY_FIX = ("enable TotalAcceleration (or Gravity) in Sensor Logger and record again;"
                   " Accelerometer.csv alone has gravity removed")
#: the header of the app's Metadata.csv and Location.csv (as `pipeline.io.writer` writes them)
METADATA_HEADER = ["version", "device name", "recording epoch time", "recording time",
                   "recording timezone", "platform", "appVersion", "device id", "sensors",
                   "sampleRateMs"]
LOCATION_HEADER = ["time", "seconds_elapsed", "bearingAccuracy", "speedAccuracy",
                   "verticalAccuracy", "horizontalAccuracy", "speed", "bearing", "altitude",
                   "longitude", "latitude"]


def sniff(probe: Probe) -> bool:
    """A CSV of the export by its header, or a text that starts like JSON."""
    if probe.header is not None:
        cols = probe.header
        return bool(cols) and ((cols[0] == "time" and "seconds_elapsed" in cols)
                               or (cols[0] == "version" and "device name" in cols))  # Metadata
    if probe.text is not None:
        return probe.text.lstrip().startswith(("[", "{"))
    return False


def read(source: Source) -> SensorLog:
    """The JSON export (`source.text`) or the CSVs of one export (`source.files`)."""
    if source.text is not None:
        return read_json(source.text, source.label)
    if source.files is None:
        raise ValueError("a Sensor Logger source needs a text or files")
    return _read_csv_set(source.files, list(source.names))


def _kind(tb: Table, stem: str) -> str | None:
    """What a Sensor Logger table holds: by its columns first, by its file name for 3-axis
    files (they all share the header time,seconds_elapsed,z,y,x)."""
    if tb.find("latitude") is not None or stem == "location":
        return "location"
    if tb.find("qw") is not None or stem == "orientation":
        return "orientation"
    if tb.find("device name") is not None or stem == "metadata" or (
            tb.find("version") is not None and tb.find("time") is None):
        return "metadata"
    if stem in _VECTORS and tb.find("x") is not None:
        return stem
    return None


def _metadata(tb: Table) -> dict[str, str]:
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
    rej = Rejects()
    count_bad_field_rows(tables.values(), rej)
    meta = _metadata(tables["metadata"]) if "metadata" in tables else {}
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
        name = _VECTORS[kind]
        if ios_native and name in ("accelerometer", "gravity"):
            xyz = -xyz
            if kind == "accelerometeruncalibrated":
                xyz = xyz * G0_M_S2
        cache[kind] = vector(tb.label, name, t, xyz, rej)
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
                                fix=_NO_GRAVITY_FIX)
    if accel is not None:
        check_gravity(accel, _NO_GRAVITY_FIX)
    if gravity is not None:
        check_gravity(gravity, "export Gravity.csv again from Sensor Logger")
    gyro = vec("gyroscope") if "gyroscope" in tables else vec("gyroscopeuncalibrated")
    mag = vec("magnetometer") if "magnetometer" in tables else vec("magnetometeruncalibrated")

    gnss = _location(tables["location"], rej) if "location" in tables else None
    q_t, q = _orientation(tables["orientation"], rej) if "orientation" in tables else (None,
                                                                                       None)
    log = SensorLog(fmt, accel, gyro, mag, gravity, gnss, q_t, q, meta, source=source)
    return finish(log, rej)


def _add_gravity(user: Vector3Stream, gravity: Vector3Stream, rej: Rejects) -> Vector3Stream:
    """Specific force = user acceleration + gravity (interpolated at the accelerometer's times)."""
    inside = (user.t_s >= gravity.t_s[0]) & (user.t_s <= gravity.t_s[-1])
    rej.add(user.source, f"outside the time span of {PurePosixPath(gravity.source).name}",
            int((~inside).sum()))
    if not inside.any():
        raise BadInputError("no accelerometer row lies within the time span of the gravity file",
                            path=user.source, fix=_NO_GRAVITY_FIX)
    t = user.t_s[inside]
    g = np.column_stack([np.interp(t, gravity.t_s, gravity.xyz[:, k]) for k in range(3)])
    return Vector3Stream("accelerometer", t, user.xyz[inside] + g, "m/s^2",
                         f"{user.source} + {gravity.source}")


def _location(tb: Table, rej: Rejects) -> GnssFixes:
    t = tb.times_ns(tb.require("time"))
    speed = tb.floats(tb.find("speed"))
    bearing = tb.floats(tb.find("bearing"))
    with np.errstate(invalid="ignore"):
        speed = np.where(tb.floats(tb.find("speedAccuracy")) < 0, np.nan, speed)
        bearing = np.where(tb.floats(tb.find("bearingAccuracy")) < 0, np.nan, bearing)
    return fixes(tb.label, t, tb.floats(tb.require("latitude")),
                 tb.floats(tb.require("longitude")), tb.floats(tb.find("altitude")),
                 tb.floats(tb.find("horizontalAccuracy")), tb.floats(tb.find("verticalAccuracy")),
                 speed, bearing, rej)


def _orientation(tb: Table, rej: Rejects) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    t = tb.times_ns(tb.require("time"))
    q = np.column_stack([tb.floats(tb.require(c)) for c in ("qw", "qx", "qy", "qz")])
    with np.errstate(over="ignore", invalid="ignore"):
        not_unit = np.abs(np.linalg.norm(q, axis=1) - 1.0) > 0.01
    keep = screen(rej, tb.label, t, q, [(not_unit, "not a unit quaternion")])
    if keep.size == 0:
        raise no_rows(tb.label, "orientation", t.size, rej)
    return t[keep], q[keep]


def read_json(text: str, label: str) -> SensorLog:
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
    rej = Rejects()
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
        tb = Table(f"{label} [{sensor}]", names, rows, list(range(1, len(rows) + 1)), app=_APP)
        kind = _kind(tb, sensor.lower())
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


def _read_csv_set(fs: FileSet, names: list[str]) -> SensorLog:
    """The CSVs `names` of one export (of `fs`), each by its header or file name."""
    tables: dict[str, Table] = {}
    for n in sorted(names, key=lambda n: not n.lower().endswith(".csv")):  # .csv first
        label = fs.label_of(n)
        tb = parse_csv(decode_text(fs.read(n), label), label, _APP)
        stem = PurePosixPath(n).stem.lower()
        k = _kind(tb, stem)
        if k is None and stem in _STEMS:  # named like a file fusemap reads: say what is wrong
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
