"""BoundedGMM, products, convolution and the reducers against numerical integration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from fusion_core import BoundedGMM, convolve, product, reduce_runnalls, resample_paper
from fusion_core.mixture import integrated_squared_error

integration_rtol = 1e-6
unchanged_tol = 1e-6


def mixed() -> BoundedGMM:
    # kernels near and across the bounds, plus a uniform part
    return BoundedGMM([-4.5, 0.3, 2.0], [0.8, 0.2, 1.5], [0.3, 0.5, 0.1], 0.01, -5.0, 4.0)


def numeric(g: BoundedGMM, f) -> float:
    return quad(lambda x: f(x) * float(g.pdf(x)), g.lower, g.upper, limit=400,
                points=list(g.means))[0]


def test_total_mass_is_the_integral_of_the_pdf():
    g = mixed()
    assert numeric(g, lambda x: 1.0) == pytest.approx(g.total_mass(), rel=integration_rtol)


def test_expectation_and_variance_match_numerical_integration():
    g = mixed()
    mass = g.total_mass()
    mean = numeric(g, lambda x: x) / mass
    var = numeric(g, lambda x: x * x) / mass - mean**2
    assert g.expectation() == pytest.approx(mean, rel=integration_rtol)
    assert g.variance() == pytest.approx(var, rel=integration_rtol)


def test_expectation_is_corrected_eq6_for_interior_kernels():
    # errata 1: E = (u (hi - lo) (hi + lo) / 2 + sum w mu) / (u (hi - lo) + sum w)
    g = BoundedGMM([1.0, 3.0], [0.01, 0.04], [0.6, 0.2], 0.02, -2.0, 8.0)
    u, lo, hi = 0.02, -2.0, 8.0
    eq6 = (u * (hi - lo) * (hi + lo) / 2 + 0.6 * 1.0 + 0.2 * 3.0) / (u * (hi - lo) + 0.8)
    assert g.expectation() == pytest.approx(eq6, rel=1e-12)


def test_pdf_is_zero_outside_the_bounds_and_vectorised():
    g = mixed()
    x = np.array([[-6.0, -5.0], [0.0, 5.0]])
    p = g.pdf(x)
    assert p.shape == (2, 2)
    assert p[0, 0] == 0.0 and p[1, 1] == 0.0 and p[1, 0] > 0.0


def test_circular_pdf_wraps_and_integrates():
    g = BoundedGMM([0.1, 6.1], [0.3, 0.2], [0.5, 0.5], 0.0, 0.0, 2 * np.pi, circular=True)
    assert float(g.pdf(0.05)) == pytest.approx(float(g.pdf(0.05 + 2 * np.pi)))
    assert numeric(g, lambda x: 1.0) == pytest.approx(1.0, rel=integration_rtol)
    # circular mean of kernels either side of 0 lies near 0, not near pi
    e = g.expectation()
    assert min(e, 2 * np.pi - e) < 0.2


def test_product_is_exact():
    a, b = mixed(), BoundedGMM([0.0, 1.0], [1.0, 0.5], [0.7, 0.3], 0.02, -5.0, 4.0)
    p = product(a, b)
    xs = np.linspace(-4.9, 3.9, 301)
    assert np.allclose(p.pdf(xs), a.pdf(xs) * b.pdf(xs), rtol=1e-9, atol=1e-14)
    assert p.n_kernels == 3 * 2 + 3 + 2  # pairs, a x u_b, u_a x b


def test_product_of_three_is_exact():
    a = BoundedGMM.gaussian(0.0, 1.0, -10.0, 10.0)
    b = BoundedGMM.gaussian(1.0, 2.0, -10.0, 10.0)
    c = BoundedGMM([0.5, -1.0], [1.0, 1.0], [0.5, 0.5], 0.01, -10.0, 10.0)
    p = product(a, b, c)
    xs = np.linspace(-9.0, 9.0, 101)
    assert np.allclose(p.pdf(xs), a.pdf(xs) * b.pdf(xs) * c.pdf(xs), rtol=1e-9, atol=1e-15)


def test_convolution_through_linear_gaussian_is_exact_per_kernel():
    g = BoundedGMM([0.0, 3.0], [1.0, 0.5], [0.6, 0.4])
    y = convolve(g, gain=2.0, offset=1.0, noise_var=0.3)
    assert np.allclose(y.means, [1.0, 7.0])
    assert np.allclose(y.variances, [4.3, 2.3])
    assert y.total_mass() == pytest.approx(1.0)


@pytest.mark.parametrize("reducer", [resample_paper, reduce_runnalls])
def test_single_gaussian_comes_out_unchanged(reducer):
    g = BoundedGMM.gaussian(1.7, 0.4, -50.0, 50.0)
    r = reducer(g, K=5)
    assert r.n_kernels == 1
    assert r.means[0] == pytest.approx(1.7, abs=unchanged_tol)
    assert r.variances[0] == pytest.approx(0.4, abs=unchanged_tol)
    assert r.total_mass() == pytest.approx(1.0, abs=unchanged_tol)


@pytest.mark.parametrize("reducer", [resample_paper, reduce_runnalls])
def test_two_well_separated_kernels_stay_two(reducer):
    g = BoundedGMM([-10.0, 10.0], [1.0, 1.0], [0.5, 0.5], 0.0, -50.0, 50.0)
    # make it a product so the reducer has something to do
    p = product(g, BoundedGMM([-10.0, 10.0, 0.0], [100.0, 100.0, 100.0], [1, 1, 1], 0.0, -50, 50))
    r = reducer(p, K=5)
    assert r.n_kernels >= 2
    top2 = np.sort(r.means[np.argsort(r.weights)[-2:]])
    assert top2 == pytest.approx([-10.0, 10.0], abs=0.3)


def test_paper_resampling_puts_the_leftover_into_the_uniform_part():
    g = BoundedGMM(np.linspace(-8, 8, 12), np.full(12, 0.5), np.full(12, 1 / 12), 0.0, -10, 10)
    r = resample_paper(g, K=5)
    assert r.n_kernels <= 5
    assert r.uniform > 0.0
    assert r.total_mass() == pytest.approx(1.0, rel=1e-6)


def test_runnalls_preserves_mass_and_moments(rng):
    n = 25
    g = BoundedGMM(rng.normal(0, 3, n), rng.uniform(0.2, 2, n), rng.dirichlet(np.ones(n)))
    r = reduce_runnalls(g, K=5)
    assert r.n_kernels == 5
    assert r.total_mass() == pytest.approx(1.0, rel=1e-12)
    assert r.expectation() == pytest.approx(g.expectation(), rel=1e-9, abs=1e-12)
    assert r.variance() == pytest.approx(g.variance(), rel=1e-9)
    assert integrated_squared_error(r, g) < 0.01


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="lower < upper"):
        BoundedGMM([0.0], [1.0], [1.0], 0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="variances"):
        BoundedGMM([0.0], [-1.0], [1.0])
    with pytest.raises(ValueError, match="share bounds"):
        product(BoundedGMM.gaussian(0, 1, -1, 1), BoundedGMM.gaussian(0, 1, -2, 2))
