"""Mixture reduction: back to K kernels after products.

Two reducers:

* :func:`resample_paper` - the paper's Section 3.4 algorithm, with DESIGN.md errata 4's reading of
  its garbled step 6 and the leftover mass put into the uniform part.
* :func:`reduce_runnalls` - Runnalls (2007) greedy merging: repeatedly merge the pair whose
  moment-preserving merge has the smallest upper bound on the KL divergence it causes.  Mass and
  the first two moments of the kernel part are preserved exactly.
"""

from __future__ import annotations

import math

import numpy as np

from fusion_core.mixture import SQRT_2PI, BoundedGMM, gauss_pdf

#: iterations of the width search in resample_paper (the step halves each time: 2^-40 of sigma)
_MAX_WIDTH_STEPS = 40


def resample_paper(
    mixture: BoundedGMM, K: int = 5, threshold: float = 0.1, allow_err: float = 0.1
) -> BoundedGMM:
    """The paper's resampling algorithm (Hollick et al. 2016, Section 3.4).

    Builds up to ``K`` new kernels one at a time from the residual R = (mixture kernels - new
    kernels so far):

    1. evaluate R at the lower bound, the upper bound and every kernel mean; mu = the argmax;
    2. stop if R(mu) < threshold * (the mixture's highest value) - the printed *absolute* 0.1 would
       depend on the variable's units, so it is read relative to the mixture's peak;
    3. sigma = the mean kernel standard deviation of the mixture;
    4. w = sigma sqrt(2 pi) R(mu) (the kernel that matches R's height at mu);
    5. devstep = sigma / 2;
    6. err = R(mu + sigma) + R(mu - sigma) - 2 w N(mu + sigma | mu, sigma^2) (errata 4): the
       residual's height one sigma out against the new kernel's;
    7. stop the width search once |err| < allow_err * R(mu);
    8. err > 0: the residual is wider than the kernel, sigma += devstep; else sigma -= devstep;
    9. devstep /= 2, recompute w with the new sigma, go to 6;
    10. subtract the new kernel from R and add it to the new mixture; repeat from 1.

    The mass the new kernels do not cover goes to the uniform part, so total mass is kept (when
    the new kernels cover more than there was, the uniform part is left as it was).
    A single Gaussian comes out unchanged; kernels of the input's uniform part are kept as they are.
    """
    if K < 1:
        raise ValueError(f"K must be >= 1, got {K}")
    if not (0.0 < threshold < 1.0 and allow_err > 0.0):
        raise ValueError("need 0 < threshold < 1 and allow_err > 0")
    n = mixture.n_kernels
    if n == 0:
        return mixture
    lo, hi = mixture.lower, mixture.upper
    # untruncated representation of the residual: amplitudes, means, sigmas (new kernels negative)
    r_amp = list(mixture.amplitudes())
    r_mu = list(mixture.means)
    r_sig = list(np.sqrt(mixture.variances))
    per = mixture.width if mixture.circular else 0.0

    def resid(x: float) -> float:
        a, m, s = np.asarray(r_amp), np.asarray(r_mu), np.asarray(r_sig)
        if per:
            d = np.mod(x - m + 0.5 * per, per) - 0.5 * per
            return float(np.sum(a * gauss_pdf(d, 0.0, s * s)))
        return float(np.sum(a * gauss_pdf(x, m, s * s)))

    candidates0 = [m for m in mixture.means]
    if math.isfinite(lo) and math.isfinite(hi) and not per:
        candidates0 += [lo, hi]
    peak = max(resid(x) for x in candidates0)
    if peak <= 0.0:
        return mixture
    sigma0 = float(np.mean(np.sqrt(mixture.variances)))
    new_mu: list[float] = []
    new_sig: list[float] = []
    new_amp: list[float] = []
    while len(new_mu) < K:
        cands = candidates0 + new_mu
        vals = [resid(x) for x in cands]
        i = int(np.argmax(vals))
        mu, top = float(cands[i]), float(vals[i])
        if top < threshold * peak:
            break
        sigma = sigma0
        devstep = sigma / 2.0
        w = sigma * SQRT_2PI * top
        for _ in range(_MAX_WIDTH_STEPS):
            err = resid(mu + sigma) + resid(mu - sigma) - 2.0 * w * float(
                gauss_pdf(mu + sigma, mu, sigma * sigma))
            if abs(err) < allow_err * top:
                break
            sigma = sigma + devstep if err > 0.0 else max(sigma - devstep, 1e-3 * sigma0)
            devstep /= 2.0
            w = sigma * SQRT_2PI * top
        r_amp.append(-w)
        r_mu.append(mu)
        r_sig.append(sigma)
        new_mu.append(mu)
        new_sig.append(sigma)
        new_amp.append(w)
    var = np.asarray(new_sig) ** 2
    out = BoundedGMM(new_mu, var, np.asarray(new_amp), 0.0, lo, hi, mixture.circular)
    masses = np.asarray(new_amp) * out.truncation()
    leftover = mixture.kernel_mass() - float(np.sum(masses))
    uniform = mixture.uniform
    if leftover > 0.0 and math.isfinite(lo) and math.isfinite(hi):
        uniform += leftover / (hi - lo)
    return BoundedGMM(new_mu, var, masses, uniform, lo, hi, mixture.circular)


