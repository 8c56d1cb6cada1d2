"""The simulator's physics: truth consistent with itself and with the sensors it emits."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core.rotation import G, exp_so3, log_so3
from pipeline.simulate import SimulationOptions, _motion, simulate

max_rate_error_rad = 2e-3  # gyro-integrated orientation after 20 s vs the analytic one
max_vel_error_m_s = 1e-3


@pytest.mark.parametrize("scenario", ["walk", "drive"])
def test_truth_derivatives_agree(scenario):
    opts = SimulationOptions(scenario=scenario, duration_s=40.0)
    m = _motion(opts, np.random.default_rng(1))
    t = np.arange(0.0, 40.0, 0.001)
    tr = m.truth(t)
    v_num = np.gradient(tr.enu_m, t, axis=0)
    a_num = np.gradient(tr.velocity_m_s, t, axis=0)
    inner = slice(10, -10)
    assert np.abs(v_num[inner] - tr.velocity_m_s[inner]).max() < max_vel_error_m_s
    assert np.abs(a_num[inner] - tr.accel_m_s2[inner]).max() < 0.05


@pytest.mark.parametrize("scenario", ["walk", "drive"])
def test_body_rates_integrate_to_the_orientation(scenario):
    opts = SimulationOptions(scenario=scenario, duration_s=30.0)
    m = _motion(opts, np.random.default_rng(2))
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
