"""Heading measurements from the magnetometer and the phone's orientation stream."""

from __future__ import annotations

import logging
import math
import shutil
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from fusion_core.rotation import G, exp_so3, heading_of, quat_from_matrix, rz
from pipeline.io import read_logs
from pipeline.stages.headings import (
    DISTURBED_SIGMA_RAD,
    declination_deg,
    magnetometer_headings,
    matrix_from_quat,
    orientation_headings,
)

REAL = Path(__file__).resolve().parents[2] / "data" / "real"

#: the synthetic Earth field of the brief: 50 uT, dip 60 deg, declination 10 deg east
FIELD_UT = 50.0
DIP_RAD = math.radians(60.0)
DECL_RAD = math.radians(10.0)
RATE_HZ = 50.0  # synthetic sensor rate
POSE_S = 10.0  # each synthetic pose is held this long
N_POSES = 12
MAX_TILT_RAD = math.radians(60.0)

max_noise_free_error_deg = 0.5
max_noisy_error_deg = 3.0
max_orientation_error_deg = 1e-6
max_declination_doc_error_deg = 0.01
max_declination_city_error_deg = 0.5
min_real_window_fraction = 0.8


def unix_s(year: int, month: int = 1, day: int = 1) -> float:
    return datetime(year, month, day, tzinfo=UTC).timestamp()


def decimal_year_unix_s(year: float) -> float:
    y = int(year)
    return unix_s(y) + (year - y) * (unix_s(y + 1) - unix_s(y))


def field_enu(decl_rad: float = DECL_RAD, dip_rad: float = DIP_RAD,
              field_uT: float = FIELD_UT) -> np.ndarray:
    """B_w = |B| (cos I sin D, cos I cos D, -sin I) in ENU."""
    return field_uT * np.array([math.cos(dip_rad) * math.sin(decl_rad),
                                math.cos(dip_rad) * math.cos(decl_rad), -math.sin(dip_rad)])


def random_poses(rng: np.random.Generator, n: int = N_POSES) -> np.ndarray:
    """world_from_device with uniform heading and tilt up to MAX_TILT_RAD about a random
    horizontal axis."""
    axis_angle = rng.uniform(-np.pi, np.pi, n)
    tilt = rng.uniform(0.0, MAX_TILT_RAD, n)
    axes = np.column_stack([np.cos(axis_angle), np.sin(axis_angle), np.zeros(n)])
    return rz(rng.uniform(-np.pi, np.pi, n)) @ exp_so3(axes * tilt[:, None])


def held_phone(poses: np.ndarray, field_w: np.ndarray | None = None):
    """Times, specific force and field of a phone held still in each pose for POSE_S s."""
    t = np.arange(0.0, POSE_S * len(poses), 1.0 / RATE_HZ)
    R = poses[(t // POSE_S).astype(int)]
    f = np.einsum("kji,j->ki", R, np.array([0.0, 0.0, G]))  # f = R^T (0, 0, g)
    b = field_enu() if field_w is None else field_w
    m = np.einsum("kji,j->ki", R, b)  # m = R^T B_w
    return t, f, m


def angle_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))))


