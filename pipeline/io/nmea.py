"""NMEA 0183 logs: GGA (position, height, HDOP) and RMC (date, speed, course) sentences.

Format "nmea".  Checksums are verified; each GGA takes its date from the nearest RMC (across
midnight too) and the speed and course of the RMC of the same epoch; a valid RMC without a GGA
is a fix without height.  Ellipsoidal height = GGA altitude + geoid separation.
"""

from __future__ import annotations

import math
import re
from bisect import bisect_left
from datetime import UTC, date, datetime, timedelta

import numpy as np

from pipeline.errors import BadInputError
from pipeline.io.files import Probe, Source
from pipeline.io.model import HDOP_TO_ACCURACY_M, SensorLog
from pipeline.io.screening import Rejects, finish, fixes

__all__ = ["KNOT_M_S", "NAME", "OWNS", "read", "sniff"]

NAME = "nmea"
#: a single-file format: no files belong to it by name
OWNS: frozenset[str] = frozenset()
KNOT_M_S = 1852.0 / 3600.0
_LINE = re.compile(r"^\$[A-Z]{2}[A-Z]{3},")


def sniff(probe: Probe) -> bool:
    """A text whose first lines are mostly NMEA sentences ($GPGGA,...)."""
    if probe.text is None:
        return False
    lines = [ln.strip() for ln in probe.text[:16384].splitlines()[:50] if ln.strip()]
    hits = sum(bool(_LINE.match(ln)) for ln in lines)
    return hits > 0 and hits * 2 >= len(lines)


def _latlon(v: str, hemi: str, deg_digits: int) -> float:
    if not v:
        return math.nan
    x = float(v[:deg_digits]) + float(v[deg_digits:]) / 60.0
    if hemi not in ("N", "S", "E", "W"):
        raise ValueError(hemi)
    return -x if hemi in ("S", "W") else x


def _tod(v: str) -> float:
    return int(v[0:2]) * 3600.0 + int(v[2:4]) * 60.0 + float(v[4:])


def read(source: Source) -> SensorLog:
    """GGA + RMC sentences, checksums verified; the date comes from the nearest RMC."""
    if source.text is None:
        raise ValueError("an NMEA source needs a text")
    text, label = source.text, source.label
    rej = Rejects()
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
                lat = _latlon(f[2], f[3], 2)
                lon = _latlon(f[4], f[5], 3)
                alt = float(f[9]) if f[9] else math.nan
                sep = float(f[11]) if f[11] else 0.0
                hdop = float(f[8]) if f[8] else math.nan
                # ellipsoidal height = height above MSL + geoid separation (GGA fields 9, 11)
                gga.append((seq, _tod(f[1]), [lat, lon, alt + sep, hdop]))
            elif kind == "RMC" and len(f) >= 10:
                d = datetime.strptime(f[9], "%d%m%y").date()
                vals = [_latlon(f[3], f[4], 2), _latlon(f[5], f[6], 3),
                        float(f[7]) * KNOT_M_S if f[7] else math.nan,
                        float(f[8]) if f[8] else math.nan]
                rmc.append((seq, _tod(f[1]), d, vals, f[2].strip() == "A"))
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
    with np.errstate(over="ignore"):  # a huge HDOP is an unknown accuracy, made NaN in `fixes`
        hacc = v[:, 3] * HDOP_TO_ACCURACY_M
    gnss = fixes(label, t_s, v[:, 0], v[:, 1], v[:, 2], hacc,
                 np.full(t_s.size, np.nan), v[:, 4], v[:, 5], rej)
    return finish(SensorLog("nmea", gnss=gnss, source=label), rej)
