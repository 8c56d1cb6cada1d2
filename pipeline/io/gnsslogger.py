"""Google's Android GnssLogger ``.txt``: '# Type,col,...' lines declare the columns of each row
type; Fix rows give positions, (Uncal)Accel/Gyro/Mag rows the sensors.

Format "gnsslogger".  Uncalibrated rows have their bias or drift columns subtracted; of the
fix providers GPS is preferred, then FLP, the others' rows are counted as
not used (``SensorLog.unused``), not as rejected.
"""

from __future__ import annotations

import re

import numpy as np

from pipeline.errors import BadInputError
from pipeline.io.files import Probe, Source, Table
from pipeline.io.model import GnssFixes, SensorLog, Vector3Stream
from pipeline.io.screening import Rejects, check_gravity, finish, fixes, vector

__all__ = ["NAME", "OWNS", "read", "sniff"]

NAME = "gnsslogger"
#: a single-file format: no files belong to it by name
OWNS: frozenset[str] = frozenset()
_APP = "GnssLogger"
_DECL = re.compile(r"^#\s*([A-Za-z][A-Za-z0-9]*)\s*,(.*)$")
#: row type -> (stream, column pattern of the values, of the bias to subtract)
_SENSORS = {"Accel": ("accelerometer", "Accel{}Mps2", None),
            "UncalAccel": ("accelerometer", "UncalAccel{}Mps2", "Bias{}Mps2"),
            "Gyro": ("gyroscope", "Gyro{}RadPerSec", None),
            "UncalGyro": ("gyroscope", "UncalGyro{}RadPerSec", "Drift{}RadPerSec"),
            "Mag": ("magnetometer", "Mag{}MicroT", None),
            "UncalMag": ("magnetometer", "UncalMag{}MicroT", "Bias{}MicroT")}
_FIX_ORDER = ("GPS", "FLP")  # preferred providers; any other (NLP) only if neither is there


def sniff(probe: Probe) -> bool:
    """A text with a '# Fix,...' (or Raw, Status, Accel, ...) declaration in its first lines."""
    if probe.text is None:
        return False
    for ln in probe.text[:65536].splitlines()[:200]:
        m = _DECL.match(ln.strip())
        if m and m.group(1) in ("Fix", "Raw", "UncalAccel", "Status", "Accel", "OrientationDeg"):
            return True
    return False


def read(source: Source) -> SensorLog:
    """Google GnssLogger: '# Type,col,...' lines declare the columns of each row type."""
    if source.text is None:
        raise ValueError("a GnssLogger source needs a text")
    text, label = source.text, source.label
    decl: dict[str, list[str]] = {}
    data: dict[str, tuple[list[list[str]], list[int]]] = {}
    meta = {"platform": "android"}
    for lineno, ln in enumerate(text.splitlines(), start=1):
        s = ln.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = _DECL.match(s)
            if m:
                decl[m.group(1)] = [c.strip() for c in m.group(2).split(",")]
            elif "Version:" in s:
                for k, v in re.findall(r"(Version|Platform|Manufacturer|Model):\s*(.*?)(?=\s+"
                                       r"(?:Version|Platform|Manufacturer|Model):|$)", s[1:]):
                    meta[f"gnsslogger {k.lower()}"] = v.strip()
            continue
        kind, _, rest = s.partition(",")
        if kind == "Fix" or kind in _SENSORS:
            rows, nums = data.setdefault(kind, ([], []))
            rows.append(rest.split(","))
            nums.append(lineno)
    if "gnsslogger manufacturer" in meta or "gnsslogger model" in meta:
        meta["device"] = " ".join(meta[k] for k in ("gnsslogger manufacturer", "gnsslogger model")
                                  if k in meta)
    rej = Rejects()

    def table(kind: str) -> Table | None:
        if kind not in data:
            return None
        rows, nums = data[kind]
        if kind not in decl:
            rej.add(label, f"{kind} rows without a '# {kind},...' header line", len(rows))
            return None
        cols = decl[kind]
        fitted = [(r + [""] * len(cols))[:len(cols)] for r in rows]  # versions add columns
        return Table(f"{label} [{kind}]", cols, fitted, nums, app=_APP)

    streams: dict[str, Vector3Stream] = {}
    for kind, (name, pattern, bias) in _SENSORS.items():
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
        streams[name] = vector(tb.label, name, t, xyz, rej)
    if "accelerometer" in streams:
        check_gravity(streams["accelerometer"], "check the GnssLogger accelerometer rows")

    gnss = None
    tb = table("Fix")
    if tb is not None:
        gnss = _fixes(tb, rej, meta)
    if not streams and gnss is None:
        raise BadInputError("no Fix or sensor rows (UncalAccel, UncalGyro, UncalMag)", path=label,
                            fix="enable Location/Sensors logging in GnssLogger; only Raw"
                            " measurements are not used")
    log = SensorLog("gnsslogger", streams.get("accelerometer"), streams.get("gyroscope"),
                    streams.get("magnetometer"), None, gnss, metadata=meta, source=label)
    return finish(log, rej)


def _fixes(tb: Table, rej: Rejects, meta: dict[str, str]) -> GnssFixes:
    provider = [p.strip().upper() for p in tb.strings(tb.require("Provider"))]
    counts: dict[str, int] = {}
    for p in provider:
        counts[p] = counts.get(p, 0) + 1
    meta["gnsslogger fix providers"] = ", ".join(f"{p} {n}" for p, n in sorted(counts.items()))
    chosen = next((p for p in _FIX_ORDER if p in counts), max(counts, key=counts.__getitem__))
    for p, n in counts.items():
        if p != chosen:
            rej.not_used(tb.label, f"provider {p} ({chosen} preferred)", n)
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
    return fixes(tb.label, t[sel], lat, lon, h, hacc, vacc, speed, bearing, rej)
