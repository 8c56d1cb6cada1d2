"""The fixes' agreement with the fused track, and the track's sigma where the fixes' errors
are correlated in time (oracles: AR(1) noise of known correlation, a simulated walk)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core import PositionFixes
from pipeline.simulate.walk import SimulationOptions, simulate
from pipeline.stages.fix_check import FixAgreement, fix_agreement, widen_for_correlation
from pipeline.stages.fuse import FuseOptions, fuse_local


def _ar1(n: int, rho: float, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    e = np.zeros((n, 3))
    e[0] = rng.normal(size=3) * sigma
    for i in range(1, n):
        e[i] = rho * e[i - 1] + np.sqrt(1 - rho**2) * rng.normal(size=3) * sigma
    return e


def _check(residual: np.ndarray, sigma: float = 3.0) -> FixAgreement:
    """fix_agreement of fixes = a flat track + ``residual``, the track itself exact."""
    n = len(residual)
    t = np.arange(n, dtype=float)
    fixes = PositionFixes(t, residual, np.full((n, 3), sigma))
    return fix_agreement(fixes, t, np.zeros((n, 3)), np.full((n, 3), 1e-6),
                         np.zeros(n, dtype=bool))


def test_white_residuals_leave_the_sigma_alone_and_ar1_ones_widen_it(rng):
    white = _check(rng.normal(size=(300, 3)) * 3.0)
    assert np.all(np.abs(white.lag1) < 2 / np.sqrt(300)) and np.all(white.sigma_factor == 1.0)
    sig = np.full((50, 3), 0.5)
    assert widen_for_correlation(sig, white, np.full((300, 3), 3.0)) is sig
    ar = _check(_ar1(300, 0.9, np.full(3, 3.0), rng))
    assert np.allclose(ar.lag1, 0.9, atol=0.06)
    assert np.allclose(ar.sigma_factor, np.sqrt(1.9 / 0.1), rtol=0.3)  # 4.4
    assert ar.summary["sigma_factor"] == pytest.approx(ar.sigma_factor.round(4).tolist())
    wide = widen_for_correlation(sig, ar, np.full((300, 3), 3.0))
    # widened, but never beyond one fix's own sigma
    assert np.all(wide > 1.5) and np.all(wide <= 3.0)
    assert np.all(widen_for_correlation(np.full((5, 3), 4.0), ar, np.full((3, 3), 3.0)) == 4.0)


def _walk_with_correlated_fixes(seed: int, tau_s: float):
    sim = simulate(SimulationOptions(scenario="walk", seed=seed))
    t = sim.gnss.t_s
    truth = np.column_stack([np.interp(t, sim.truth_t_s, sim.truth_enu_m[:, k])
                             for k in range(3)])
    sig = np.array([3.0, 3.0, 5.0])
    e = _ar1(t.size, float(np.exp(-1.0 / tau_s)), sig, np.random.default_rng(100 + seed))
    return sim, PositionFixes(t, truth + e, np.tile(sig, (t.size, 1))), truth


def _coverage2(res, t, truth, sigma):
    est = np.column_stack([np.interp(t, res.t_unix_s, res.enu_m[:, k]) for k in range(3)])
    s = np.column_stack([np.interp(t, res.t_unix_s, sigma[:, k]) for k in range(3)])
    return np.mean(np.abs(est - truth) <= 2 * s, axis=0)


def test_fixes_correlated_in_time_widen_the_fused_sigma_toward_the_truth():
    """A walk whose GNSS errors are AR(1) with a 10 s correlation time (a receiver's errors
    drift): taken as independent the fused sigma covers the truth at 2 sigma 26-50 % of the
    time; widened by the residuals' correlation, 70-85 % (the track follows part of the slow
    error, so the residuals understate it: still short of 95 %); white fixes are unchanged."""
    before, after = [], []
    for seed in (0, 1, 2):
        sim, fixes, truth = _walk_with_correlated_fixes(seed, 10.0)
        res = fuse_local(fixes, sim.accel, sim.gyro, FuseOptions())
        g = res.report["gnss_fix_residuals"]
        assert min(g["lag1_autocorrelation"]) > 0.5 and min(g["sigma_factor"]) > 2.0
        raw = res.sigma_enu_m / np.asarray(g["sigma_factor"])[None, :]
        before.append(_coverage2(res, fixes.t_s, truth, np.maximum(raw, 1e-9)))
        after.append(_coverage2(res, fixes.t_s, truth, res.sigma_enu_m))
    b, a = np.mean(before, axis=0), np.mean(after, axis=0)
    assert np.all(b < 0.6) and np.all(a >= 0.65) and np.all(a > b + 0.2), (b, a)
    sim = simulate(SimulationOptions(scenario="walk", seed=0))
    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    assert res.report["gnss_fix_residuals"]["sigma_factor"] == [1.0, 1.0, 1.0]
