"""NBP on linear-Gaussian chains against the Kalman (RTS) smoother, and outlier rejection."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core import BlockChains, Observations

oracle_tol = 1e-6
#: the robust run on contaminated data must come within this factor of the clean smoother
robust_rmse_factor = 1.2


def cv_model(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    return F, Q


def simulate_cv(rng, N, dt, q, r):
    F, Q = cv_model(dt, q)
    x = np.zeros((N, 2))
    x[0] = [0.0, 1.0]
    for n in range(1, N):
        x[n] = F @ x[n - 1] + rng.multivariate_normal([0, 0], Q)
    z = x[:, 0] + rng.normal(0, np.sqrt(r), N)
    return x, z


def rts(z, F, Q, r, m0, P0):
    """Textbook Kalman filter + Rauch-Tung-Striebel smoother (position measured)."""
    N = z.size
    H = np.array([1.0, 0.0])
    mf, Pf = np.zeros((N, 2)), np.zeros((N, 2, 2))
    mp, Pp = np.zeros((N, 2)), np.zeros((N, 2, 2))
    m, P = m0, P0
    for n in range(N):
        if n:
            m, P = F @ m, F @ P @ F.T + Q  # P = F P F' + Q
        mp[n], Pp[n] = m, P
        S = H @ P @ H + r
        K = P @ H / S
        m = m + K * (z[n] - H @ m)
        P = P - np.outer(K, H @ P)
        mf[n], Pf[n] = m, P
    ms, Ps = mf.copy(), Pf.copy()
    for n in range(N - 2, -1, -1):
        G = Pf[n] @ F.T @ np.linalg.inv(Pp[n + 1])
        ms[n] = mf[n] + G @ (ms[n + 1] - mp[n + 1])
        Ps[n] = Pf[n] + G @ (Ps[n + 1] - Pp[n + 1]) @ G.T
    return ms, Ps


def chains_for(zs, F, Q, r, m0, P0, eps=0.0):
    B, N = len(zs), zs[0].size
    bc = BlockChains([f"axis{i}" for i in range(B)], N, 2, 5, np.tile([-1e4, -300.0], (B, 1)),
                     np.tile([1e4, 300.0], (B, 1)), np.zeros(B, dtype=bool))
    for bi, z in enumerate(zs):
        bc.F[bi], bc.Q[bi] = F, Q
        bc.set_prior(bi, m0[None], P0[None], np.ones(1))
        bc.obs[bi] = Observations(np.arange(N), np.tile([1.0, 0.0], (N, 1)), z, np.full(N, r),
                                  np.full(N, eps), np.full(N, 2e4))
    return bc


@pytest.mark.parametrize("dims", [1, 3])
def test_gaussian_chain_equals_rts_smoother(rng, dims):
    N, dt, q, r = 300, 0.5, 0.3, 1.0
    F, Q = cv_model(dt, q)
    m0, P0 = np.array([0.0, 0.0]), np.diag([100.0, 10.0])
    zs = [simulate_cv(rng, N, dt, q, r)[1] for _ in range(dims)]
    bc = chains_for(zs, F, Q, r, m0, P0)
    bc.run(threads=2)
    for bi, z in enumerate(zs):
        ms, Ps = rts(z, F, Q, r, m0, P0)
        assert np.max(np.abs(bc.bel_m[bi] - ms)) < oracle_tol
        assert np.max(np.abs(bc.bel_P[bi] - Ps)) < oracle_tol
        assert np.all(bc.fn[bi] == 1) and np.all(bc.bn[bi] == 1)


def test_uniform_component_rejects_outliers(rng):
    N, dt, q, r = 400, 0.5, 0.3, 1.0
    F, Q = cv_model(dt, q)
    m0, P0 = np.array([0.0, 0.0]), np.diag([100.0, 10.0])
    x, z = simulate_cv(rng, N, dt, q, r)
    clean_ms, _ = rts(z, F, Q, r, m0, P0)
    clean_rmse = np.sqrt(np.mean((clean_ms[:, 0] - x[:, 0]) ** 2))
    bad = z.copy()
    idx = rng.choice(N, N // 10, replace=False)
    bad[idx] += rng.choice([-1, 1], idx.size) * 50.0 * np.sqrt(r)  # 50 sigma outliers
    robust = chains_for([bad], F, Q, r, m0, P0, eps=0.1)
    robust.run()
    gauss = chains_for([bad], F, Q, r, m0, P0, eps=0.0)
    gauss.run()
    robust_rmse = np.sqrt(np.mean((robust.bel_m[0, :, 0] - x[:, 0]) ** 2))
    gauss_rmse = np.sqrt(np.mean((gauss.bel_m[0, :, 0] - x[:, 0]) ** 2))
    assert robust_rmse <= robust_rmse_factor * clean_rmse
    assert gauss_rmse > 2.0 * clean_rmse
    # the marginal at an outlier's node is a proper bounded mixture centred on the truth
    gm = robust.marginal(0, int(idx[0]), 0)
    assert gm.total_mass() == pytest.approx(1.0, rel=1e-9)
    assert abs(gm.expectation() - x[idx[0], 0]) < 4.0 * np.sqrt(r)


def test_flat_start_needs_no_prior(rng):
    """With only the bounded box as prior (uniform), a position-only chain still gives the
    smoother's answer away from the start (the box is so wide it barely counts)."""
    N, dt, q, r = 200, 0.5, 0.3, 1.0
    F, Q = cv_model(dt, q)
    x, z = simulate_cv(rng, N, dt, q, r)
    bc = chains_for([z], F, Q, r, np.zeros(2), np.eye(2))
    bc.pn[:] = 0
    bc.pU[:] = 1.0
    bc.run()
    ms, _ = rts(z, F, Q, r, np.zeros(2), np.diag([1e4**2 / 3, 300.0**2 / 3]))
    assert np.max(np.abs(bc.bel_m[0, 10:, 0] - ms[10:, 0])) < 1e-3
