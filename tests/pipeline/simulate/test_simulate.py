"""The simulator's physics: truth consistent with itself and with the sensors it emits; the
truth and the demo written in the fused track's trajectory.csv layout."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core.rotation import G, exp_so3, log_so3, quat_from_matrix
from pipeline.io import read_logs
from pipeline.outputs.trajectory import TRAJECTORY_COLUMNS, read_trajectory_csv
from pipeline.project import Project
from pipeline.simulate import demo
from pipeline.simulate.motion import scenario_motion
from pipeline.simulate.options import (
    TABLE1_ACCEL_SIGMA_M_S2,
    TABLE1_GYRO_SIGMA_RAD_S,
    SimulationOptions,
)
from pipeline.simulate.walk import simulate
from pipeline.simulate.write import write_project

max_rate_error_rad = 2e-3  # gyro-integrated orientation after 20 s vs the analytic one
max_vel_error_m_s = 1e-3
#: speeds set analytically (ellipse, cruise): only rounding
max_speed_error_m_s = 1e-9
#: the truth's horizontal position integrates the analytic velocity by the trapezoid rule on a
#: 0.5 ms grid: its error is ~ h^2 / 12 * |dv/dt| * T ~ 1e-7 m here; 10 um leaves room and still
#: catches a course that is off the ellipse by a fraction of a degree (metres over a lap)
max_ellipse_error_m = 1e-5
#: trapezoid rule at 100 Hz: error (h^2 / 12) |a'(t1) - a'(t0)| <= h^2 / 6 max|jerk|, and the
#: gait's 3 cm bob at <= 2 Hz has a jerk A w^3 <= 0.03 * (4 pi)^3 = 60 m/s^3: 1e-3 m/s.  A wrong
#: gravity sign or frame would be off by metres per second after 5 s.
max_velocity_from_accel_error_m_s = 2e-3
#: trajectory.csv writes ENU metres and velocities to 0.1 mm (mm/s): half a unit of rounding
truth_csv_enu_atol_m = 5e-5 + 1e-9
#: a constant bias is the mean of measured - noise-free to 5 standard errors sigma / sqrt(n)
bias_sigmas = 5.0
#: sample standard deviations (random-walk steps, white noise) of >= 36000 draws: their relative
#: sigma is 1 / sqrt(2n) = 0.4 %
max_std_relative_error = 0.03
ellipse_a_m, ellipse_b_m, ellipse_speed_m_s = 30.0, 17.5, 1.5


@pytest.mark.parametrize("scenario", ["walk", "drive", "ellipse", "cruise"])
def test_truth_derivatives_agree(scenario):
    opts = SimulationOptions(scenario=scenario, duration_s=40.0)
    m = scenario_motion(opts, np.random.default_rng(1))
    t = np.arange(0.0, 40.0, 0.001)
    tr = m.truth(t)
    v_num = np.gradient(tr.enu_m, t, axis=0)
    a_num = np.gradient(tr.velocity_m_s, t, axis=0)
    inner = slice(10, -10)
    assert np.abs(v_num[inner] - tr.velocity_m_s[inner]).max() < max_vel_error_m_s
    assert np.abs(a_num[inner] - tr.accel_m_s2[inner]).max() < 0.05


@pytest.mark.parametrize("scenario", ["walk", "drive", "ellipse", "cruise"])
def test_body_rates_integrate_to_the_orientation(scenario):
    opts = SimulationOptions(scenario=scenario, duration_s=30.0)
    m = scenario_motion(opts, np.random.default_rng(2))
    dt = 0.0005
    t = np.arange(0.0, 20.0, dt)
    w = m.body_rates(t + dt / 2)  # midpoint rule
    R = m.orientation(t[:1])[0]
    for k in range(t.size - 1):
        R = R @ exp_so3(w[k] * dt)
    R_true = m.orientation(t[-1:])[0]
    assert np.linalg.norm(log_so3(R_true.T @ R)) < max_rate_error_rad


def test_specific_force_is_gravity_at_rest():
    sim = simulate(SimulationOptions(scenario="stationary", duration_s=10.0, seed=3))
    R = sim.truth_world_from_device[0]
    mean_f = sim.accel.f_m_s2.mean(axis=0)
    np.testing.assert_allclose(mean_f, R.T @ np.array([0.0, 0.0, G]), atol=0.01)
    assert np.abs(sim.gyro.w_rad_s.mean(axis=0)).max() < 1e-4


def test_modifiers():
    base = dict(scenario="walk", duration_s=60.0, seed=4)
    out = simulate(SimulationOptions(**base, outlier_fraction=0.1))
    assert out.gnss_outlier.sum() == 6
    err = np.linalg.norm(out.gnss.enu_m - np.column_stack(
        [np.interp(out.gnss.t_s, out.truth_t_s, out.truth_enu_m[:, k]) for k in range(3)]),
        axis=1)
    assert err[out.gnss_outlier].min() > 20.0
    gap = simulate(SimulationOptions(**base, gap=(20.0, 15.0)))
    assert not np.any((gap.gnss.t_s >= 20.0) & (gap.gnss.t_s < 35.0))
    sysm = simulate(SimulationOptions(**base, systematic=True))
    plain = simulate(SimulationOptions(**base))
    assert np.abs(sysm.gyro.w_rad_s.mean(0) - plain.gyro.w_rad_s.mean(0)).max() > 1e-3


def _ellipse_perimeter(a, b):
    """Ramanujan's second approximation (relative error ~3 h^5 / 2^17 = 4e-11 here)."""
    h = ((a - b) / (a + b)) ** 2
    return np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))


