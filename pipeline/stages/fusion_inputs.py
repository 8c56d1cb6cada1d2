"""The fuse stage's inputs: the project's logs read and calibrated (:func:`load_log`) into a
:class:`FusionInputs`, and the measurements made of them in the fusion's local frame (GNSS in
ENU about the first fix, :func:`gnss_enu`; the fixes' speed and bearing as velocities; the
compass headings; geotags and SfM camera centres as more position fixes).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray

from fusion_core import Headings, PositionFixes
from fusion_core.graph import VelocityFixes
from pipeline.errors import BadInputError
from pipeline.io import GnssFixes, read_logs
from pipeline.project import Project
from pipeline.stages.calibration import Calibration, read_calibration
from pipeline.stages.fuse_types import FuseOptions
from pipeline.stages.headings import (
    DATED_FROM_UNIX_S,
    declination_deg,
    magnetometer_headings,
    orientation_headings,
    undated_declination_time_s,
)

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: GNSS speed and bearing count as a velocity measurement from this speed on (below it the
#: bearing of a phone is noise), with these one-sigmas (the logs give no usable accuracy)
GNSS_VELOCITY_MIN_SPEED_M_S = 2.0
GNSS_SPEED_SIGMA_M_S = 0.5
GNSS_BEARING_SIGMA_DEG = 10.0

#: 68 % radius of a 2-D Gaussian (what phones report as horizontal accuracy) per axis sigma
HORIZONTAL_ACCURACY_PER_SIGMA = float(np.sqrt(-2.0 * np.log(0.32)))

#: a timed vector stream: (times UTC unix s, (n, 3) or (n, 4) values)
Stream = tuple[NDArray[np.float64], NDArray[np.float64]]


@dataclass(eq=False)
class FusionInputs:
    """What a fusion fuses (times UTC unix seconds): the log's streams, calibrated, as
    :func:`load_log` reads them, and what the run adds to them.

    ``accel`` / ``gyro`` / ``magnetometer``: ``(t_s, xyz)``; ``orientation``: ``(t_s, wxyz)``;
    ``gnss``: the log's fixes.  ``geotags`` (``t_s`` on the log's clock, ``lat_deg``,
    ``lon_deg``, ``h_m``, ``accuracy_m``: see :func:`with_geotags`), ``headings`` (``t_s``,
    ``heading_rad``, ``sigma_rad``, ``source``, ``outlier_prob``: e.g. the georeferenced SfM
    cameras') and ``positions`` (``t_s``, ``enu_m``, ``sigma_m`` about ``origin``,
    ``outlier_prob``: the georeferenced SfM camera centres) are the run's, None when absent.
    """

    accel: Stream | None = None
    gyro: Stream | None = None
    gnss: GnssFixes | None = None
    magnetometer: Stream | None = None
    orientation: Stream | None = None
    geotags: dict[str, Any] | None = None
    headings: dict[str, Any] | None = None
    positions: dict[str, Any] | None = None

    def with_extras(self, *, geotags: dict[str, Any] | None = None,
                    headings: dict[str, Any] | None = None,
                    positions: dict[str, Any] | None = None) -> FusionInputs:
        """These streams with the run's geotags, headings and positions (None: none)."""
        return replace(self, geotags=geotags, headings=headings, positions=positions)


def pick_stream(logs: list, attr: str) -> Any:
    """The stream of that kind (a log attribute: ``accelerometer``, ``gnss``, ...) with the most
    samples among the logs, or None."""
    best = None
    for lg in logs:
        s = getattr(lg, attr, None)
        if s is None:
            continue
        if best is None or s.t_s.size > best.t_s.size:
            best = s
    return best


