"""Heading measurements for the fusion from the magnetometer and from the phone's orientation.

The fusion's heading rho is defined by ``world_from_device = Rz(rho) tilt_from_up(R^T e_z)``
(:func:`fusion_core.rotation.heading_of`): world = ENU (x east, y north, z up), device = Android
axes (x right, y up the screen, z out of the screen).  rho is counter-clockwise about up, so for
a phone lying flat it is the angle of its right edge (device x) from east, and the top of the
phone (device y) points at compass azimuth ``-rho`` (clockwise from true north).

Declination D (degrees east of true north, from the World Magnetic Model) turns magnetic into
true: magnetic north lies at compass azimuth +D, so a world frame whose y axis is magnetic north
is ``world_true_from_world_mag = Rz(-D)`` and

    rho_true = rho_mag - D.

The three entry points:

* :func:`declination_deg` -- D from WMM (the ``pygeomag`` port of NOAA's model);
* :func:`magnetometer_headings` -- a tilt-compensated compass, windowed;
* :func:`orientation_headings` -- the heading of the phone's own orientation estimate (Sensor
  Logger's Orientation.csv on Android: the rotation vector, magnetic north).
"""

from __future__ import annotations

import logging
import math
from datetime import UTC, datetime
from functools import cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pygeomag import GeoMag

from fusion_core.graph import Headings
from fusion_core.rotation import G, heading_of, tilt_from_up, wrap_angle

__all__ = [
    "declination_deg",
    "magnetometer_headings",
    "matrix_from_quat",
    "orientation_headings",
]

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: one-sigma floor of a compass heading (rad): phone magnetometers are calibrated to a few
#: degrees at best and the field near buildings, cars and desks is disturbed by more
COMPASS_SIGMA_FLOOR_RAD = math.radians(10.0)
#: one sigma (rad) at least of a window whose field departs from the log's typical field
DISTURBED_SIGMA_RAD = math.radians(30.0)
#: a window's mean |B| further than this fraction from the log's median |B| is disturbed ...
FIELD_NORM_TOLERANCE = 0.20
#: ... and so is one whose dip angle departs from the log's median dip by more than this (rad)
DIP_TOLERANCE_RAD = math.radians(10.0)
#: a window departing by more than this multiple of either tolerance is skipped, not inflated
SKIP_FACTOR = 2.0
#: windows whose mean specific force differs from g by more than this (m/s^2) are skipped: the
#: accelerometer then does not give the up direction
ACCEL_NORM_TOLERANCE_M_S2 = 1.5
#: windows whose horizontal field is below this fraction of |B| (dip steeper than ~84 degrees,
#: near the magnetic poles) give no usable heading
MIN_HORIZONTAL_FRACTION = 0.1
#: fewest samples of each stream in a window
MIN_WINDOW_SAMPLES = 3
#: outlier probability of a compass heading: indoors and near vehicles the field is often off
COMPASS_OUTLIER_PROB = 0.2
#: one sigma (rad) and outlier probability of the phone's own orientation heading
ORIENTATION_SIGMA_RAD = math.radians(10.0)
ORIENTATION_OUTLIER_PROB = 0.1
#: WMM releases pygeomag ships, by first year of validity (each is valid for 5 years)
_WMM_EPOCHS = (2010, 2015, 2020, 2025)
_WMM_FILES = {2010: "wmm/WMM_2010.COF", 2015: "wmm/WMM_2015v2.COF", 2020: "wmm/WMM_2020.COF",
              2025: "wmm/WMM_2025.COF"}
#: WMM's altitude range, km
_WMM_ALT_KM = (-1.0, 850.0)


# ----------------------------------------------------------------------------- declination
@cache
def _geomag(epoch: int) -> GeoMag:
    """The WMM release of `epoch`, its coefficients loaded once."""
    return GeoMag(coefficients_file=_WMM_FILES[epoch])


def _decimal_year(t_unix_s: float) -> float:
    """UTC unix seconds -> decimal year (2025.5 is mid-2025), as WMM takes time."""
    dt = datetime.fromtimestamp(t_unix_s, tz=UTC)
    start = datetime(dt.year, 1, 1, tzinfo=UTC).timestamp()
    end = datetime(dt.year + 1, 1, 1, tzinfo=UTC).timestamp()
    return dt.year + (t_unix_s - start) / (end - start)


#: times before this (2000-01-01 UTC) are not dates: a log with only relative time
DATED_FROM_UNIX_S = 946684800.0