def _ellipse_radial_error_m(lap_xy, xy):
    """How far points lie off the a x b ellipse that a lap of points sampled uniformly in arc
    length traces: its centre is their mean (an ellipse is point-symmetric) and its axes their
    principal directions (it is mirror-symmetric about them)."""
    c = lap_xy.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((lap_xy - c).T))
    uv = (xy - c) @ vecs[:, ::-1]  # major axis first
    return np.abs(np.hypot(uv[:, 0] / ellipse_a_m, uv[:, 1] / ellipse_b_m) - 1) * ellipse_b_m


@pytest.mark.parametrize("start_still_s", [None, 2.0])
def test_ellipse_walks_a_closed_60_by_35_m_loop_at_1_5_m_s(start_still_s):
    opts = SimulationOptions(scenario="ellipse", seed=5, start_still_s=start_still_s)
    assert opts.resolved_duration() == 120.0
    m = scenario_motion(opts, np.random.default_rng(opts.seed))
    lap_s = _ellipse_perimeter(ellipse_a_m, ellipse_b_m) / ellipse_speed_m_s
    t_go = 0.0 if start_still_s is None else start_still_s + 3.0  # at full speed from here
    t_lap = t_go + np.arange(4000) * (lap_s / 4000)
    lap = m.truth(np.append(t_lap, t_go + lap_s))
    speed = np.hypot(lap.velocity_m_s[:, 0], lap.velocity_m_s[:, 1])
    assert np.abs(speed - ellipse_speed_m_s).max() < max_speed_error_m_s
    assert np.linalg.norm(lap.enu_m[-1, :2] - lap.enu_m[0, :2]) < max_ellipse_error_m
    # the whole walk, the standing start and the speeding up included, is on the ellipse
    everything = m.truth(np.arange(0.0, 120.0, 0.05))
    err = _ellipse_radial_error_m(lap.enu_m[:-1, :2], everything.enu_m[:, :2])
    assert err.max() < max_ellipse_error_m
    sim = simulate(opts)
    v0 = np.linalg.norm(sim.truth_velocity_m_s[0, :2])
    if start_still_s is None:  # moving from the first sample
        assert sim.truth_t_s[0] == 0.0 and abs(v0 - ellipse_speed_m_s) < max_speed_error_m_s
    else:
        assert v0 == 0.0


def test_cruise_is_12_m_s_throughout_with_alternating_turns():
    sim = simulate(SimulationOptions(scenario="cruise", seed=6))
    t, v = sim.truth_t_s, sim.truth_velocity_m_s
    assert t[-1] > 179.0
    assert np.abs(np.linalg.norm(v, axis=1) - 12.0).max() < max_speed_error_m_s
    assert abs(np.linalg.norm(v[0]) - 12.0) < max_speed_error_m_s and t[0] == 0.0
    course = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    at = np.interp([10.0, 40.0, 80.0, 120.0, 170.0], t, course)
    np.testing.assert_allclose(np.rad2deg(np.diff(at)), [90.0, -90.0, 90.0, -90.0], atol=1e-6)
    # the phone is fixed in the car: between the turns it does not rotate at all
    tw = sim.gyro.t_s
    straight = (tw < 20.0) | ((tw > 30.0) & (tw < 60.0))
    assert np.abs(sim.truth_angular_rate_rad_s[straight]).max() < 1e-9


