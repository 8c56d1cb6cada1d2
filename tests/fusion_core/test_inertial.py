"""The inertial chain (fusion_core.inertial): its forward-backward pass against a dense
least-squares solve, the mixture weights in the log domain, and what it must recover from
simulated logs (biases, the heading from a wrong start, the tilt after a bad first second)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core.inertial import (
    IBG,
    IP,
    IV,
    NX,
    FixRows,
    HeadingRows,
    ImuSamples,
    InertialEngine,
    InertialMeasurements,
    InertialOptions,
    Motion,
    PassMode,
    Trajectory,
    VectorRows,
    _chain,
    _exp,
    _log,
    _transition,
)
from fusion_core.rotation import heading_of, wrap_angle
from pipeline.simulate.walk import SimulationOptions, simulate

#: the filter + RTS pass must equal the dense solve of the same linear model to this
oracle_tol = 1e-7
#: and its covariances to this relative tolerance
oracle_cov_rtol = 1e-6
#: a simulated bias must be recovered to this share of its size
bias_rel_tol = 0.2
#: heading error after the first turn, from a start the mixture does not know
heading_after_turn_tol_deg = 5.0
#: tilt error over a stationary log whose first 0.3 s were 5 degrees off
stationary_tilt_tol_deg = 0.3


def _random_chain(rng, n):
    """A chain with random preintegrated intervals, a nominal trajectory off its own
    dynamics, and fixes, velocities and a gyro-bias reading on some rigid bodies."""
    dt = np.full(n - 1, 0.1)
    dR = np.array([_exp(rng.normal(0, 0.05, 3)) for _ in range(n - 1)])
    dv = rng.normal(0, 0.3, (n - 1, 3)) + np.array([0, 0, 0.981])
    dp = rng.normal(0, 0.02, (n - 1, 3))
    J = rng.normal(0, 0.05, (n - 1, 5, 3, 3))
    S = np.empty((n - 1, 9, 9))
    for k in range(n - 1):
        A = rng.normal(0, 0.01, (9, 9))
        S[k] = A @ A.T + 1e-4 * np.eye(9)
    # a nominal near its own dynamics (Gauss-Newton linearises about such a trajectory)
    nomR = np.empty((n, 3, 3))
    nomR[0] = _exp(rng.normal(0, 1.0, 3))
    for k in range(n - 1):
        nomR[k + 1] = nomR[k] @ dR[k] @ _exp(rng.normal(0, 0.05, 3))
    nomp = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)
    nomv = rng.normal(0, 1.0, (n, 3))
    nomba = rng.normal(0, 0.02, (n, 3))
    nombg = rng.normal(0, 0.002, (n, 3))
    ref = np.zeros((n - 1, 3))
    P0 = np.diag(rng.uniform(0.5, 2.0, NX))
    dx0 = rng.normal(0, 0.3, NX)
    fk = np.arange(0, n, 3)
    fz = nomp[fk] + rng.normal(0, 1.0, (fk.size, 3))
    fvar = rng.uniform(0.5, 3.0, (fk.size, 3))
    vk = np.array([2, 5, 5, 11])
    voff = np.array([IV, IV, IBG, IV])
    vz = rng.normal(0, 0.5, (4, 3))
    vvar = rng.uniform(0.01, 0.2, (4, 3))
    return dict(dt=dt, dR=dR, dv=dv, dp=dp, J=J, S=S, nom=(nomR, nomp, nomv, nomba, nombg),
                ref=ref, P0=P0, dx0=dx0, fk=fk, fz=fz, fvar=fvar, vk=vk, voff=voff, vz=vz,
                vvar=vvar, qba=1e-4, qbg=1e-6)


def test_forward_backward_equals_dense_least_squares(rng):
    """One Gauss-Newton pass of the chain (fixed nominal, Gaussian measurements) must give
    the minimiser and the marginal covariances of the dense quadratic it linearises."""
    n = 16
    c = _random_chain(rng, n)
    nomR, nomp, nomv, nomba, nombg = c["nom"]
    z0 = np.zeros(0)
    out = _chain(Trajectory(nomR[0], nomp[0], nomv[0], nomba[0], nombg[0]), c["P0"], c["dx0"],
                 Trajectory(nomR, nomp, nomv, nomba, nombg),
                 Motion(c["dt"], c["dR"], c["dv"], c["dp"], c["J"], c["S"], c["ref"], c["ref"],
                        c["qba"], c["qbg"]),
                 FixRows(c["fk"], c["fz"], c["fvar"], np.zeros(c["fk"].size),
                         np.ones(c["fk"].size), -10.0),
                 VectorRows(c["vk"], c["voff"], c["vz"], c["vvar"]),
                 HeadingRows(np.zeros(0, dtype=np.int64), z0, z0, z0, z0),
                 PassMode(fixed=True, adaptive=False, reset_after=0, store=True))
    R, p, v, ba, bg, Ps = out[:6]
    # the dense problem: information matrix and vector over all 15 n unknowns
    N = NX * n
    Lam = np.zeros((N, N))
    eta = np.zeros(N)

    def add(rows, H, e, W):  # adds (H d - e)' W (H d - e)
        Hf = np.zeros((H.shape[0], N))
        for blk, Hb in rows:
            Hf[:, NX * blk:NX * (blk + 1)] += Hb
        Lam[:] += Hf.T @ W @ Hf
        eta[:] += Hf.T @ W @ e

    add([(0, np.eye(NX))], np.eye(NX), c["dx0"], np.linalg.inv(c["P0"]))
    for k in range(n - 1):
        R1, p1, v1, F, Q = _transition(nomR[k], nomp[k], nomv[k], nomba[k], nombg[k],
                                       c["dR"][k], c["dv"][k], c["dp"][k], c["J"][k],
                                       c["S"][k], c["ref"][k], c["ref"][k], c["dt"][k],
                                       c["qba"], c["qbg"])
        r = np.concatenate([p1 - nomp[k + 1], v1 - nomv[k + 1], _log(R1 @ nomR[k + 1].T),
                            nomba[k] - nomba[k + 1], nombg[k] - nombg[k + 1]])
        add([(k + 1, np.eye(NX)), (k, -F)], np.eye(NX), r, np.linalg.inv(Q))
    for i, k in enumerate(c["fk"]):
        H = np.zeros((3, NX))
        H[:, IP:IP + 3] = np.eye(3)
        add([(k, H)], np.eye(3), c["fz"][i] - nomp[k], np.diag(1 / c["fvar"][i]))
    for i, k in enumerate(c["vk"]):
        o = c["voff"][i]
        H = np.zeros((3, NX))
        H[:, o:o + 3] = np.eye(3)
        nom = nomv[k] if o == IV else nombg[k]
        add([(k, H)], np.eye(3), c["vz"][i] - nom, np.diag(1 / c["vvar"][i]))
    d = np.linalg.solve(Lam, eta).reshape(n, NX)
    C = np.linalg.inv(Lam)
    got = np.column_stack([p - nomp, v - nomv,
                           np.array([_log(R[k] @ nomR[k].T) for k in range(n)]),
                           ba - nomba, bg - nombg])
    np.testing.assert_allclose(got, d, atol=oracle_tol, rtol=0)
    for k in range(n):
        np.testing.assert_allclose(Ps[k], C[NX * k:NX * (k + 1), NX * k:NX * (k + 1)],
                                   atol=oracle_tol, rtol=oracle_cov_rtol)


def _engine_on(sim, **opts):
    imu = ImuSamples(sim.accel.t_s, sim.accel.f_m_s2, sim.gyro.t_s, sim.gyro.w_rad_s)
    meas = InertialMeasurements(sim.gnss.t_s, sim.gnss.enu_m, sim.gnss.sigma_m)
    return InertialEngine(imu, meas, InertialOptions(**opts))


def test_a_60_sigma_fix_is_outvoted_not_an_underflow():
    """One fix 60 sigma off: with the uniform part it is rejected and the track does not
    move; without one (eps = 0) the weights stay finite (log domain) and the fix is simply
    believed."""
    sim = simulate(SimulationOptions(scenario="walk", duration_s=40.0, seed=3))
    j = 30
    full = (sim.gnss.t_s, sim.gnss.enu_m.copy(), sim.gnss.sigma_m)
    keep = np.arange(sim.gnss.t_s.size) != j
    sim.gnss.t_s, sim.gnss.enu_m, sim.gnss.sigma_m = (a[keep] for a in full)
    clean = _engine_on(sim).solve()  # the same log without fix j
    sim.gnss.t_s, sim.gnss.enu_m, sim.gnss.sigma_m = full
    sim.gnss.enu_m[j, 0] += 60.0 * sim.gnss.sigma_m[j, 0]
    res = _engine_on(sim).solve()
    assert res.fix_rejected[j] and res.fix_rejected.sum() == 1
    max_shift_m = 0.02
    back = np.column_stack([np.interp(clean.t_s, res.t_s, res.enu_m[:, k]) for k in range(3)])
    assert np.max(np.abs(back - clean.enu_m)) < max_shift_m
    g = _engine_on(sim, gnss_outlier_prob=0.0).solve()
    assert np.all(np.isfinite(g.enu_m)) and np.isfinite(g.log_evidence)
    assert not g.fix_rejected[j]


def test_imu_biases_are_recovered():
    """Residual biases as phones have them after calibration, estimated jointly with the
    motion (gyro from the standing start, accelerometer from the walk's turns)."""
    ba = np.array([0.08, -0.06, 0.05])
    bg = np.radians([0.05, -0.04, 0.03])
    sim = simulate(SimulationOptions(scenario="walk", duration_s=120.0, seed=11,
                                     accel_bias_m_s2=tuple(ba), gyro_bias_rad_s=tuple(bg)))
    from pipeline.stages.fuse import FuseOptions, fuse_local

    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    b = res.report["imu_biases"]
    est_a = np.array(b["accelerometer"]["mean_m_s2"])
    est_g = np.radians(b["gyroscope"]["mean_deg_s"])
    assert np.linalg.norm(est_a - ba) < bias_rel_tol * np.linalg.norm(ba)
    assert np.linalg.norm(est_g - bg) < bias_rel_tol * np.linalg.norm(bg)


def test_heading_resolved_after_one_turn_from_a_wrong_start():
    """A drive cut just after its first turn: the heading mixture starts with every kernel
    equally likely and ends on one mode near the truth."""
    sim = simulate(SimulationOptions(scenario="drive", duration_s=40.0, seed=4))
    res = _engine_on(sim).solve()
    i = min(np.searchsorted(sim.truth_t_s, res.t_s[-1]), sim.truth_t_s.size - 1)
    err = np.degrees(wrap_angle(heading_of(res.world_from_device[-1])
                                - heading_of(sim.truth_world_from_device[i])))
    assert res.heading_resolved
    assert abs(err) < heading_after_turn_tol_deg
    assert res.heading_modes[0].weight > 0.95
    # the reported belief is a bounded circular mixture of at most K kernels whose largest
    # kernel sits on the answer
    b = res.heading_belief
    assert b is not None and b.circular and b.n_kernels <= InertialOptions().heading_belief_k
    top = b.means[np.argmax(b.weights)]
    assert abs(np.degrees(wrap_angle(top - heading_of(res.world_from_device[-1])))) < 1.0


def test_heading_of_a_still_phone_stays_a_spread_mixture():
    sim = simulate(SimulationOptions(scenario="stationary", duration_s=20.0, seed=2))
    res = _engine_on(sim).solve()
    assert not res.heading_resolved
    assert res.heading_modes[0].weight < 0.5  # nothing tells the kernels apart
    b = res.heading_belief
    assert b is not None and b.n_kernels == InertialOptions().heading_belief_k
    max_kernel_weight = 0.5
    assert b.weights.max() < max_kernel_weight  # still spread around the circle
    assert np.degrees(res.heading_sigma_rad.min()) > 90.0


def test_stationary_tilt_recovers_from_a_bad_first_second():
    sim = simulate(SimulationOptions(scenario="stationary", duration_s=30.0, seed=8))
    bad = sim.accel.t_s < 0.3
    sim.accel.f_m_s2[bad] = sim.accel.f_m_s2[bad] @ _exp(np.radians([5.0, 0.0, 0.0])).T
    res = _engine_on(sim).solve()
    i = np.clip(np.searchsorted(sim.truth_t_s, res.t_s), 0, sim.truth_t_s.size - 1)
    up_t = sim.truth_world_from_device[i][:, 2, :]
    up = res.world_from_device[:, 2, :]
    err = np.degrees(np.arccos(np.clip(np.sum(up * up_t, axis=1), -1, 1)))
    late = res.t_s > 5.0
    assert np.median(err[late]) < stationary_tilt_tol_deg


def test_a_gyro_gap_widens_the_heading_sigma():
    """30 s without gyro samples: the orientation there is free, and the sigma says so."""
    sim = simulate(SimulationOptions(scenario="walk", duration_s=90.0, seed=5))
    base = _engine_on(sim).solve()
    keep = (sim.gyro.t_s < 40.0) | (sim.gyro.t_s > 70.0)
    sim.gyro.t_s, sim.gyro.w_rad_s = sim.gyro.t_s[keep], sim.gyro.w_rad_s[keep]
    gap = _engine_on(sim).solve()
    inside = (gap.t_s > 50) & (gap.t_s < 60)
    min_gap_heading_sigma_deg = 5.0
    assert np.degrees(np.median(gap.heading_sigma_rad[inside])) > min_gap_heading_sigma_deg
    assert np.median(gap.heading_sigma_rad[inside]) > 3 * np.median(
        base.heading_sigma_rad[(base.t_s > 50) & (base.t_s < 60)])


@pytest.mark.parametrize("scenario", ["walk", "cruise"])
def test_sigma_covers_the_truth(scenario):
    """2-sigma coverage of the position per axis on a simulated log (the benchmark measures
    it on many; this guards against a gross regression)."""
    sim = simulate(SimulationOptions(scenario=scenario, seed=1, duration_s=90.0))
    res = _engine_on(sim).solve()
    ref = np.column_stack([np.interp(res.t_s, sim.truth_t_s, sim.truth_enu_m[:, k])
                           for k in range(3)])
    cover = np.mean(np.abs(res.enu_m - ref) < 2 * res.sigma_enu_m, axis=0)
    min_cover = 0.75
    assert np.all(cover > min_cover), cover


def test_samples_beyond_the_limits_are_rows_not_failures():
    """One accelerometer sample beyond the paper's 1000 g: skipped and counted, the fusion
    runs on the rest."""
    import pymap3d

    from pipeline.io import GnssFixes
    from pipeline.stages.fuse import FuseOptions, FusionInputs, fuse_streams

    sim = simulate(SimulationOptions(scenario="stationary", duration_s=10.0, seed=1))
    t0 = 1.78e9
    f = sim.accel.f_m_s2.copy()
    f[100] = [2e4, 0.0, 0.0]
    lat, lon, h = pymap3d.enu2geodetic(*sim.gnss.enu_m.T, -32.0, 115.9, 20.0)
    n = sim.gnss.t_s.size
    gnss = GnssFixes(sim.gnss.t_s + t0, lat, lon, h, np.full(n, 2.0), np.full(n, 3.0),
                     np.full(n, np.nan), np.full(n, np.nan), "test")
    res = fuse_streams(FusionInputs(accel=(sim.accel.t_s + t0, f),
                                    gyro=(sim.gyro.t_s + t0, sim.gyro.w_rad_s), gnss=gnss),
                       FuseOptions())
    assert res.report["accelerometer_rows_beyond_1000g"] == 1
    assert np.all(np.isfinite(res.enu_m))


def test_gauss_newton_passes_run_to_convergence_and_a_capped_run_says_so():
    """The Gauss-Newton passes run until no position moves by gn_tolerance_m (a walk whose
    first smoothing pass starts far off needs more than three); capped before that, the
    result says it did not converge."""
    sim = simulate(SimulationOptions(scenario="walk", outlier_fraction=0.1, seed=4))
    res = _engine_on(sim).solve()
    assert res.gn_converged and not any("Gauss-Newton" in m for m in res.messages)
    capped = _engine_on(sim, iterations=1).solve()
    assert not capped.gn_converged
    assert any("Gauss-Newton" in m for m in capped.messages)


def test_a_log_that_starts_on_an_outlier_starts_where_the_other_fixes_say():
    """The chain's prior comes from the first fixes: when the very first fix (and another of
    the first five) is 40 m off, the start is taken from the others (a robust line through
    the first 5 s), so the first seconds are not dragged towards the outlier."""
    sim = simulate(SimulationOptions(scenario="walk", duration_s=40.0, seed=3, start_still_s=0.0))
    clean = _engine_on(sim).solve()
    sim.gnss.enu_m[0, :2] += [40.0, -10.0]
    sim.gnss.enu_m[3, :2] += [-35.0, 20.0]
    res = _engine_on(sim).solve()
    assert res.fix_rejected[0] and res.fix_rejected[3]
    back = np.column_stack([np.interp(clean.t_s, res.t_s, res.enu_m[:, k]) for k in range(3)])
    # within a fix's sigma of the clean log's track over the first 5 s (it was 10-25 m off
    # when the prior took the first fix)
    start_shift_m = 1.0
    assert np.max(np.linalg.norm((back - clean.enu_m)[clean.t_s <= clean.t_s[0] + 5.0, :2],
                                 axis=1)) < start_shift_m
