"""phyphox: a folder or zip of CSVs ("Time (s)" plus X/Y/Z columns with units, or Latitude),
with optional ``meta/time.csv`` (UTC of the experiment's start) and ``meta/device.csv``.

Format "phyphox".  Without meta/time.csv the times stay experiment seconds (`time_is_utc`
False).  Units are read from the headers and converted to SI (g, deg/s, mT are converted and
noted in the metadata); only "Acceleration (with g)" gives the accelerometer.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import PurePosixPath

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io.files import FileSet, Probe, Source, Table, base_name, decode_text, parse_csv
from pipeline.io.model import G0_M_S2, UNITS, GnssFixes, SensorLog, Vector3Stream
from pipeline.io.screening import (
    Rejects,
    check_gravity,
    count_bad_field_rows,
    finish,
    fixes,
    vector,
)

__all__ = ["NAME", "OWNS", "read", "sniff"]

logger = logging.getLogger(__name__)

NAME = "phyphox"
_APP = "phyphox"
_AXIS = re.compile(r"^(?P<label>.*?)\s*\b(?P<axis>[xyz])\s*\((?P<unit>[^)]*)\)$", re.I)
#: phyphox units -> (stream, factor to SI)
_UNITS = {"m/s^2": ("accelerometer", 1.0), "m/s²": ("accelerometer", 1.0),
          "g": ("accelerometer", G0_M_S2), "rad/s": ("gyroscope", 1.0),
          "°/s": ("gyroscope", math.pi / 180.0), "deg/s": ("gyroscope", math.pi / 180.0),
          "µt": ("magnetometer", 1.0), "μt": ("magnetometer", 1.0),
          "ut": ("magnetometer", 1.0), "mt": ("magnetometer", 1000.0)}
#: file stems (lower case) of phyphox exports that the reader uses
_STEMS = frozenset({"accelerometer", "linear accelerometer", "gyroscope", "magnetometer",
                    "location"})
#: the export's files (and its meta/ folder) that belong to it whatever they hold
OWNS = frozenset(f"{s}.csv" for s in _STEMS) | {"meta/"}


def sniff(probe: Probe) -> bool:
    """A CSV of the export by its header: the first column is "Time (s)"."""
    cols = probe.header
    if not cols:
        return False
    return base_name(cols[0]) == "time" and "(s)" in cols[0]


def read(source: Source) -> SensorLog:
    """The CSVs `source.names` of one export (`source.files`)."""
    if source.files is None:
        raise ValueError("a phyphox source needs files")
    return _phyphox(source.files, list(source.names))


def _time_map(tb: Table) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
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
    rej = Rejects()
    meta: dict[str, str] = {}
    by_lower = {n.lower(): n for n in fs.names()}
    time_map = None
    if "meta/time.csv" in by_lower:
        n = by_lower["meta/time.csv"]
        time_map = _time_map(parse_csv(decode_text(fs.read(n), fs.label_of(n)),
                                       fs.label_of(n), _APP))
    else:
        logger.warning("%s: phyphox export without meta/time.csv: times are experiment seconds,"
                       " not UTC", fs.label)
    if "meta/device.csv" in by_lower:
        n = by_lower["meta/device.csv"]
        dev = parse_csv(decode_text(fs.read(n), fs.label_of(n)), fs.label_of(n), _APP)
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
        tb = parse_csv(decode_text(fs.read(n), label), label, _APP)
        tables.append(tb)
        it = tb.find("time")
        claimed = n.lower() in OWNS  # named like a sensor file
        if it is None and claimed:
            tb.require("Time (s)")  # named like a sensor file: a missing header is an error
        if it is None:
            logger.debug("%s: no 'Time (s)' column, ignored", label)
            continue
        t = to_utc(tb.floats(it))
        if tb.find("latitude") is not None:
            if gnss is not None:
                logger.warning("%s: a second location file, ignored", label)
                continue
            gnss = fixes(label, t, tb.floats(tb.require("latitude")),
                         tb.floats(tb.require("longitude")),
                         tb.floats(tb.find("height", "altitude")),
                         tb.floats(tb.find("horizontal accuracy")),
                         tb.floats(tb.find("vertical accuracy")),
                         tb.floats(tb.find("velocity", "speed")),
                         tb.floats(tb.find("direction", "bearing")), rej, utc)
            continue
        groups: dict[tuple[str, str], dict[str, int]] = {}
        for i, c in enumerate(tb.columns):
            m = _AXIS.match(c.strip())
            if m and m.group("unit").strip().lower() in _UNITS:
                key = (m.group("label").strip().lower(), m.group("unit").strip().lower())
                groups.setdefault(key, {})[m.group("axis").lower()] = i
        if claimed and not any(set(a) == {"x", "y", "z"} for a in groups.values()):
            raise BadInputError(
                "no Latitude column and no X, Y, Z columns with a unit phyphox writes (the"
                f" header has: {', '.join(tb.columns)})", path=label, row=1,
                fix="export the experiment again from phyphox; columns are read by header name")
        for (lab, unit), axes in groups.items():
            if set(axes) != {"x", "y", "z"}:
                continue
            name, factor = _UNITS[unit]
            if factor != 1.0:
                logger.warning("%s: %s converted from %s to %s", label, name, unit, UNITS[name])
                meta[f"units converted {PurePosixPath(n).name}"] = f"{unit} -> {UNITS[name]}"
            xyz = np.column_stack([tb.floats(axes[a]) for a in "xyz"]) * factor
            linear = "linear" in lab or "linear" in n.lower() or "without g" in n.lower()
            found.setdefault(name, []).append((linear, vector(label, name, t, xyz, rej, utc)))
    count_bad_field_rows(tables, rej)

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
        check_gravity(accel, fix)
    gyro, mag = pick("gyroscope"), pick("magnetometer")
    if accel is None and gyro is None and mag is None and gnss is None:
        raise BadInputError("no phyphox sensor data (Time (s) + X/Y/Z or Latitude columns)",
                            path=fs.label, fix="export the experiment again from phyphox")
    log = SensorLog("phyphox", accel, gyro, mag, None, gnss, metadata=meta, time_is_utc=utc,
                    source=fs.label)
    return finish(log, rej)