def load_log(project: Project) -> tuple[FusionInputs, dict[str, Any]]:
    """Read and calibrate the project's logs: the streams (UTC seconds) and a report part."""
    if not project.sensors_dir.is_dir():
        raise BadInputError("no sensors/ folder", path=str(project.root),
                            fix="put the phone's sensor log (Sensor Logger, phyphox, GnssLogger, "
                                "GPX or NMEA) in PROJECT/sensors/")
    errors: list[BadInputError] = []
    logs = read_logs(project.sensors_dir, errors=errors)
    if not logs and errors:
        raise errors[0]
    if not logs:
        raise BadInputError("no sensor log found", path=str(project.sensors_dir),
                            fix="export the log from the phone app into this folder")
    for e in errors:
        log.warning("skipped %s", e)
    cal = (read_calibration(project.calibration_path) if project.calibration_path.exists()
           else Calibration())
    acc = pick_stream(logs, "accelerometer")
    gyr = pick_stream(logs, "gyroscope")
    gnss = pick_stream(logs, "gnss")
    mag = pick_stream(logs, "magnetometer")
    with_ori = [lg for lg in logs
                if lg.orientation_t_s is not None and lg.orientation_wxyz is not None]
    ori = max(with_ori, key=_orientation_count, default=None)
    orientation = None
    if ori is not None and ori.orientation_t_s is not None and ori.orientation_wxyz is not None:
        orientation = (ori.orientation_t_s, ori.orientation_wxyz)
    streams = FusionInputs(
        accel=None if acc is None else (acc.t_s, cal.apply_accel(acc.xyz)),
        gyro=None if gyr is None else (gyr.t_s, cal.apply_gyro(gyr.xyz)),
        gnss=gnss,
        magnetometer=None if mag is None else (mag.t_s, mag.xyz),
        orientation=orientation,
    )
    part = {
        "logs": [{"format": lg.format, "source": str(lg.source),
                  "time_is_utc": bool(lg.time_is_utc)} for lg in logs],
        "rows_rejected": _summed(lg.rejected for lg in logs),
        "rows_unused": _summed(lg.unused for lg in logs),
        "files_skipped": [str(e) for e in errors],
        "calibration": "calibration.toml" if project.calibration_path.exists() else "none",
    }
    return streams, part


def _summed(counts: Any) -> dict[str, int]:
    """Row counts keyed "<file>: <reason>", summed over the logs."""
    out: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            out[k] = out.get(k, 0) + int(v)
    return out


def _orientation_count(lg: Any) -> int:
    return 0 if lg.orientation_t_s is None else int(lg.orientation_t_s.size)


def gnss_enu(gnss: GnssFixes, options: FuseOptions
             ) -> tuple[dict[str, float], NDArray[np.float64], NDArray[np.float64]]:
    """The fixes as the fusion sees them: the ENU origin (the first fix; a missing height is
    0), the fixes in ENU metres about it, and their one-sigma per axis (the reported
    horizontal accuracy, a 68 % radius, over ``HORIZONTAL_ACCURACY_PER_SIGMA``, else
    ``options.default_gnss_accuracy_m``; the vertical accuracy, else 1.5x the horizontal; 1e4 m
    up for a fix without a height)."""
    h = np.where(np.isfinite(gnss.h_m), gnss.h_m, 0.0)
    origin = {"lat_deg": float(gnss.lat_deg[0]), "lon_deg": float(gnss.lon_deg[0]),
              "h_m": float(h[0])}
    e, n, u = pymap3d.geodetic2enu(gnss.lat_deg, gnss.lon_deg, h, origin["lat_deg"],
                                   origin["lon_deg"], origin["h_m"])
    enu = np.column_stack([e, n, u])
    hacc = np.where(np.isfinite(gnss.horizontal_accuracy_m) & (gnss.horizontal_accuracy_m > 0),
                    gnss.horizontal_accuracy_m, options.default_gnss_accuracy_m)
    sig_h = hacc / HORIZONTAL_ACCURACY_PER_SIGMA
    vacc = gnss.vertical_accuracy_m
    sig_v = np.where(np.isfinite(vacc) & (vacc > 0), vacc, 1.5 * hacc)
    sig_v = np.where(np.isfinite(gnss.h_m), sig_v, 1e4)
    return origin, enu, np.column_stack([sig_h, sig_h, sig_v])


def with_geotags(gnss: GnssFixes | None, geotags: dict[str, Any] | None) -> GnssFixes | None:
    """The log's GNSS fixes with the photos' geotags added as more fixes at the photos'
    capture times (log clock): each photo then has a rigid body of its own, and its geotag is a
    constant node on it.  ``geotags``: ``t_s, lat_deg, lon_deg, h_m, accuracy_m`` arrays."""
    if not geotags or not len(geotags["t_s"]) or gnss is None:
        return gnss
    t = np.asarray(geotags["t_s"], dtype=float)
    keep = np.isfinite(t) & ~np.isin(t, gnss.t_s)
    if not keep.any():
        return gnss
    n = int(keep.sum())
    nan = np.full(n, np.nan)
    cols = {
        "t_s": (gnss.t_s, t[keep]),
        "lat_deg": (gnss.lat_deg, np.asarray(geotags["lat_deg"], dtype=float)[keep]),
        "lon_deg": (gnss.lon_deg, np.asarray(geotags["lon_deg"], dtype=float)[keep]),
        "h_m": (gnss.h_m, np.asarray(geotags["h_m"], dtype=float)[keep]),
        "horizontal_accuracy_m": (gnss.horizontal_accuracy_m,
                                  np.asarray(geotags["accuracy_m"], dtype=float)[keep]),
        "vertical_accuracy_m": (gnss.vertical_accuracy_m, nan),
        "speed_m_s": (gnss.speed_m_s, nan),
        "bearing_deg": (gnss.bearing_deg, nan),
    }
    merged = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.argsort(merged["t_s"], kind="stable")
    return GnssFixes(**{k: v[order] for k, v in merged.items()},
                     source=f"{gnss.source} + {n} photo geotags")


