"""Bounded 1-D Gaussian mixtures with a uniform component (Hollick et al. 2016, eq. 5).

A variable's belief is ``{mu_i, var_i, w_i}_{i<=K}, u, [lower, upper]``:

    p(x) = sum_i w_i * N(x | mu_i, var_i) / Z_i  +  u          for lower <= x <= upper

where ``w_i`` is the *mass* of kernel i inside the bounds and ``Z_i`` the part of the untruncated
Gaussian that lies inside them (kernels are truncated to the bounds), and ``u`` is the density of
the uniform part, whose mass is ``u * (upper - lower)``.  The mixture need not be normalised:
``total_mass()`` gives its integral.

A *circular* mixture (an angle) lives on ``[lower, upper)`` with period ``upper - lower``; its
kernels are wrapped normals (no truncation) and its moments are circular.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr

#: sqrt(2 pi), the normal density's constant
SQRT_2PI = math.sqrt(2.0 * math.pi)
#: images of a wrapped normal summed on each side of the period
_WRAP_IMAGES = 3
#: relative mass below which a kernel is dropped by products and reducers
_NEGLIGIBLE = 1e-12


def gauss_pdf(x: ArrayLike, mean: ArrayLike, var: ArrayLike) -> NDArray[np.float64]:
    """Normal density N(x | mean, var); broadcasts."""
    x = np.asarray(x, dtype=float)
    var = np.asarray(var, dtype=float)
    return np.exp(-0.5 * (x - mean) ** 2 / var) / np.sqrt(2.0 * np.pi * var)


@dataclass(frozen=True)
class BoundedGMM:
    """A bounded Gaussian mixture with a uniform component.

    Parameters
    ----------
    means, variances, weights:
        Kernel means, variances (> 0) and masses inside the bounds (>= 0); same length K >= 0.
    uniform:
        Density ``u >= 0`` of the uniform part on ``[lower, upper]``.
    lower, upper:
        Bounds, ``lower < upper``.  For a circular variable, the period is ``upper - lower``.
    circular:
        True for angles: kernels wrap around the period instead of being truncated.
    """

    means: NDArray[np.float64]
    variances: NDArray[np.float64]
    weights: NDArray[np.float64]
    uniform: float
    lower: float
    upper: float
    circular: bool = False

    def __init__(
        self,
        means: ArrayLike,
        variances: ArrayLike,
        weights: ArrayLike,
        uniform: float = 0.0,
        lower: float = -np.inf,
        upper: float = np.inf,
        circular: bool = False,
    ) -> None:
        m = np.atleast_1d(np.asarray(means, dtype=float)).copy()
        v = np.atleast_1d(np.asarray(variances, dtype=float)).copy()
        w = np.atleast_1d(np.asarray(weights, dtype=float)).copy()
        if not (m.shape == v.shape == w.shape and m.ndim == 1):
            raise ValueError(
                f"means, variances and weights must be 1-D of one length, got {m.shape}, "
                f"{v.shape}, {w.shape}"
            )
        if not lower < upper:
            raise ValueError(f"need lower < upper, got lower={lower}, upper={upper}")
        if np.any(~np.isfinite(v)) or np.any(v <= 0.0):
            raise ValueError("kernel variances must be finite and > 0")
        if np.any(w < 0.0) or np.any(~np.isfinite(w)):
            raise ValueError("kernel weights (masses) must be finite and >= 0")
        if not (uniform >= 0.0 and math.isfinite(uniform)):
            raise ValueError(f"uniform density must be finite and >= 0, got {uniform}")
        if uniform > 0.0 and not (math.isfinite(lower) and math.isfinite(upper)):
            raise ValueError("a uniform component needs finite bounds")
        if circular:
            if not (math.isfinite(lower) and math.isfinite(upper)):
                raise ValueError("a circular variable needs finite bounds (its period)")
            m = lower + np.mod(m - lower, upper - lower)
        object.__setattr__(self, "means", m)
        object.__setattr__(self, "variances", v)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "uniform", float(uniform))
        object.__setattr__(self, "lower", float(lower))
        object.__setattr__(self, "upper", float(upper))
        object.__setattr__(self, "circular", bool(circular))

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def gaussian(
        cls, mean: float, var: float, lower: float = -np.inf, upper: float = np.inf,
        circular: bool = False, mass: float = 1.0,
    ) -> BoundedGMM:
        """One kernel of mass ``mass`` and no uniform part."""
        return cls([mean], [var], [mass], 0.0, lower, upper, circular)

    @classmethod
    def flat(cls, lower: float, upper: float, circular: bool = False) -> BoundedGMM:
        """The uniform density of mass 1 on the bounds (no information)."""
        return cls([], [], [], 1.0 / (upper - lower), lower, upper, circular)

    @property
    def n_kernels(self) -> int:
        return int(self.means.size)

    @property
    def width(self) -> float:
        return self.upper - self.lower

    def truncation(self) -> NDArray[np.float64]:
        """Z_i: the mass of each untruncated kernel inside the bounds (1 when circular)."""
        if self.circular:
            return np.ones_like(self.means)
        s = np.sqrt(self.variances)
        z = ndtr((self.upper - self.means) / s) - ndtr((self.lower - self.means) / s)
        return np.maximum(z, 1e-300)

    def amplitudes(self) -> NDArray[np.float64]:
        """Weights of the untruncated Gaussians whose restriction is this mixture: w_i / Z_i."""
        return self.weights / self.truncation()

    # ------------------------------------------------------------------ evaluation
    def pdf(self, x: ArrayLike) -> NDArray[np.float64]:
        """Density at x (vectorised); 0 outside the bounds of a non-circular variable."""
        x = np.asarray(x, dtype=float)
        xs = x[..., None]
        amp = self.amplitudes()
        if self.circular:
            per = self.width
            xs = self.lower + np.mod(xs - self.lower, per)
            dens = np.zeros(x.shape)
            for k in range(-_WRAP_IMAGES, _WRAP_IMAGES + 1):
                dens = dens + np.sum(amp * gauss_pdf(xs + k * per, self.means, self.variances), -1)
            return dens + self.uniform
        dens = np.sum(amp * gauss_pdf(xs, self.means, self.variances), axis=-1) + self.uniform
        inside = (x >= self.lower) & (x <= self.upper)
        return np.where(inside, dens, 0.0)

    def kernel_pdf(self, x: ArrayLike) -> NDArray[np.float64]:
        """Density of the kernels alone (without the uniform part)."""
        return self.pdf(x) - np.where(self._inside(x), self.uniform, 0.0)

    def _inside(self, x: ArrayLike) -> NDArray[np.bool_]:
        x = np.asarray(x, dtype=float)
        if self.circular:
            return np.ones(x.shape, dtype=bool)
        return (x >= self.lower) & (x <= self.upper)

    def kernel_mass(self) -> float:
        return float(np.sum(self.weights))

    def uniform_mass(self) -> float:
        return self.uniform * self.width if self.uniform > 0.0 else 0.0

    def total_mass(self) -> float:
        """Integral of the density over the bounds: sum w_i + u (upper - lower)."""
        return self.kernel_mass() + self.uniform_mass()

    def normalized(self) -> BoundedGMM:
        """The same mixture scaled to total mass 1."""
        tot = self.total_mass()
        if not tot > 0.0:
            raise ValueError("cannot normalise a mixture of zero mass")
        return BoundedGMM(self.means, self.variances, self.weights / tot, self.uniform / tot,
                          self.lower, self.upper, self.circular)

    def _truncated_moments(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mean and variance of each truncated kernel (exact truncated-normal moments)."""
        mu, var = self.means, self.variances
        s = np.sqrt(var)
        if not (math.isfinite(self.lower) or math.isfinite(self.upper)):
            return mu.copy(), var.copy()
        a = (self.lower - mu) / s
        b = (self.upper - mu) / s
        z = np.maximum(ndtr(b) - ndtr(a), 1e-300)
        pa, pb = gauss_pdf(a, 0.0, 1.0), gauss_pdf(b, 0.0, 1.0)
        a_pa = np.where(np.isfinite(a), a * pa, 0.0)
        b_pb = np.where(np.isfinite(b), b * pb, 0.0)
        tmean = mu + s * (pa - pb) / z
        tvar = var * (1.0 + (a_pa - b_pb) / z - ((pa - pb) / z) ** 2)
        return tmean, np.maximum(tvar, 1e-300)

    def expectation(self) -> float:
        """Expected value.

        Eq. 6 as printed drops the uniform part's midpoint (DESIGN.md errata 1).  Corrected:

            E = (u (hi - lo) (hi + lo) / 2 + sum_i w_i mu_i) / (u (hi - lo) + sum_i w_i)

        where mu_i is the mean of the *truncated* kernel i (equal to the kernel mean when the kernel
        lies well inside the bounds, which is the printed formula's assumption).  For a circular
        variable the circular mean is returned (the uniform part does not move it).
        """
        tot = self.total_mass()
        if not tot > 0.0:
            raise ValueError("expectation of a mixture of zero mass is undefined")
        if self.circular:
            z = self._circular_resultant()
            if abs(z) < 1e-15:
                return 0.5 * (self.lower + self.upper)
            ang = math.atan2(z.imag, z.real)
            return self.lower + (ang * self.width / (2 * math.pi)) % self.width
        tmean, _ = self._truncated_moments()
        num = float(np.sum(self.weights * tmean))
        if self.uniform > 0.0:
            num += self.uniform_mass() * 0.5 * (self.lower + self.upper)
        return num / tot

    def _circular_resultant(self) -> complex:
        """E[exp(i theta)] with theta the angle scaled to 2 pi per period (uniform adds 0)."""
        scale = 2 * math.pi / self.width
        tot = self.total_mass()
        phase = np.exp(1j * (self.means - self.lower) * scale) * np.exp(
            -0.5 * self.variances * scale**2)
        return complex(np.sum(self.weights * phase) / tot)

    def variance(self) -> float:
        """Variance (for a circular variable: -2 ln R, in the variable's units squared)."""
        tot = self.total_mass()
        if not tot > 0.0:
            raise ValueError("variance of a mixture of zero mass is undefined")
        if self.circular:
            r = abs(self._circular_resultant())
            scale = self.width / (2 * math.pi)
            return float(-2.0 * math.log(max(r, 1e-300)) * scale**2)
        tmean, tvar = self._truncated_moments()
        ex = self.expectation()
        lo, hi = self.lower, self.upper
        second = float(np.sum(self.weights * (tvar + tmean**2)))
        if self.uniform > 0.0:
            second += self.uniform * (hi**3 - lo**3) / 3.0
        return second / tot - ex**2

    def __repr__(self) -> str:  # pragma: no cover - cosmetic
        ks = ", ".join(
            f"({m:.4g}, {v:.3g}, {w:.3g})" for m, v, w in zip(self.means, self.variances,
                                                           self.weights, strict=True))
        return (f"BoundedGMM([{ks}], u={self.uniform:.3g}, [{self.lower:.4g}, {self.upper:.4g}]"
                f"{', circular' if self.circular else ''})")