def undated_declination_time_s() -> float:
    """The time at which an undated log's declination is taken: the newest WMM release's
    epoch (its first day), so that the answer does not depend on the day it is computed."""
    return datetime(_WMM_EPOCHS[-1], 1, 1, tzinfo=UTC).timestamp()


def declination_deg(lat_deg: float, lon_deg: float, h_m: float, t_unix_s: float) -> float:
    """Magnetic declination (degrees, east of true north positive) from the World Magnetic Model.

    Uses ``pygeomag``'s port of NOAA's WMM with the release valid at the date (WMM-2010 ...
    WMM-2025, each valid five years).  Before 2010 or from 2030 on, the nearest release is
    extrapolated (a warning is logged): the secular variation makes that wrong by ~0.1 degree
    per year at mid latitudes.

    Parameters
    ----------
    lat_deg : geodetic latitude, degrees, -90 <= lat_deg <= 90
    lon_deg : longitude, degrees east (any value; wrapped to -180..180)
    h_m : height above the WGS84 ellipsoid, m (clipped to WMM's -1 .. 850 km)
    t_unix_s : time, UTC unix seconds

    Raises
    ------
    ValueError : latitude out of range, or a non-finite input
    """
    vals = (lat_deg, lon_deg, h_m, t_unix_s)
    if not all(math.isfinite(float(v)) for v in vals):
        raise ValueError(f"declination_deg: inputs must be finite, got {vals}")
    if not -90.0 <= lat_deg <= 90.0:
        raise ValueError(f"declination_deg: need -90 <= latitude <= 90, got {lat_deg}")
    lon = (float(lon_deg) + 180.0) % 360.0 - 180.0
    alt_km = min(max(float(h_m) / 1000.0, _WMM_ALT_KM[0]), _WMM_ALT_KM[1])
    year = _decimal_year(float(t_unix_s))
    epoch = max((e for e in _WMM_EPOCHS if e <= year), default=_WMM_EPOCHS[0])
    outside = not epoch <= year < epoch + 5
    if outside:
        logger.warning("declination for %.2f: outside WMM's years 2010..2030, extrapolating "
                       "WMM-%d", year, epoch)
    res = _geomag(epoch).calculate(glat=float(lat_deg), glon=lon, alt=alt_km, time=year,
                                   allow_date_outside_lifespan=outside)
    return float(res.d)