def truth_at(poses: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    return heading_of(poses)[(t_s // POSE_S).astype(int)]


# ----------------------------------------------------------------------------- declination
def test_declination_matches_pygeomag_docs():
    # pygeomag's own docstring: the Space Needle, Seattle, WMM-2025 at 2025.25 and WMM-2010
    # at 2013.25 (so the release is picked by date)
    lat, lon = 47.6205, -122.3493
    assert declination_deg(lat, lon, 0.0, decimal_year_unix_s(2025.25)) == pytest.approx(
        15.065629638512593, abs=max_declination_doc_error_deg)
    assert declination_deg(lat, lon, 0.0, decimal_year_unix_s(2013.25)) == pytest.approx(
        16.415602225952366, abs=max_declination_doc_error_deg)


@pytest.mark.parametrize(("lat", "lon", "expected_deg"), [
    (-31.9523, 115.8613, -1.5),  # Perth, Australia, 2025
    (40.0150, -105.2705, 7.8),  # Boulder, Colorado, 2025
])
def test_declination_known_cities(lat, lon, expected_deg):
    assert declination_deg(lat, lon, 10.0, unix_s(2025, 6, 1)) == pytest.approx(
        expected_deg, abs=max_declination_city_error_deg)


def test_declination_outside_wmm_years_extrapolates(caplog):
    with caplog.at_level(logging.WARNING, logger="pipeline.stages.headings"):
        d = declination_deg(47.6205, -122.3493, 0.0, unix_s(2031, 6, 1))
    assert math.isfinite(d)
    assert "extrapolating" in caplog.text


@pytest.mark.parametrize("bad", [(91.0, 0.0, 0.0, unix_s(2025)),
                                 (0.0, 0.0, float("nan"), unix_s(2025))])
def test_declination_bad_input(bad):
    with pytest.raises(ValueError):
        declination_deg(*bad)


# ----------------------------------------------------------------------------- compass
def test_compass_noise_free_recovers_heading(rng):
    poses = random_poses(rng)
    t, f, m = held_phone(poses)
    h = magnetometer_headings(t, m, t, f, DECL_RAD)
    assert h.t_s.size == int(POSE_S * N_POSES)  # one a second, every window kept
    assert np.max(angle_error_deg(h.heading_rad, truth_at(poses, h.t_s))) < \
        max_noise_free_error_deg
    np.testing.assert_allclose(h.sigma_rad, math.radians(10.0), rtol=1e-3)
    assert h.outlier_prob == pytest.approx(0.2)


def test_compass_noisy_walking_recovers_heading(rng):
    poses = random_poses(rng)
    t, f, m = held_phone(poses)
    # steps: 2 Hz vertical bounce of +-2 m/s^2 (zero mean over each 1 s window), sensor noise
    R = poses[(t // POSE_S).astype(int)]
    bounce = 2.0 * np.sin(2 * np.pi * 2.0 * t + rng.uniform(0, 2 * np.pi))
    f = f + np.einsum("kji,j->ki", R, np.array([0.0, 0.0, 1.0])) * bounce[:, None]
    f = f + rng.normal(0.0, 0.05, f.shape)
    m = m + rng.normal(0.0, 0.5, m.shape)
    h = magnetometer_headings(t, m, t, f, DECL_RAD)
    assert h.t_s.size == int(POSE_S * N_POSES)
    err = angle_error_deg(h.heading_rad, truth_at(poses, h.t_s))
    assert np.max(err) < max_noisy_error_deg
    assert np.all(np.isfinite(h.sigma_rad)) and np.all(h.sigma_rad >= math.radians(10.0))


def test_compass_skips_accelerating_windows(rng):
    poses = random_poses(rng, 2)
    t, f, m = held_phone(poses)
    R = poses[(t // POSE_S).astype(int)]
    push = (t >= 3.0) & (t < 6.0)  # 3 s of 3 m/s^2 upwards (an elevator, a jump): |f| = 12.8
    up = np.einsum("kji,j->ki", R, np.array([0.0, 0.0, 3.0]))
    f = f + np.where(push[:, None], up, 0.0)
    h = magnetometer_headings(t, m, t, f, DECL_RAD)
    assert not np.any((h.t_s >= 3.0) & (h.t_s < 6.0))
    assert h.t_s.size == int(POSE_S * 2) - 3


def test_compass_disturbed_windows(rng):
    poses = random_poses(rng, 2)
    t, f, m = held_phone(poses)
    R = poses[(t // POSE_S).astype(int)]
    scale = np.ones(t.size)
    scale[(t >= 2.0) & (t < 3.0)] = 1.3  # |B| 30 % high: sigma inflated
    scale[(t >= 5.0) & (t < 6.0)] = 1.6  # 60 % high: skipped
    m = m * scale[:, None]
    steep = (t >= 12.0) & (t < 13.0)  # dip 15 deg off: sigma inflated
    m[steep] = np.einsum("kji,j->ki", R[steep], field_enu(dip_rad=DIP_RAD + math.radians(15)))
    h = magnetometer_headings(t, m, t, f, DECL_RAD)
    by_window = dict(zip(np.floor(h.t_s).astype(int).tolist(), h.sigma_rad.tolist(),
                         strict=True))
    assert 5 not in by_window
    assert by_window[2] >= DISTURBED_SIGMA_RAD and by_window[12] >= DISTURBED_SIGMA_RAD
    assert by_window[1] < DISTURBED_SIGMA_RAD
    # the field's direction is unchanged by the scale: the heading is still right
    ok = np.floor(h.t_s) == 2
    assert np.max(angle_error_deg(h.heading_rad[ok], truth_at(poses, h.t_s[ok]))) < \
        max_noise_free_error_deg


def test_compass_rate_and_bad_input(rng):
    poses = random_poses(rng, 1)
    t, f, m = held_phone(poses)
    rate_hz = 2.0
    h = magnetometer_headings(t, m, t, f, DECL_RAD, rate_hz=rate_hz)
    assert h.t_s.size == int(POSE_S * rate_hz)
    with pytest.raises(ValueError):
        magnetometer_headings(t, m, t, f, DECL_RAD, rate_hz=0.0)
    with pytest.raises(ValueError):
        magnetometer_headings(t, m[:, :2], t, f, DECL_RAD)
    empty = magnetometer_headings(t[:0], m[:0], t, f, DECL_RAD)
    assert empty.t_s.size == 0


# ----------------------------------------------------------------------------- orientation
def test_matrix_from_quat_inverts_quat_from_matrix(rng):
    R = exp_so3(rng.normal(size=(50, 3)) * 2.0)
    np.testing.assert_allclose(matrix_from_quat(quat_from_matrix(R)), R, atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(-2.0 * quat_from_matrix(R)), R, atol=1e-12)


def test_orientation_round_trip_and_agrees_with_compass(rng):
    poses = random_poses(rng)  # world_true_from_device
    t, f, m = held_phone(poses)
    # the rotation vector is referenced to magnetic north: world_mag_from_device = Rz(D) R
    q = quat_from_matrix(rz(DECL_RAD) @ poses[(t // POSE_S).astype(int)])
    ho = orientation_headings(t, q, DECL_RAD)
    assert ho.t_s.size == int(POSE_S * N_POSES)
    assert np.max(angle_error_deg(ho.heading_rad, truth_at(poses, ho.t_s))) < \
        max_orientation_error_deg
    np.testing.assert_allclose(ho.sigma_rad, math.radians(10.0))
    assert ho.outlier_prob == pytest.approx(0.1)
    hm = magnetometer_headings(t, m, t, f, DECL_RAD)
    np.testing.assert_allclose(hm.t_s, ho.t_s)
    assert np.max(angle_error_deg(hm.heading_rad, ho.heading_rad)) < max_noise_free_error_deg


def test_orientation_android_azimuth_convention():
    """A flat phone whose top points at magnetic azimuth A (Android's getOrientation azimuth,
    Sensor Logger's yaw): with declination D east, its top points at true azimuth A + D, and
    rho (counter-clockwise from east of device x) is -(A + D)."""
    azimuth_mag = math.radians(30.0)
    R_mag = rz(-azimuth_mag)  # flat: device y at azimuth A clockwise from magnetic north
    q = quat_from_matrix(R_mag)[None]
    R = matrix_from_quat(q)[0]
    # SensorManager.getOrientation: azimuth = atan2(R[0][1], R[1][1])
    assert math.atan2(R[0, 1], R[1, 1]) == pytest.approx(azimuth_mag)
    h = orientation_headings(np.array([0.0]), q, DECL_RAD)
    assert h.heading_rad[0] == pytest.approx(-(azimuth_mag + DECL_RAD))
    # and the up vector R^T e_z is what the accelerometer reads: +z for a flat phone
    np.testing.assert_allclose(R[2, :], [0.0, 0.0, 1.0], atol=1e-12)


def test_orientation_decimation_wraps():
    t = np.arange(0.0, 4.0, 0.01)
    rho = np.where(np.arange(t.size) % 2 == 0, math.radians(179.0), math.radians(-179.0))
    q = quat_from_matrix(rz(rho))
    h = orientation_headings(t, q, 0.0, rate_hz=1.0)
    assert h.t_s.size == 4
    # the circular mean of +-179 deg is 180 deg, not 0
    assert np.max(angle_error_deg(h.heading_rad, np.pi)) < max_orientation_error_deg
    with pytest.raises(ValueError):
        orientation_headings(t, q[:, :3], 0.0)


# ----------------------------------------------------------------------------- real data
def _course_comparison(log, h) -> list[tuple[float, float, float, float, float, float]]:
    """(t0, t1, distance m, GNSS course, compass travel azimuth, difference) per pair of
    consecutive fixes >= 5 m apart, azimuths clockwise from north.  The travel azimuth assumes
    the phone's top (device y) points along the walk: azimuth -rho."""
    g = log.gnss
    good = g.horizontal_accuracy_m < 100.0
    lat0, lon0 = float(np.median(g.lat_deg)), float(np.median(g.lon_deg))
    e, n, _ = pymap3d.geodetic2enu(g.lat_deg[good], g.lon_deg[good], 0.0 * g.lat_deg[good],
                                   lat0, lon0, 0.0)
    te = g.t_s[good]
    rows = []
    for i in range(te.size - 1):
        de, dn = e[i + 1] - e[i], n[i + 1] - n[i]
        d = float(np.hypot(de, dn))
        sel = (h.t_s >= te[i]) & (h.t_s < te[i + 1])
        if d < 5.0 or not sel.any():
            continue
        course = math.degrees(math.atan2(de, dn)) % 360.0
        az = math.degrees(float(np.angle(np.mean(np.exp(-1j * h.heading_rad[sel]))))) % 360.0
        rows.append((float(te[i]), float(te[i + 1]), d, course, az,
                     (az - course + 180.0) % 360.0 - 180.0))
    return rows


def test_real_phyphox_indoor_walk(tmp_path: Path):
    sensors = tmp_path / "sensors"
    shutil.copytree(REAL / "phyphox_indoor_walk", sensors)
    (sensors / "LICENSE").unlink()  # read_logs refuses files that are not logs
    (log,) = read_logs(sensors)
    m, a, g = log.magnetometer, log.accelerometer, log.gnss
    assert m is not None and a is not None and g is not None
    # experiment seconds only (no meta/time.csv): the date is assumed; D changes ~0.1 deg/yr
    lat, lon, h_m = (float(np.median(g.lat_deg)), float(np.median(g.lon_deg)),
                     float(np.nanmedian(g.h_m)))
    decl = declination_deg(lat, lon, h_m, unix_s(2025))
    assert 0.5 < decl < 3.0  # Toulouse, ~ +1.7 deg
    h = magnetometer_headings(m.t_s, m.xyz, a.t_s, a.xyz, math.radians(decl))
    n_windows = math.floor(m.t_s[-1] - m.t_s[0]) + 1
    assert h.t_s.size >= min_real_window_fraction * n_windows
    assert np.all(np.isfinite(h.heading_rad)) and np.all(np.isfinite(h.sigma_rad))
    assert np.all(h.sigma_rad >= math.radians(10.0) - 1e-12)
    rows = _course_comparison(log, h)
    assert rows  # reported, not asserted: the indoor GNSS track is 20-40 m accurate
    diffs = np.array([r[5] for r in rows])
    print(f"\nphyphox walk: {h.t_s.size}/{n_windows} compass windows, "
          f"{int(np.sum(h.sigma_rad >= DISTURBED_SIGMA_RAD))} disturbed; compass - GNSS course "
          f"per segment (deg): {np.round(diffs, 1).tolist()}, median |diff| "
          f"{np.median(np.abs(diffs)):.1f}")