def _merge(w1: float, m1: float, v1: float, w2: float, m2: float, v2: float,
           per: float) -> tuple[float, float, float]:
    """Moment-preserving merge of two weighted 1-D Gaussians (nearest image when circular)."""
    if per:
        m2 = m1 + ((m2 - m1 + 0.5 * per) % per - 0.5 * per)
    w = w1 + w2
    a, b = w1 / w, w2 / w
    m = a * m1 + b * m2
    v = a * v1 + b * v2 + a * b * (m1 - m2) ** 2
    return w, m, v


def runnalls_cost(w1: float, m1: float, v1: float, w2: float, m2: float, v2: float,
                  per: float = 0.0) -> float:
    """Runnalls' upper bound on KL(before || after) for merging two kernels:
    B = 0.5 [(w1 + w2) log v12 - w1 log v1 - w2 log v2]."""
    w, _, v = _merge(w1, m1, v1, w2, m2, v2, per)
    return 0.5 * (w * math.log(v) - w1 * math.log(v1) - w2 * math.log(v2))


def reduce_runnalls(mixture: BoundedGMM, K: int = 5) -> BoundedGMM:
    """Greedy Runnalls (2007) reduction of the kernel part to at most K kernels.

    Mass, mean and variance of the (untruncated) kernel part are preserved exactly; the uniform
    part is untouched.  With K or fewer kernels the mixture is returned unchanged.
    """
    if K < 1:
        raise ValueError(f"K must be >= 1, got {K}")
    if mixture.n_kernels <= K:
        return mixture
    per = mixture.width if mixture.circular else 0.0
    w = list(mixture.amplitudes())
    m = list(mixture.means)
    v = list(mixture.variances)
    alive = [x > 0.0 for x in w]
    n = len(w)
    cost = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            if alive[i] and alive[j]:
                cost[i, j] = runnalls_cost(w[i], m[i], v[i], w[j], m[j], v[j], per)
    count = sum(alive)
    while count > K:
        ii, jj = np.unravel_index(int(np.argmin(cost)), cost.shape)
        i, j = int(ii), int(jj)
        w[i], m[i], v[i] = _merge(w[i], m[i], v[i], w[j], m[j], v[j], per)
        alive[j] = False
        cost[j, :] = np.inf
        cost[:, j] = np.inf
        for k in range(n):
            if k != i and alive[k]:
                a, b = (i, k) if i < k else (k, i)
                cost[a, b] = runnalls_cost(w[a], m[a], v[a], w[b], m[b], v[b], per)
        count -= 1
    idx = [k for k in range(n) if alive[k]]
    mm, vv, aa = np.asarray(m)[idx], np.asarray(v)[idx], np.asarray(w)[idx]
    out = BoundedGMM(mm, vv, aa, mixture.uniform, mixture.lower, mixture.upper, mixture.circular)
    return BoundedGMM(mm, vv, aa * out.truncation(), mixture.uniform, mixture.lower,
                      mixture.upper, mixture.circular)