def with_positions(fixes: PositionFixes, positions: dict[str, Any], origin: dict[str, float],
                   t0: float) -> PositionFixes:
    """The fixes with more position constant nodes (ENU about ``positions["origin"]``, moved
    into this fusion's frame when the origins differ).  One stream has one outlier
    probability: the larger of the two is kept."""
    enu = np.asarray(positions["enu_m"], dtype=float)
    o = positions.get("origin", origin)
    if o != origin:
        lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], o["lat_deg"],
                                           o["lon_deg"], o["h_m"])
        enu = np.column_stack(pymap3d.geodetic2enu(lat, lon, h, origin["lat_deg"],
                                                   origin["lon_deg"], origin["h_m"]))
    t = np.asarray(positions["t_s"], dtype=float) - t0
    keep = np.isfinite(t) & ~np.isin(t, fixes.t_s)
    t_all = np.concatenate([fixes.t_s, t[keep]])
    order = np.argsort(t_all, kind="stable")
    return PositionFixes(
        t_all[order], np.vstack([fixes.enu_m, enu[keep]])[order],
        np.vstack([fixes.sigma_m, np.asarray(positions["sigma_m"], dtype=float)[keep]])[order],
        outlier_prob=max(fixes.outlier_prob, float(positions.get("outlier_prob", 0.05))))


def compass_headings(streams: FusionInputs, origin: dict[str, float], t0: float
                     ) -> tuple[Headings | None, str]:
    """Heading constant nodes from the phone's own orientation stream (Android rotation
    vector) or else its magnetometer (tilt-compensated with the accelerometer), magnetic
    north turned to true north with the World Magnetic Model's declination; and their source
    for the report ("" when there are none)."""
    ori, mag, acc = streams.orientation, streams.magnetometer, streams.accel
    if ori is None and (mag is None or acc is None):
        return None, ""
    src = "phone orientation stream (rotation vector)" if ori is not None else "magnetometer"
    first = ori if ori is not None else mag
    t_first = float(first[0][0]) if first is not None else 0.0
    when = ""
    if t_first < DATED_FROM_UNIX_S:
        # a log with only relative time (phyphox without meta/time.csv): the declination of
        # the newest WMM release's epoch, not of 1970 (WMM-2010 extrapolated 40 years back)
        t_first = undated_declination_time_s()
        day = datetime.fromtimestamp(t_first, tz=UTC)
        log.info("the log's times are not dated: the declination is WMM's at %s",
                 day.date().isoformat())
        when = f" {day.year}: the log's times are not dated"
    dec = float(np.radians(declination_deg(origin["lat_deg"], origin["lon_deg"], origin["h_m"],
                                           t_first)))
    if ori is not None:
        h = orientation_headings(ori[0], ori[1], dec)
    elif mag is not None and acc is not None:
        h = magnetometer_headings(mag[0], mag[1], acc[0], acc[1], dec)
    if h.t_s.size == 0:
        return None, ""
    return (Headings(h.t_s - t0, h.heading_rad, h.sigma_rad, h.outlier_prob),
            f"{src}, declination {np.degrees(dec):+.2f} deg (WMM{when})")


def gnss_velocities(gnss: GnssFixes | None, t0: float) -> VelocityFixes | None:
    """The fixes' speed and bearing (Doppler, on phones) as horizontal velocity measurements
    where the speed is at least GNSS_VELOCITY_MIN_SPEED_M_S; the vertical is left free."""
    if gnss is None:
        return None
    sp, br = gnss.speed_m_s, gnss.bearing_deg
    ok = np.isfinite(sp) & np.isfinite(br) & (sp >= GNSS_VELOCITY_MIN_SPEED_M_S)
    if not ok.any():
        return None
    b = np.radians(br[ok])
    v = np.column_stack([sp[ok] * np.sin(b), sp[ok] * np.cos(b), np.zeros(int(ok.sum()))])
    cross = sp[ok] * np.radians(GNSS_BEARING_SIGMA_DEG)
    s_h = np.sqrt(GNSS_SPEED_SIGMA_M_S**2 + cross**2)
    sig = np.column_stack([s_h, s_h, np.full(s_h.size, 1e3)])
    return VelocityFixes(gnss.t_s[ok] - t0, v, sig)
