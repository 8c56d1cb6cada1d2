"""Row screening shared by every reader: bad rows are skipped and counted, never kept silently.

A reader hands each stream's raw columns to `vector` (3-axis sensors) or `fixes` (positions),
which check the units, skip NaN/inf, out-of-range, absurd, duplicate and backward rows (each
counted once in a `Rejects` under "<file>: <reason>") and raise `BadInputError` if no row is
left; `finish` copies the counts into `SensorLog.rejected` and logs them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io.files import Table
from pipeline.io.model import G0_M_S2, UNITS, GnssFixes, SensorLog, Vector3Stream

__all__ = [
    "GRAVITY_NORM_RANGE",
    "GYRO_DEG_S_SUSPECT_RAD_S",
    "HEIGHT_RANGE_M",
    "MAX_NORM",
    "MAX_UNIX_S",
    "MIN_UNIX_S",
    "TIME_RANGE_REASON",
    "Rejects",
    "check_gravity",
    "check_units",
    "count_bad_field_rows",
    "finish",
    "fixes",
    "no_rows",
    "screen",
    "vector",
]

logger = logging.getLogger(__name__)

#: timestamps outside [1980-01-01, 2100-01-01) UTC are rejected
MIN_UNIX_S = 315_532_800.0
MAX_UNIX_S = 4_102_444_800.0
#: the reason rows with such timestamps are counted under
TIME_RANGE_REASON = "timestamp before 1980 or after 2100"
#: rows whose norm exceeds these are rejected (|a| <= 1000 g as in the fusion model; phone gyros
#: saturate near 35 rad/s; the earth's field is 25-65 uT, a magnet next to the phone ~ 1 mT)
MAX_NORM = {"accelerometer": 1000.0 * G0_M_S2, "gravity": 1000.0 * G0_M_S2,
            "gyroscope": 100.0, "magnetometer": 10_000.0}
#: fixes whose height is outside this range (m, ellipsoidal) are rejected: the Dead Sea shore is
#: ~ -400 m, stratospheric balloons fly below 50 km
HEIGHT_RANGE_M = (-1000.0, 100_000.0)
#: an accelerometer that includes gravity has a mean norm within this factor of g
GRAVITY_NORM_RANGE = (0.7, 1.3)
#: a gyroscope whose 90th-percentile rate exceeds this (rad/s) is taken to be in deg/s
GYRO_DEG_S_SUSPECT_RAD_S = 10.0


def _count(into: dict[str, int], label: str, reason: str, n: int) -> None:
    if n > 0:
        key = f"{label}: {reason}"
        into[key] = into.get(key, 0) + int(n)


class Rejects:
    """Counts of skipped rows, keyed "<file>: <reason>": ``counts`` the bad rows, ``unused``
    the good rows left out by design (another GNSS provider's fixes where one is preferred)."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.unused: dict[str, int] = {}

    def add(self, label: str, reason: str, n: int) -> None:
        """Count `n` rows of file `label` skipped for `reason` (nothing if `n` is 0)."""
        _count(self.counts, label, reason, n)

    def not_used(self, label: str, reason: str, n: int) -> None:
        """Count `n` good rows of file `label` left out for `reason` (nothing if `n` is 0)."""
        _count(self.unused, label, reason, n)

    def about(self, label: str) -> str:
        """The counts of one file as "reason xN, ..." ("no rows" if there are none)."""
        parts = [f"{k[len(label) + 2:]} x{v}" for k, v in self.counts.items()
                 if k.startswith(label + ": ")]
        return ", ".join(parts) if parts else "no rows"


def screen(rej: Rejects, label: str, t: NDArray[np.float64], values: NDArray[np.float64],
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
            drop((t < MIN_UNIX_S) | (t >= MAX_UNIX_S), TIME_RANGE_REASON)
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


def no_rows(label: str, what: str, n_read: int, rej: Rejects) -> BadInputError:
    """The error for a file of `n_read` `what` rows none of which was kept (to be raised)."""
    if n_read == 0:
        return BadInputError(f"no {what} rows (the file has only a header)", path=label,
                             fix="record again with this sensor enabled, or delete the file")
    fix = "check the file; every row was skipped"
    if rej.counts.get(f"{label}: {TIME_RANGE_REASON}", 0) == n_read:
        fix = ("times must be UTC (Sensor Logger: UNIX nanoseconds); check the phone's clock and"
               " the time column's unit")
    return BadInputError(f"no valid {what} rows: all {n_read} rejected ({rej.about(label)})",
                         path=label, fix=fix)


def check_units(name: str, xyz: NDArray[np.float64], label: str) -> None:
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


def check_gravity(s: Vector3Stream, fix: str) -> None:
    """An accelerometer that should include gravity must read |a| ~ 9.81 m/s^2 on average;
    `fix` is the advice when gravity seems missing."""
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


def vector(label: str, name: str, t: NDArray[np.float64], xyz: NDArray[np.float64],
           rej: Rejects, utc: bool = True) -> Vector3Stream:
    """A checked stream: units plausible, bad rows skipped and counted, at least one row left.

    `name` is the stream ("accelerometer", "gyroscope", "magnetometer", "gravity"); `utc` False
    skips the 1980..2100 check for relative times.
    """
    finite = np.isfinite(t) & np.isfinite(xyz).all(axis=1)
    check_units(name, xyz[finite], label)
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.linalg.norm(xyz, axis=1)  # inf where finite values overflow: too big too
        too_big = np.isfinite(xyz).all(axis=1) & ~(norms <= MAX_NORM[name])
    limit = {"gyroscope": "100 rad/s", "magnetometer": "10000 uT"}.get(name, "1000 g")
    keep = screen(rej, label, t, xyz, [(too_big, f"norm > {limit}")], utc)
    if keep.size == 0:
        raise no_rows(label, name, t.size, rej)
    return Vector3Stream(name, t[keep], xyz[keep], UNITS[name], label)


def fixes(label: str, t: NDArray[np.float64], lat: NDArray[np.float64],
          lon: NDArray[np.float64], h: NDArray[np.float64], hacc: NDArray[np.float64],
          vacc: NDArray[np.float64], speed: NDArray[np.float64], bearing: NDArray[np.float64],
          rej: Rejects, utc: bool = True,
          checks: Iterable[tuple[NDArray[np.bool_], str]] = ()) -> GnssFixes:
    """Checked fixes: bad rows skipped and counted; unknown optional values set to NaN.

    A horizontal accuracy <= 0 marks an invalid fix (Sensor Logger writes -1), so does a height
    outside `HEIGHT_RANGE_M` (NaN, unknown, is kept); a negative vertical accuracy, speed or
    bearing (apps write -1) means "unknown" and becomes NaN.  `checks` are the reader's own
    bad-row masks, applied first.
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
        keep = screen(rej, label, t, np.column_stack([lat, lon]), more, utc)
        if keep.size == 0:
            raise no_rows(label, "location", t.size, rej)
        vacc = np.where(vacc > 0, vacc, np.nan)
        speed = np.where(speed >= 0, speed, np.nan)
        bearing = np.where(bearing >= 0, np.mod(bearing, 360.0), np.nan)
        h = np.where(np.isfinite(h), h, np.nan)
        hacc = np.where(np.isfinite(hacc), hacc, np.nan)
    return GnssFixes(t[keep], lat[keep], lon[keep], h[keep], hacc[keep], vacc[keep],
                     speed[keep], bearing[keep], label)


def count_bad_field_rows(tables: Iterable[Table], rej: Rejects) -> None:
    """Count the rows `parse_csv` dropped for a wrong number of fields (a truncated file)."""
    for tb in tables:
        rej.add(tb.label, "wrong number of fields (truncated row?)", tb.bad_field_count)


def finish(log: SensorLog, rej: Rejects) -> SensorLog:
    """`log` with `rej`'s counts as its `rejected` (each logged as a warning) and `unused` (as
    information), and a summary line logged."""
    log.rejected = dict(rej.counts)
    log.unused = dict(rej.unused)
    for key, n in log.rejected.items():
        logger.warning("skipped %d row(s) of %s", n, key)
    for key, n in log.unused.items():
        logger.info("not used: %d row(s) of %s", n, key)
    logger.info("read %s log %s: %s", log.format, log.source, ", ".join(
        [f"{s.name} {len(s)}" for s in log.streams()]
        + ([f"gnss {len(log.gnss)}"] if log.gnss is not None else [])) or "no streams")
    return log
