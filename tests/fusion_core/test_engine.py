"""The rigid-body graph and its schedules on a simulated stationary phone (paper Section 4.3)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core import Engine, GraphOptions, Headings, PositionFixes, RigidBodyGraph, SolveOptions
from fusion_core.rotation import exp_so3, heading_of
from pipeline.simulate.walk import simulate_stationary

#: fused position RMSE must be below this fraction of the raw GNSS RMSE (issue bar: 0.4)
max_rmse_ratio = 0.4
max_up_error_deg = 0.3
#: an incremental update may recompute at most this share of the nodes
max_touched_share = 0.2
#: and must agree with a full re-solve to this many sigma
incremental_agreement_sigma = 0.05


def rmse(x):
    return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))


@pytest.fixture(scope="module")
def stationary():
    sim = simulate_stationary(60.0, np.random.default_rng(7))
    g = RigidBodyGraph(GraphOptions(jerk_psd=0.01))
    g.add(sim.gnss, sim.accel, sim.gyro)
    eng = Engine(g, SolveOptions(threads=2))
    rep = eng.solve()
    return sim, g, eng, rep


def test_stationary_converges_and_beats_raw_gnss(stationary):
    sim, g, eng, rep = stationary
    assert rep.converged and rep.iterations <= 10
    assert g.n_nodes == np.unique(np.concatenate(
        [sim.gnss.t_s, sim.accel.t_s, sim.gyro.t_s])).size  # a rigid body per sample
    x, s = eng.position()
    assert rmse(x - sim.truth_enu_m) < max_rmse_ratio * rmse(sim.gnss.enu_m)
    assert np.all(s > 0)
    R = eng.world_from_device()
    cosang = np.einsum("ni,ni->n", R[:, 2, :], sim.truth_world_from_device[:, 2, :])
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < max_up_error_deg


def test_heading_without_information_stays_uniform(stationary):
    _, g, eng, _ = stationary
    _, heading_uniform = eng.orientation_sigma()
    assert np.all(heading_uniform > 0.99)
    gm = eng.belief(g.n_nodes // 2, "heading")
    xs = np.linspace(-np.pi, np.pi, 721)
    p = gm.pdf(xs)
    assert p.max() / p.min() < 1.05  # near-uniform on the circle
    assert np.all(np.isinf(eng.heading_sigma()))


@pytest.mark.parametrize("true_heading", [np.deg2rad(359.0), np.deg2rad(1.0), 2.0])
def test_one_compass_reading_makes_heading_unimodal(true_heading):
    sim = simulate_stationary(5.0, np.random.default_rng(3))
    # rotate the simulated phone to the wanted heading
    R0 = sim.truth_world_from_device[0]
    turn = exp_so3(np.array([0.0, 0.0, true_heading - float(heading_of(R0))]))
    R = turn @ R0
    g = RigidBodyGraph(GraphOptions(jerk_psd=0.01))
    g.add(sim.gnss, sim.accel, sim.gyro,
          Headings(np.array([2.5]), np.array([float(heading_of(R))]), np.deg2rad(5.0), 0.0))
    eng = Engine(g, SolveOptions(threads=1))
    eng.solve()
    node = int(np.searchsorted(g.t_s, 2.5))
    gm = eng.belief(node, "heading")
    assert gm.uniform * 2 * np.pi < 0.05
    err = np.angle(np.exp(1j * (gm.expectation() - true_heading)))
    assert abs(err) < np.deg2rad(1.0)
    xs = np.linspace(-np.pi, np.pi, 3601)
    p = gm.pdf(xs)
    peaks = np.sum((p > np.roll(p, 1)) & (p > np.roll(p, -1)) & (p > 0.05 * p.max()))
    assert peaks == 1


def test_incremental_update_matches_a_full_solve(stationary):
    sim, _, _, _ = stationary
    g = RigidBodyGraph(GraphOptions(jerk_psd=0.01))
    cut = 55.0
    early = sim.gnss.t_s < cut
    g.add(PositionFixes(sim.gnss.t_s[early], sim.gnss.enu_m[early], sim.gnss.sigma_m[early]),
          sim.accel, sim.gyro)
    eng = Engine(g, SolveOptions(threads=2))
    eng.solve()
    rep = eng.add(PositionFixes(sim.gnss.t_s[~early], sim.gnss.enu_m[~early],
                                sim.gnss.sigma_m[~early]))
    assert rep.node_updates > 0
    full = RigidBodyGraph(GraphOptions(jerk_psd=0.01))
    full.add(sim.gnss, sim.accel, sim.gyro)
    ref = Engine(full, SolveOptions(threads=2))
    ref.solve()
    x_inc, s_inc = eng.position()
    x_ref, _ = ref.position()
    assert np.max(np.abs(x_inc - x_ref) / s_inc) < incremental_agreement_sigma


def test_incremental_update_stops_where_beliefs_stop_changing(stationary):
    """A measurement that changes little is propagated only as far as it matters."""
    _, g0, eng, _ = stationary
    n_before = g0.n_nodes
    # a weak fix (1 km sigma) on an existing node's time
    t = float(g0.t_s[n_before // 2])
    rep = eng.add(PositionFixes(np.array([t]), np.array([[5.0, 5.0, 5.0]]), np.full(3, 1000.0),
                                0.0))
    assert g0.n_nodes == n_before
    assert 0 < rep.node_updates < max_touched_share * g0.n_nodes


def test_add_new_nodes_midway(stationary):
    sim, g0, eng0, _ = stationary
    g = RigidBodyGraph(GraphOptions(jerk_psd=0.01))
    g.add(sim.gnss, sim.accel, sim.gyro)
    eng = Engine(g, SolveOptions(threads=1))
    eng.solve()
    n0 = g.n_nodes
    rep = eng.add(PositionFixes(np.array([32.3456]), np.array([[0.3, -0.2, 0.5]]), np.ones(3)))
    assert g.n_nodes == n0 + 1
    assert rep.node_updates > 0
    x, _ = eng.position()
    assert rmse(x) < max_rmse_ratio * rmse(sim.gnss.enu_m)