def test_start_still_zero_moves_from_the_first_sample():
    walk = simulate(SimulationOptions(scenario="walk", duration_s=20.0, seed=3))
    assert np.all(walk.truth_velocity_m_s[walk.truth_t_s < 5.0] == 0.0)  # the standing start
    moving = simulate(SimulationOptions(scenario="walk", duration_s=20.0, seed=3,
                                        start_still_s=0.0))
    # no ramp: the speed at t = 0 is the cruising 1.4 m/s (the step surge is 0 at t = 0)
    assert abs(np.linalg.norm(moving.truth_velocity_m_s[0, :2]) - 1.4) < max_speed_error_m_s
    drive = simulate(SimulationOptions(scenario="drive", duration_s=20.0, start_still_s=0.0))
    assert abs(np.linalg.norm(drive.truth_velocity_m_s[0]) - 12.5) < max_speed_error_m_s
    with pytest.raises(ValueError, match="start_still_s"):
        simulate(SimulationOptions(scenario="walk", start_still_s=-1.0))


@pytest.mark.parametrize("scenario", ["walk", "ellipse", "cruise", "drive"])
def test_specific_force_integrates_to_the_truth_velocity(scenario):
    sim = simulate(SimulationOptions(scenario=scenario, duration_s=30.0, seed=7,
                                     start_still_s=0.0))
    t = sim.accel.t_s
    k = np.searchsorted(sim.truth_t_s, t)
    assert np.array_equal(sim.truth_t_s[k], t)  # the truth has every accelerometer time
    # f = R^T (a - g_w), g_w = (0, 0, -G): a = R f + g_w
    a = (np.einsum("nij,nj->ni", sim.truth_world_from_device[k], sim.truth_specific_force_m_s2)
         - np.array([0.0, 0.0, G]))
    w = (t >= 10.0) & (t <= 15.0)
    tw, aw, v_true = t[w], a[w], sim.truth_velocity_m_s[k][w]
    dv = np.cumsum(np.diff(tw)[:, None] * (aw[1:] + aw[:-1]) / 2, axis=0)
    v = v_true[0] + np.vstack([np.zeros((1, 3)), dv])
    assert np.abs(v - v_true).max() < max_velocity_from_accel_error_m_s


def test_a_constant_bias_is_the_mean_measurement_error():
    base = dict(scenario="ellipse", duration_s=60.0, seed=8)
    ba, bw = np.array([0.05, -0.08, 0.12]), np.array([1e-3, -2e-3, 5e-4])
    plain = simulate(SimulationOptions(**base))
    sim = simulate(SimulationOptions(**base, accel_bias_m_s2=tuple(ba), gyro_bias_rad_s=tuple(bw)))
    fa = sim.accel.f_m_s2 - sim.truth_specific_force_m_s2
    fw = sim.gyro.w_rad_s - sim.truth_angular_rate_rad_s
    tol_a = bias_sigmas * TABLE1_ACCEL_SIGMA_M_S2 / np.sqrt(len(fa))
    tol_w = bias_sigmas * TABLE1_GYRO_SIGMA_RAD_S / np.sqrt(len(fw))
    assert np.abs(fa.mean(axis=0) - ba).max() < tol_a
    assert np.abs(fw.mean(axis=0) - bw).max() < tol_w
    assert np.all(sim.truth_accel_bias_m_s2 == ba) and np.all(sim.truth_gyro_bias_rad_s == bw)
    # the bias is drawn last: the rest of the log is the unbiased one
    np.testing.assert_allclose(sim.accel.f_m_s2 - ba, plain.accel.f_m_s2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.gyro.w_rad_s - bw, plain.gyro.w_rad_s, rtol=0, atol=1e-15)
    assert np.array_equal(sim.gnss.enu_m, plain.gnss.enu_m)
    assert np.all(plain.truth_accel_bias_m_s2 == 0) and np.all(plain.truth_gyro_bias_rad_s == 0)


