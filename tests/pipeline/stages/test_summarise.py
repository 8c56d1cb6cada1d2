"""Fewer rigid bodies: the IMU summaries against the simulator's truth (oracles)."""

from __future__ import annotations

import numpy as np

from fusion_core.rotation import G
from fusion_core.summarise import hand_held_still, node_times, preintegrate, zero_velocity
from pipeline.simulate.walk import SimulationOptions, simulate

#: per-interval velocity-increment error allowed, in units of its predicted sigma
max_dv_error_sigmas = 4.0


def _interp(t, tt, x):
    return np.column_stack([np.interp(t, tt, x[:, k]) for k in range(3)])


def test_preintegration_matches_the_true_motion():
    sim = simulate(SimulationOptions(scenario="walk", seed=7, duration_s=40.0))
    nodes = node_times(0.0, 39.0, 20.0, sim.gnss.t_s)
    p = preintegrate(sim.accel, nodes, sim.gyro)
    i0 = np.clip(np.searchsorted(sim.truth_t_s, p.t0_s), 0, sim.truth_t_s.size - 1)
    R0 = sim.truth_world_from_device[i0]
    dt = (p.t1_s - p.t0_s)[:, None]
    g_w = np.array([0.0, 0.0, -G])
    v0 = _interp(p.t0_s, sim.truth_t_s, sim.truth_velocity_m_s)
    v1 = _interp(p.t1_s, sim.truth_t_s, sim.truth_velocity_m_s)
    ev = v1 - v0 - (np.einsum("nij,nj->ni", R0, p.dv_m_s) + g_w * dt)
    # white noise dominates: the spread matches the predicted sigma, no bias
    assert np.all(np.std(ev, axis=0) < 1.5 * np.sqrt(p.var_dv.mean()))
    assert np.all(np.abs(ev.mean(axis=0)) < max_dv_error_sigmas * np.sqrt(p.var_dv.mean()
                                                                          / ev.shape[0]) + 1e-4)


def test_zero_velocity_only_when_still():
    sim = simulate(SimulationOptions(scenario="walk", seed=8, duration_s=30.0))
    nodes = node_times(0.0, 29.0, 20.0)
    zv = zero_velocity(sim.accel, sim.gyro, nodes)
    speed = np.linalg.norm(_interp(zv.t_s, sim.truth_t_s, sim.truth_velocity_m_s), axis=1)
    assert zv.t_s.size > 40  # the walker stands for the first 5 s
    assert speed.max() < 0.01
    assert zv.t_s.max() < 5.5


def test_hand_held_still_finds_a_standing_walker_and_never_a_walk(with_tremor):
    """A phone in a standing walker's hand (tremor 0.06 m/s^2, 1.5 deg/s: 10-30x the sensor
    noise, as in the independent log) is not at rest for the strict test, but is held still;
    the walk itself never is."""
    sim = with_tremor(simulate(SimulationOptions(scenario="walk", seed=8, duration_s=30.0)),
                      until_s=5.0)
    nodes = node_times(0.0, 29.0, 10.0)
    strict = zero_velocity(sim.accel, sim.gyro, nodes)
    held = hand_held_still(sim.accel, sim.gyro, nodes, fixes=sim.gnss, exclude_s=strict.t_s)
    assert strict.t_s.size < 5  # the tremor hides the rest from the strict test
    assert held.t_s.size >= 30 and held.t_s.max() < 5.5  # 4 of the 5 standing seconds
    speed = np.linalg.norm(_interp(held.t_s, sim.truth_t_s, sim.truth_velocity_m_s), axis=1)
    assert speed.max() < 0.05
    assert np.all(held.sigma_m_s == 0.05)
    # without the tremor the strict test has the start, and held still adds nothing
    plain = simulate(SimulationOptions(scenario="walk", seed=8, duration_s=30.0))
    z = zero_velocity(plain.accel, plain.gyro, nodes)
    assert hand_held_still(plain.accel, plain.gyro, nodes, fixes=plain.gnss,
                           exclude_s=z.t_s).t_s.size <= 2