def _check_compatible(mixtures: tuple[BoundedGMM, ...]) -> None:
    if not mixtures:
        raise ValueError("product() needs at least one mixture")
    first = mixtures[0]
    for m in mixtures[1:]:
        if (m.lower, m.upper, m.circular) != (first.lower, first.upper, first.circular):
            raise ValueError("mixtures in a product must share bounds and circularity")


def _pair_product(a: BoundedGMM, b: BoundedGMM) -> BoundedGMM:
    """Exact product of two bounded mixtures (K_a x K_b kernels + cross terms with the uniforms).

    Truncated kernel i has density A_i N(x | mu_i, v_i) on the bounds, amplitude A_i = w_i / Z_i;
    the product of two such is A_i A_j N(mu_i | mu_j, v_i + v_j) N(x | mu, v) with the usual
    precision-weighted mu, v, whose mass inside the bounds is that amplitude times Z(mu, v).
    """
    amp_a, amp_b = a.amplitudes(), b.amplitudes()
    mi, mj = a.means[:, None], b.means[None, :]
    vi, vj = a.variances[:, None], b.variances[None, :]
    if a.circular:  # nearest image of b's kernel to a's (exact for kernels narrow vs the period)
        per = a.width
        mj = mi + (np.mod(mj - mi + 0.5 * per, per) - 0.5 * per)
    s = vi + vj
    var = vi * vj / s
    mean = (mi * vj + mj * vi) / s
    amp = amp_a[:, None] * amp_b[None, :] * gauss_pdf(mi, mj, s)
    means = [mean.ravel()]
    variances = [var.ravel()]
    amps = [amp.ravel()]
    if b.uniform > 0.0:
        means.append(a.means)
        variances.append(a.variances)
        amps.append(amp_a * b.uniform)
    if a.uniform > 0.0:
        means.append(b.means)
        variances.append(b.variances)
        amps.append(amp_b * a.uniform)
    m = np.concatenate(means)
    v = np.concatenate(variances)
    A = np.concatenate(amps)
    out = BoundedGMM(m, v, np.zeros_like(m), a.uniform * b.uniform, a.lower, a.upper, a.circular)
    w = A * out.truncation()
    return BoundedGMM(m, v, w, a.uniform * b.uniform, a.lower, a.upper, a.circular)