def test_bias_random_walk_has_the_set_intensity(tmp_path):
    ba, rw_a, rw_w = (0.02, 0.0, -0.03), 0.002, 2e-5
    sim = simulate(SimulationOptions(scenario="cruise", duration_s=120.0, seed=9,
                                     accel_bias_m_s2=ba, accel_bias_rw=rw_a, gyro_bias_rw=rw_w,
                                     jitter_s=0.001))
    for t, b, rw, b0 in ((np.arange(sim.accel.t_s.size) / 100.0, sim.truth_accel_bias_m_s2,
                          rw_a, ba),
                         (np.arange(sim.gyro.t_s.size) / 200.0, sim.truth_gyro_bias_rad_s,
                          rw_w, (0.0, 0.0, 0.0))):
        np.testing.assert_allclose(b[0], b0, rtol=0, atol=1e-15)  # the walk starts at 0
        steps = np.diff(b, axis=0) / np.sqrt(np.diff(t))[:, None]  # on the nominal clock
        assert abs(steps.std() / rw - 1) < max_std_relative_error
    noise = sim.accel.f_m_s2 - sim.truth_specific_force_m_s2 - sim.truth_accel_bias_m_s2
    assert abs(noise.std() / TABLE1_ACCEL_SIGMA_M_S2 - 1) < max_std_relative_error
    # the truth folder has the bias: summarised in truth.json, every sample in the CSVs
    project = Project(tmp_path / "p")
    summary = write_project(sim, project)
    acc = summary["imu_bias"]["accelerometer"]
    assert acc["constant"] == list(ba) and acc["random_walk_per_sqrt_s"] == rw_a
    np.testing.assert_allclose(acc["end"], sim.truth_accel_bias_m_s2[-1])
    rows = np.loadtxt(project.truth_dir() / acc["csv"], delimiter=",", skiprows=1)
    assert rows.shape == (sim.accel.t_s.size, 4)
    np.testing.assert_allclose(rows[:, 1:], sim.truth_accel_bias_m_s2, rtol=1e-8, atol=1e-12)
    gyr = summary["imu_bias"]["gyroscope"]
    assert (project.truth_dir() / gyr["csv"]).exists()
    np.testing.assert_allclose(gyr["mean"], sim.truth_gyro_bias_rad_s.mean(axis=0))


def test_imu_at_59_hz(tmp_path):
    sim = simulate(SimulationOptions(scenario="ellipse", duration_s=30.0, seed=10,
                                     accel_hz=59.0, gyro_hz=59.0))
    assert sim.accel.t_s.size == sim.gyro.t_s.size == 30 * 59
    project = Project(tmp_path / "galaxy")
    summary = write_project(sim, project)
    assert summary["rates_hz"]["accelerometer"] == summary["rates_hz"]["gyroscope"] == 59.0
    assert summary["imu_bias"]["accelerometer"]["csv"] is None  # no bias, no bias CSV
    (log,) = read_logs(project.sensors_dir)
    assert log.accelerometer is not None and log.gyroscope is not None
    for stream in (log.accelerometer, log.gyroscope):
        assert stream.t_s.size == 30 * 59
        np.testing.assert_allclose(np.diff(stream.t_s), 1 / 59.0, atol=1e-6)


def test_truth_trajectory_has_the_fused_tracks_layout(tmp_path):
    sim = simulate(SimulationOptions(scenario="walk", duration_s=10.0, seed=3))
    project = Project(tmp_path / "walk")
    summary = write_project(sim, project)
    path = project.truth_dir() / "trajectory.csv"
    assert path.read_text().split("\n", 1)[0] == TRAJECTORY_COLUMNS
    back = read_trajectory_csv(path)
    # 100 Hz rows of the truth, at the truth's own sample times
    t_log = back["t"] - summary["start_unix_s"]
    k = np.abs(sim.truth_t_s[None, :] - t_log[:, None]).argmin(axis=1)
    np.testing.assert_allclose(back["t"], sim.truth_t_s[k] + summary["start_unix_s"],
                               atol=1e-6)
    np.testing.assert_allclose(back["enu"], sim.truth_enu_m[k], atol=truth_csv_enu_atol_m)
    assert np.all(back["sigma"] == 0.0)  # the truth is exact
    rows = np.loadtxt(path, delimiter=",", skiprows=1)
    col = {c: i for i, c in enumerate(TRAJECTORY_COLUMNS.split(","))}
    q = rows[:, [col[c] for c in ("qw", "qx", "qy", "qz")]]
    np.testing.assert_allclose(q, quat_from_matrix(sim.truth_world_from_device[k]), atol=1e-8)
    v = rows[:, [col[c] for c in ("ve_m_s", "vn_m_s", "vu_m_s")]]
    np.testing.assert_allclose(v, sim.truth_velocity_m_s[k], atol=truth_csv_enu_atol_m)


def test_demo_writes_the_fused_tracks_layout(tmp_path):
    summary = demo.run(tmp_path, demo.DemoOptions(duration_s=4.0, threads=1))
    path = tmp_path / "trajectory.csv"
    assert path.read_text().split("\n", 1)[0] == TRAJECTORY_COLUMNS
    back = read_trajectory_csv(path)
    assert back["t"].size == summary["rigid_bodies"]
    assert back["t"][0] >= SimulationOptions().start_unix_s  # UTC, not seconds from the start
    assert np.all(np.isfinite(back["enu"])) and np.all(back["sigma"] > 0)