# ----------------------------------------------------------------------------- helpers
def matrix_from_quat(wxyz: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) = (w, x, y, z), Hamilton
    convention, normalised first: the inverse of :func:`fusion_core.rotation.quat_from_matrix`.

    For Android's rotation vector (and Sensor Logger's Orientation.csv on Android) the result is
    world_from_device with world = (east, magnetic north, up).
    """
    q = np.asarray(wxyz, dtype=float)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have shape (..., 4), got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~(n > 0)) or not np.all(np.isfinite(q)):
        raise ValueError("quaternions must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _windows(t_s: NDArray[np.float64], t0: float, dt: float, n: int) -> NDArray[np.int64]:
    """Window index of each time (windows [t0 + k dt, t0 + (k+1) dt)); -1 outside 0..n-1."""
    k = np.floor((t_s - t0) / dt).astype(np.int64)
    return np.where((k >= 0) & (k < n), k, -1)


def _window_means(k: NDArray[np.int64], x: NDArray[np.float64], n: int
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-window sample counts (n,) and means (n, d) of x (m, d); NaN means where empty."""
    inside = k >= 0
    kk = k[inside]
    xx = x[inside]
    cnt = np.bincount(kk, minlength=n).astype(float)
    sums = np.stack([np.bincount(kk, weights=xx[:, j], minlength=n) for j in range(x.shape[1])],
                    -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return cnt, sums / cnt[:, None]


def _check_stream(name: str, t_s: ArrayLike, xyz: ArrayLike
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(xyz, dtype=float)
    if t.ndim != 1 or v.shape != (t.size, 3):
        raise ValueError(f"{name}: expected times (n,) and values (n, 3), got {t.shape} and "
                         f"{v.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise ValueError(f"{name}: values must be finite")
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise ValueError(f"{name}: times must be non-decreasing")
    return t, v


def _check_rate(rate_hz: float) -> float:
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    return 1.0 / rate_hz


def _empty(outlier_prob: float) -> Headings:
    return Headings(np.zeros(0), np.zeros(0), np.zeros(0), outlier_prob)


# ----------------------------------------------------------------------------- magnetometer
def magnetometer_headings(
    mag_t_s: ArrayLike,
    mag_uT: ArrayLike,
    accel_t_s: ArrayLike,
    accel_m_s2: ArrayLike,
    declination_rad: float,
    rate_hz: float = 1.0,
    *,
    sigma_floor_rad: float = COMPASS_SIGMA_FLOOR_RAD,
    disturbed_sigma_rad: float = DISTURBED_SIGMA_RAD,
    field_norm_tolerance: float = FIELD_NORM_TOLERANCE,
    dip_tolerance_rad: float = DIP_TOLERANCE_RAD,
    accel_norm_tolerance_m_s2: float = ACCEL_NORM_TOLERANCE_M_S2,
    outlier_prob: float = COMPASS_OUTLIER_PROB,
) -> Headings:
    """Headings (true north) of world_from_device from a tilt-compensated compass.

    Physics.  In the device frame the accelerometer reads the specific force f = R^T (a - g_w),
    which at rest (or averaged over a step cycle) is +g along world up: u = f / |f| = R^T e_z.
    The magnetometer reads m = R^T B_w, the Earth's field B_w = |B| (cos I sin D, cos I cos D,
    -sin I) in ENU, with dip I (positive down) and declination D.  Removing the vertical part,
    m_h = m - (m . u) u, leaves the horizontal field, which points at magnetic north.  Levelling
    it with T = tilt_from_up(u) (the rotation that takes u to e_z; R = Rz(rho) T) gives a
    horizontal vector v = T m_h = Rz(-rho) R m_h at angle alpha = atan2(v_y, v_x), while magnetic
    north lies at angle pi/2 - D counter-clockwise from east, so

        rho = pi/2 - D - alpha.

    Procedure.  Samples are grouped in windows of 1 / rate_hz seconds from the first
    magnetometer sample.  Per window: up from the mean specific force, the heading from the mean
    field, and its dip angle asin(-(m . u) / |m|).  A window is skipped when it has fewer than
    3 samples of either stream, when | |mean f| - g | > ``accel_norm_tolerance_m_s2`` (the phone
    accelerates: tilt unknown), or when the horizontal field is < 10 % of |B| (near the magnetic
    poles).  Local disturbances (steel, electronics, typical indoors) change the field's size and
    dip: a window whose mean |m| departs from the log's median |m| by more than
    ``field_norm_tolerance`` (relative), or whose dip departs from the median dip of the usable
    windows by more than ``dip_tolerance_rad``, gets sigma >= ``disturbed_sigma_rad``; one that
    departs by more than twice either tolerance is skipped.  A sustained horizontal acceleration
    a tilts the apparent up by atan(a / g) but changes |f| only to second order, so it is caught
    only beyond ~5.6 m/s^2 (a car braking, not a walk, whose steps cancel in a 1 s mean).

    Sigma.  sigma^2 = floor^2 + s_rho^2 + (tan(I) s_u)^2, with s_rho the circular standard
    deviation of the per-sample headings in the window (each sample's field levelled with the
    window's up; not divided by sqrt(n), as within-window scatter is mostly real rotation and
    disturbance, not white noise), s_u the standard error (rad) of the window's up direction (a
    tilt error d moves the heading by up to d tan(I)), and the floor ``sigma_floor_rad`` (10 deg).

    Parameters
    ----------
    mag_t_s : (n,) magnetometer times, s, non-decreasing
    mag_uT : (n, 3) calibrated field in the device frame, uT (any unit: only directions and
        ratios are used)
    accel_t_s : (m,) accelerometer times, s, on the same clock
    accel_m_s2 : (m, 3) specific force INCLUDING gravity, device frame, m/s^2 (+9.81 up at rest)
    declination_rad : magnetic declination, rad, east positive (:func:`declination_deg`)
    rate_hz : output rate, Hz (> 0): one heading per window of 1 / rate_hz s
    sigma_floor_rad, disturbed_sigma_rad, field_norm_tolerance, dip_tolerance_rad,
    accel_norm_tolerance_m_s2 : see above
    outlier_prob : the measurements' outlier probability (0.2: indoor fields are often off)

    Returns
    -------
    Headings at the mean magnetometer time of each kept window (empty when none is kept).
    """
    tm, m = _check_stream("magnetometer", mag_t_s, mag_uT)
    ta, f = _check_stream("accelerometer", accel_t_s, accel_m_s2)
    dt = _check_rate(rate_hz)
    if not math.isfinite(declination_rad):
        raise ValueError(f"declination_rad must be finite, got {declination_rad}")
    if tm.size == 0 or ta.size == 0:
        return _empty(outlier_prob)
    t0 = float(tm[0])
    n_win = int(math.floor((float(tm[-1]) - t0) / dt)) + 1
    km = _windows(tm, t0, dt, n_win)
    ka = _windows(ta, t0, dt, n_win)
    m_norm = np.linalg.norm(m, axis=1)
    f_norm = np.linalg.norm(f, axis=1)
    n_m, m_mean = _window_means(km, m, n_win)
    _, t_mean = _window_means(km, tm[:, None], n_win)
    _, m_norm_mean = _window_means(km, m_norm[:, None], n_win)
    n_a, f_mean = _window_means(ka, f, n_win)
    ok_a = f_norm > 0
    _, f_dir_mean = _window_means(np.where(ok_a, ka, -1),
                                  f / np.where(ok_a, f_norm, 1.0)[:, None], n_win)

    enough = (n_m >= MIN_WINDOW_SAMPLES) & (n_a >= MIN_WINDOW_SAMPLES)
    f_mean_norm = np.linalg.norm(np.nan_to_num(f_mean), axis=1)
    still = enough & (np.abs(f_mean_norm - G) <= accel_norm_tolerance_m_s2)
    w = np.flatnonzero(still)
    n_accel_skipped = int(enough.sum() - w.size)
    if w.size == 0:
        logger.info("magnetometer headings: no usable window (%d of %d with too few samples, "
                    "%d accelerating)", int((~enough).sum()), n_win, n_accel_skipped)
        return _empty(outlier_prob)

    u = f_mean[w] / f_mean_norm[w, None]  # device-frame up, u = R^T e_z
    mw = m_mean[w]
    mw_norm = np.linalg.norm(mw, axis=1)
    m_up = np.einsum("ij,ij->i", mw, u)
    mh = mw - m_up[:, None] * u  # m_h = m - (m . u) u
    horiz = np.linalg.norm(mh, axis=1) >= MIN_HORIZONTAL_FRACTION * mw_norm
    dip = np.arcsin(np.clip(-m_up / mw_norm, -1.0, 1.0))  # positive: field points down
    T = tilt_from_up(u)  # T u = e_z
    v = np.einsum("kij,kj->ki", T, mh)  # v = T m_h, horizontal
    alpha = np.arctan2(v[:, 1], v[:, 0])
    rho = wrap_angle(np.pi / 2 - declination_rad - alpha)  # rho = pi/2 - D - alpha

    # per-sample headings with the window's up: circular scatter
    slot = np.full(n_win, -1, dtype=np.int64)
    slot[w] = np.arange(w.size)
    js = slot[np.where(km >= 0, km, 0)]
    js = np.where(km >= 0, js, -1)
    sel = js >= 0
    ji = js[sel]
    ms = m[sel]
    ms_up = np.einsum("ij,ij->i", ms, u[ji])
    vs = np.einsum("kij,kj->ki", T[ji], ms - ms_up[:, None] * u[ji])
    rho_s = np.pi / 2 - declination_rad - np.arctan2(vs[:, 1], vs[:, 0])
    cnt_s = np.bincount(ji, minlength=w.size).astype(float)
    c = np.bincount(ji, weights=np.cos(rho_s - rho[ji]), minlength=w.size)
    s = np.bincount(ji, weights=np.sin(rho_s - rho[ji]), minlength=w.size)
    r_bar = np.clip(np.hypot(c, s) / np.maximum(cnt_s, 1.0), 1e-12, 1.0)
    scatter = np.sqrt(-2.0 * np.log(r_bar))  # circular standard deviation
    # standard error of the up direction: spread of the unit specific force / sqrt(n)
    r_f = np.clip(np.linalg.norm(f_dir_mean[w], axis=1), 1e-12, 1.0)
    tilt_se = np.sqrt(-2.0 * np.log(r_f)) / np.sqrt(n_a[w])
    tilt_term = np.abs(np.tan(np.clip(dip, -1.4, 1.4))) * tilt_se
    sigma = np.sqrt(sigma_floor_rad**2 + scatter**2 + tilt_term**2)

    # local disturbances: field size against the log's median, dip against the median dip
    median_norm = float(np.median(m_norm))
    norm_dev = np.abs(m_norm_mean[w, 0] / median_norm - 1.0) if median_norm > 0 else np.full(
        w.size, np.inf)
    median_dip = float(np.median(dip[horiz])) if np.any(horiz) else 0.0
    dip_dev = np.abs(dip - median_dip)
    disturbed = (norm_dev > field_norm_tolerance) | (dip_dev > dip_tolerance_rad)
    too_far = ((norm_dev > SKIP_FACTOR * field_norm_tolerance)
               | (dip_dev > SKIP_FACTOR * dip_tolerance_rad))
    sigma = np.where(disturbed, np.maximum(sigma, disturbed_sigma_rad), sigma)
    keep = horiz & ~too_far & np.isfinite(sigma) & np.isfinite(rho)
    logger.info("magnetometer headings: %d of %d windows kept (%d too few samples, %d "
                "accelerating, %d near-vertical field, %d disturbed and skipped, %d disturbed "
                "with sigma >= %.0f deg)", int(keep.sum()), n_win, int((~enough).sum()),
                n_accel_skipped, int((~horiz).sum()), int((horiz & too_far).sum()),
                int((keep & disturbed).sum()), math.degrees(disturbed_sigma_rad))
    return Headings(t_mean[w, 0][keep], rho[keep], sigma[keep], outlier_prob)


# ----------------------------------------------------------------------------- orientation
def orientation_headings(
    t_s: ArrayLike,
    wxyz: ArrayLike,
    declination_rad: float,
    rate_hz: float = 1.0,
    *,
    sigma_rad: float = ORIENTATION_SIGMA_RAD,
    outlier_prob: float = ORIENTATION_OUTLIER_PROB,
) -> Headings:
    """Headings (true north) of the phone's own orientation estimate, decimated to rate_hz.

    ``wxyz`` are Hamilton quaternions of world_mag_from_device, world_mag = (east, magnetic
    north, up): Android's rotation vector, which Sensor Logger logs on Android as
    Orientation.csv (its yaw/pitch/roll columns are ``SensorManager.getOrientation`` of this
    matrix; azimuth = atan2(R[0,1], R[1,1]) = angle of device y clockwise from magnetic north).
    Each sample's heading is ``heading_of(R) - declination`` (rho_true = rho_mag - D); the
    samples of each window of 1 / rate_hz s are averaged on the circle, at their mean time.

    iOS logs (CoreMotion attitude, true north, its own reference frame) are not this convention.

    Parameters
    ----------
    t_s : (n,) times, s, non-decreasing
    wxyz : (n, 4) quaternions (w, x, y, z), normalised here
    declination_rad : magnetic declination, rad, east positive; 0 if the stream is already
        referenced to true north
    rate_hz : output rate, Hz (> 0)
    sigma_rad : one sigma of each heading, rad (10 deg: the phone's fusion of its own compass)
    outlier_prob : the measurements' outlier probability
    """
    t = np.asarray(t_s, dtype=float)
    q = np.asarray(wxyz, dtype=float)
    if t.ndim != 1 or q.shape != (t.size, 4):
        raise ValueError(f"orientation: expected times (n,) and quaternions (n, 4), got "
                         f"{t.shape} and {q.shape}")
    if not np.all(np.isfinite(t)) or (t.size > 1 and np.any(np.diff(t) < 0)):
        raise ValueError("orientation: times must be finite and non-decreasing")
    if not (math.isfinite(declination_rad) and math.isfinite(sigma_rad) and sigma_rad > 0):
        raise ValueError("declination_rad must be finite and sigma_rad > 0")
    dt = _check_rate(rate_hz)
    if t.size == 0:
        return _empty(outlier_prob)
    rho = heading_of(matrix_from_quat(q)) - declination_rad  # rho_true = rho_mag - D
    t0 = float(t[0])
    n_win = int(math.floor((float(t[-1]) - t0) / dt)) + 1
    k = _windows(t, t0, dt, n_win)
    cnt, mean = _window_means(k, np.column_stack([t, np.cos(rho), np.sin(rho)]), n_win)
    have = cnt > 0
    heading = wrap_angle(np.arctan2(mean[have, 2], mean[have, 1]))
    return Headings(mean[have, 0], heading, np.full(int(have.sum()), sigma_rad), outlier_prob)