def product(*mixtures: BoundedGMM, drop_negligible: bool = False) -> BoundedGMM:
    """Exact, unreduced product of bounded mixtures (all with the same bounds).

    The result has prod(K_i + [u_i > 0]) kernels (less the all-uniform one, which is the new uniform
    part) and is not normalised.  With ``drop_negligible`` kernels below 1e-12 of the total mass are
    dropped, which changes nothing measurable but keeps chains of products small.
    """
    _check_compatible(mixtures)
    out = mixtures[0]
    for m in mixtures[1:]:
        out = _pair_product(out, m)
        if drop_negligible:
            out = _drop_negligible(out)
    return out


def _drop_negligible(m: BoundedGMM) -> BoundedGMM:
    tot = m.total_mass()
    keep = m.weights > _NEGLIGIBLE * tot
    return BoundedGMM(m.means[keep], m.variances[keep], m.weights[keep], m.uniform, m.lower,
                      m.upper, m.circular)


def convolve(mixture: BoundedGMM, gain: float = 1.0, offset: float = 0.0,
             noise_var: float = 0.0) -> BoundedGMM:
    """Message through the linear-Gaussian compatibility y = gain * x + offset + N(0, noise_var).

    Exact per kernel (mean -> gain mu + offset, var -> gain^2 var + noise_var).  The uniform part
    stays uniform on the same bounds with its mass kept: the bounds are the variable's physical
    limits, so the spread-out uniform is cut back to them.
    """
    if gain == 0.0 and noise_var <= 0.0:
        raise ValueError("gain 0 needs noise_var > 0")
    m = gain * mixture.means + offset
    v = gain**2 * mixture.variances + noise_var
    amp = mixture.amplitudes()  # an untruncated kernel keeps its mass through the convolution
    out = BoundedGMM(m, v, amp, mixture.uniform, mixture.lower, mixture.upper, mixture.circular)
    w = amp * out.truncation()
    return BoundedGMM(m, v, w, mixture.uniform, mixture.lower, mixture.upper, mixture.circular)


def integrated_squared_error(a: BoundedGMM, b: BoundedGMM, n_grid: int = 20001) -> float:
    """ISE = integral (p_a - p_b)^2 dx over the common bounds (or +- 8 sigma when unbounded),
    by the trapezoid rule on a fine grid."""
    lo, hi = a.lower, a.upper
    if not (math.isfinite(lo) and math.isfinite(hi)):
        ms = np.concatenate([a.means, b.means])
        ss = np.sqrt(np.concatenate([a.variances, b.variances]))
        lo, hi = float(np.min(ms - 10 * ss)), float(np.max(ms + 10 * ss))
    x = np.linspace(lo, hi, n_grid)
    d = a.pdf(x) - b.pdf(x)
    return float(np.trapezoid(d * d, x))
