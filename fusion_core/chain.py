"""Forward-backward belief propagation of bounded Gaussian mixtures along time chains (numba).

A *block* is a small joint variable (dimension d <= 3) held by every rigid-body node of a chain:
for example (x, v, a) along one ENU axis, or one orientation perturbation angle.  Neighbouring
nodes are tied by a linear-Gaussian compatibility function

    s[n+1] = F[n] s[n] + b[n] + N(0, Q[n])                                      (eqs. 7-9)

and each node carries scalar measurements (constant nodes) z = h . s + noise with likelihood

    (1 - eps) N(z | h . s, r) + eps / L          (eps = 0: Gaussian; L = the range of z)

so that a measurement can be outvoted: its uniform part is what lets a GNSS jump be rejected.

Messages are mixtures of at most K kernels plus a uniform part:

* forward messages (past -> node) in moment form: weights w_k, means m_k, covariances P_k, and
  the mass U of a uniform density on the block's bounded box; the product of a message with a
  Gaussian measurement stays at K kernels (a Kalman update per kernel); only a measurement with a
  uniform part (eps > 0) doubles the kernels, and only then is the message reduced (Runnalls).
* backward messages (future -> node) in information form: kernel j is the function
  exp(l_j - s' Lam_j s / 2 + eta_j' s), which may be flat in some directions (Lam singular), so a
  position-only measurement needs no fake prior on velocity.  The flat kernel (Lam = 0) is the
  backward message's uniform part.
* beliefs: b[n] = f[n] x beta[n] with f the forward message times the node's own measurements.

For a linear-Gaussian chain with one kernel and no uniform part this is exactly the two-filter
form of the Rauch-Tung-Striebel smoother; tests check it to 1e-6.

One call of :func:`sweep_block` passes one block; the blocks run in threads (it releases the GIL).
Its arrays hold every block of a chain set (B blocks, N nodes, d dimensions, K kernels) and come
grouped in small named tuples (numba takes them as they are, at no cost in speed):
:class:`Transitions`, :class:`Prior`, :class:`ObservationRows`, :class:`Box` (the model) and
:class:`Forward`, :class:`Backward`, :class:`Beliefs` (what the sweep writes), :class:`Span`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

LOG_2PI = math.log(2.0 * math.pi)
#: kernels holding less of a message's mass than this are dropped: their pull on any mean is below
#: 1e-4 of the kernel spacing, and a fresh outlier branch that the data do not support
#: (typically ~1e-5 for a GNSS fix) goes at once instead of lingering as K small hypotheses
PRUNE_REL = 1e-4
#: kernel pairs whose merge costs less than this (Runnalls' KL bound, weights normalised) are
#: merged even when there are no more than K: a hypothesis about one far-away measurement ("fix j
#: was an outlier") otherwise survives along the whole chain as a near-copy of the main kernel
MERGE_COST = 1e-4
#: a flat (uniform) backward kernel has all |Lam| below this
FLAT_EPS = 1e-300


# --------------------------------------------------------------------------- the kernels' inputs
class Transitions(NamedTuple):
    """s[n+1] = F[n] s[n] + b[n] + N(0, Q[n]): F (B, N-1, d, d), b (B, N-1, d), Q like F."""

    F: NDArray[np.float64]
    b: NDArray[np.float64]
    Q: NDArray[np.float64]


class Prior(NamedTuple):
    """Prior on node 0 per block: n kernels of weights w (B, K), means m (B, K, d), covariances
    P (B, K, d, d), and the mass U (B,) of the uniform box."""

    w: NDArray[np.float64]
    m: NDArray[np.float64]
    P: NDArray[np.float64]
    U: NDArray[np.float64]
    n: NDArray[np.int64]


class ObservationRows(NamedTuple):
    """Constant nodes packed per block, sorted by node: rows ptr[bi, n]:ptr[bi, n+1] belong to
    node n; h (B, M, d), z, r (variance), eps (outlier share), L (range of z) (B, M)."""

    ptr: NDArray[np.int64]
    h: NDArray[np.float64]
    z: NDArray[np.float64]
    r: NDArray[np.float64]
    eps: NDArray[np.float64]
    L: NDArray[np.float64]


class Box(NamedTuple):
    """Each block's bounded box: centre c and variance var (B, d) of its uniform density, and
    whether the block is a circular angle (B,)."""

    c: NDArray[np.float64]
    var: NDArray[np.float64]
    circular: NDArray[np.bool_]


class Forward(NamedTuple):
    """Forward messages in moment form: n (B, N) kernels of weights w (B, N, K), means m
    (B, N, K, d), covariances P (B, N, K, d, d); U (B, N) the uniform part's mass."""

    w: NDArray[np.float64]
    m: NDArray[np.float64]
    P: NDArray[np.float64]
    U: NDArray[np.float64]
    n: NDArray[np.int64]


class Backward(NamedTuple):
    """Backward messages in information form: n (B, N) kernels exp(ell - s'Lam s/2 + eta's),
    ell (B, N, K), Lam (B, N, K, d, d), eta (B, N, K, d)."""

    ell: NDArray[np.float64]
    Lam: NDArray[np.float64]
    eta: NDArray[np.float64]
    n: NDArray[np.int64]


class Beliefs(NamedTuple):
    """Belief moments per node: mean m (B, N, d), covariance P (B, N, d, d), uniform share u
    (B, N)."""

    m: NDArray[np.float64]
    P: NDArray[np.float64]
    u: NDArray[np.float64]


class Span(NamedTuple):
    """Which nodes a sweep recomputes: all for start = 0, stop = N - 1, tol < 0; an incremental
    update runs from ``start`` and stops past ``stop`` once beliefs move less than ``tol``."""

    start: int
    stop: int
    tol: float


# --------------------------------------------------------------------------- small dense algebra
@njit(cache=True)
def _inv_gauss_jordan(A, out, d):
    """out = A^-1 by Gauss-Jordan with partial pivoting; returns det(A)."""
    M = np.empty((d, 2 * d))
    for i in range(d):
        for j in range(d):
            M[i, j] = A[i, j]
            M[i, d + j] = 1.0 if i == j else 0.0
    det = 1.0
    for c in range(d):
        p = c
        for r in range(c + 1, d):
            if abs(M[r, c]) > abs(M[p, c]):
                p = r
        if p != c:
            for j in range(2 * d):
                t = M[c, j]
                M[c, j] = M[p, j]
                M[p, j] = t
            det = -det
        piv = M[c, c]
        det *= piv
        for j in range(2 * d):
            M[c, j] /= piv
        for r in range(d):
            if r != c:
                f = M[r, c]
                if f != 0.0:
                    for j in range(2 * d):
                        M[r, j] -= f * M[c, j]
    for i in range(d):
        for j in range(d):
            out[i, j] = M[i, d + j]
    return det


@njit(cache=True)
def _inv(A, out, d):
    """out = A^-1 (cofactors for d <= 3, Gauss-Jordan above); returns det(A)."""
    if d == 1:
        det = A[0, 0]
        out[0, 0] = 1.0 / det
        return det
    if d == 2:
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        idet = 1.0 / det
        out[0, 0] = A[1, 1] * idet
        out[0, 1] = -A[0, 1] * idet
        out[1, 0] = -A[1, 0] * idet
        out[1, 1] = A[0, 0] * idet
        return det
    if d > 3:
        return _inv_gauss_jordan(A, out, d)
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    idet = 1.0 / det
    out[0, 0] = c00 * idet
    out[1, 0] = c01 * idet
    out[2, 0] = c02 * idet
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * idet
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * idet
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * idet
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * idet
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * idet
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * idet
    return det


@njit(cache=True)
def wrap(x):
    """Angle to (-pi, pi]."""
    return x - 2.0 * math.pi * math.floor((x + math.pi) / (2.0 * math.pi))


# --------------------------------------------------------------------------- kernel operations
@njit(cache=True)
def _kalman(m, P, h, z, r, d, circ):
    """In-place scalar Kalman update of kernel (m, P); returns the log-likelihood of z."""
    Ph = np.empty(d)
    for i in range(d):
        acc = 0.0
        for j in range(d):
            acc += P[i, j] * h[j]
        Ph[i] = acc
    S = r
    hm = 0.0
    for i in range(d):
        S += h[i] * Ph[i]
        hm += h[i] * m[i]
    nu = z - hm
    if circ:
        nu = wrap(nu)
    for i in range(d):
        m[i] += Ph[i] * nu / S
    for i in range(d):
        for j in range(d):
            P[i, j] -= Ph[i] * Ph[j] / S
    return -0.5 * (LOG_2PI + math.log(S) + nu * nu / S)


@njit(cache=True)
def info_times_gauss(w_log, m, P, ell, Lam, eta, d, m_out, P_out):
    """Product of moment kernel exp(w_log) N(s | m, P) with information kernel
    exp(ell - s'Lam s/2 + eta's).  Writes the posterior mean/cov; returns the log mass.

    C = I + P Lam; P_post = C^-1 P; g = eta - Lam m; m_post = m + P_post g;
    log mass = w_log + ell - log|C|/2 - m'Lam m/2 + eta'm + g'P_post g/2.
    """
    C = np.empty((d, d))
    Ci = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            acc = 1.0 if i == j else 0.0
            for k in range(d):
                acc += P[i, k] * Lam[k, j]
            C[i, j] = acc
    detC = _inv(C, Ci, d)
    for i in range(d):
        for j in range(d):
            acc = 0.0
            for k in range(d):
                acc += Ci[i, k] * P[k, j]
            P_out[i, j] = acc
    for i in range(d):  # symmetrise
        for j in range(i + 1, d):
            a = 0.5 * (P_out[i, j] + P_out[j, i])
            P_out[i, j] = a
            P_out[j, i] = a
    g = np.empty(d)
    quad_m = 0.0
    lin = 0.0
    for i in range(d):
        acc = 0.0
        for k in range(d):
            acc += Lam[i, k] * m[k]
        g[i] = eta[i] - acc
        quad_m += m[i] * acc
        lin += eta[i] * m[i]
    quad_g = 0.0
    for i in range(d):
        acc = 0.0
        for k in range(d):
            acc += P_out[i, k] * g[k]
        m_out[i] = m[i] + acc
        quad_g += g[i] * acc
    return w_log + ell - 0.5 * math.log(max(detC, 1e-300)) - 0.5 * quad_m + lin + 0.5 * quad_g


@njit(cache=True)
def _runnalls_cost(w1, m1, P1, w2, m2, P2, d, tmp, tmpi):
    w = w1 + w2
    a = w1 / w
    b = w2 / w
    for i in range(d):
        for j in range(d):
            tmp[i, j] = a * P1[i, j] + b * P2[i, j] + a * b * (m1[i] - m2[i]) * (m1[j] - m2[j])
    det12 = _inv(tmp, tmpi, d)
    for i in range(d):
        for j in range(d):
            tmp[i, j] = P1[i, j]
    det1 = _inv(tmp, tmpi, d)
    for i in range(d):
        for j in range(d):
            tmp[i, j] = P2[i, j]
    det2 = _inv(tmp, tmpi, d)
    return 0.5 * (w * math.log(max(det12, 1e-300)) - w1 * math.log(max(det1, 1e-300))
                  - w2 * math.log(max(det2, 1e-300)))


@njit(cache=True)
def _merge_into(i, j, w, m, P, d):
    """Moment-preserving merge of kernel j into kernel i (arrays w[K], m[K,d], P[K,d,d])."""
    wt = w[i] + w[j]
    a = w[i] / wt
    b = w[j] / wt
    dm = np.empty(d)
    for k in range(d):
        dm[k] = m[i, k] - m[j, k]
    for k in range(d):
        for l in range(d):
            P[i, k, l] = a * P[i, k, l] + b * P[j, k, l] + a * b * dm[k] * dm[l]
    for k in range(d):
        m[i, k] = a * m[i, k] + b * m[j, k]
    w[i] = wt


@njit(cache=True)
def _prune(n, w, m, P, threshold):
    """Drop, in place, the kernels among the first n whose weight is not above threshold;
    returns the new count (survivors keep their order)."""
    o = 0
    for i in range(n):
        if w[i] > threshold:
            if o != i:
                w[o] = w[i]
                m[o] = m[i]
                P[o] = P[i]
            o += 1
    return o


@njit(cache=True)
def _reduce_moment(n, w, m, P, d, K):
    """Runnalls-reduce the first n kernels to at most K in place; returns the new count.
    Kernels below PRUNE_REL of the total are dropped first."""
    tot = 0.0
    for i in range(n):
        tot += w[i]
    n = _prune(n, w, m, P, PRUNE_REL * tot)
    if n <= 1:
        return n
    tmp = np.empty((d, d))
    tmpi = np.empty((d, d))
    cost = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            cost[i, j] = _runnalls_cost(w[i], m[i], P[i], w[j], m[j], P[j], d, tmp, tmpi)
    alive = np.ones(n, dtype=np.bool_)
    count = n
    while count > 1:
        best = np.inf
        bi = 0
        bj = 1
        for i in range(n):
            if alive[i]:
                for j in range(i + 1, n):
                    if alive[j] and cost[i, j] < best:
                        best = cost[i, j]
                        bi = i
                        bj = j
        if count <= K and best > MERGE_COST * tot:
            break
        _merge_into(bi, bj, w, m, P, d)
        alive[bj] = False
        count -= 1
        for k in range(n):
            if alive[k] and k != bi:
                a = min(k, bi)
                c = max(k, bi)
                cost[a, c] = _runnalls_cost(w[a], m[a], P[a], w[c], m[c], P[c], d, tmp, tmpi)
    # compact
    o = 0
    for i in range(n):
        if alive[i]:
            if o != i:
                w[o] = w[i]
                m[o] = m[i]
                P[o] = P[i]
            o += 1
    return o


@njit(cache=True)
def _predict_moment(n, w, m, P, F, b, Q, d, circ):
    """Forward message through s' = F s + b + N(0, Q), in place (exact per kernel)."""
    tmp = np.empty((d, d))
    mm = np.empty(d)
    for k in range(n):
        for i in range(d):
            acc = b[i]
            for j in range(d):
                acc += F[i, j] * m[k, j]
            mm[i] = acc
        for i in range(d):
            m[k, i] = wrap(mm[i]) if circ else mm[i]
        for i in range(d):  # tmp = F P
            for j in range(d):
                acc = 0.0
                for l in range(d):
                    acc += F[i, l] * P[k, l, j]
                tmp[i, j] = acc
        for i in range(d):  # P = tmp F' + Q
            for j in range(d):
                acc = Q[i, j]
                for l in range(d):
                    acc += tmp[i, l] * F[j, l]
                P[k, i, j] = acc


@njit(cache=True)
def _predict_info(n, ell, Lam, eta, F, b, Q, d):
    """Backward message from node n+1 to node n through s' = F s + b + N(0, Q), in place.

    With A = I + Q Lam:  Lam_y = Lam A^-1,  eta_y = A^-T eta,
    ell_y = ell + eta' A^-1 Q eta / 2 - log|A| / 2;  then s' = F s + b:
    Lam_s = F' Lam_y F,  eta_s = F'(eta_y - Lam_y b),  ell_s = ell_y - b'Lam_y b / 2 + eta_y' b.
    Exact, and valid for singular Lam.
    """
    A = np.empty((d, d))
    Ai = np.empty((d, d))
    Ly = np.empty((d, d))
    ey = np.empty(d)
    t = np.empty(d)
    for k in range(n):
        for i in range(d):
            for j in range(d):
                acc = 1.0 if i == j else 0.0
                for l in range(d):
                    acc += Q[i, l] * Lam[k, l, j]
                A[i, j] = acc
        detA = _inv(A, Ai, d)
        for i in range(d):
            for j in range(d):
                acc = 0.0
                for l in range(d):
                    acc += Lam[k, i, l] * Ai[l, j]
                Ly[i, j] = acc
        for i in range(d):
            for j in range(i + 1, d):
                a = 0.5 * (Ly[i, j] + Ly[j, i])
                Ly[i, j] = a
                Ly[j, i] = a
        for i in range(d):
            acc = 0.0
            for l in range(d):
                acc += Ai[l, i] * eta[k, l]
            ey[i] = acc
        # eta' A^-1 Q eta
        quad = 0.0
        for i in range(d):
            acc = 0.0
            for l in range(d):
                acc += Q[i, l] * eta[k, l]
            t[i] = acc
        for i in range(d):
            acc = 0.0
            for l in range(d):
                acc += Ai[i, l] * t[l]
            quad += eta[k, i] * acc
        ell_y = ell[k] + 0.5 * quad - 0.5 * math.log(max(detA, 1e-300))
        # substitute y = F s + b
        for i in range(d):
            acc = 0.0
            for l in range(d):
                acc += Ly[i, l] * b[l]
            t[i] = acc  # Lam_y b
        bLb = 0.0
        eb = 0.0
        for i in range(d):
            bLb += b[i] * t[i]
            eb += ey[i] * b[i]
        ell[k] = ell_y - 0.5 * bLb + eb
        for i in range(d):
            acc = 0.0
            for l in range(d):
                acc += F[l, i] * (ey[l] - t[l])
            eta[k, i] = acc
        for i in range(d):  # A = Ly F
            for j in range(d):
                acc = 0.0
                for l in range(d):
                    acc += Ly[i, l] * F[l, j]
                A[i, j] = acc
        for i in range(d):  # Lam = F' A
            for j in range(d):
                acc = 0.0
                for l in range(d):
                    acc += F[l, i] * A[l, j]
                Lam[k, i, j] = acc


@njit(cache=True)
def _is_flat(Lam, d):
    for i in range(d):
        for j in range(d):
            if abs(Lam[i, j]) > FLAT_EPS:
                return False
    return True


# --------------------------------------------------------------------------- per-node steps
@njit(cache=True)
def _filter_node(bi, n, n_in, w, m, P, U, obs, box, K, work):
    """Multiply the forward message of block bi at node n (n_in kernels in w/m/P, uniform mass
    U) by the node's measurements.  Work arrays ``work`` = (wk, mk, Pk) hold up to 2K+1
    kernels.  Returns (count, U) with the result (normalised) in w/m/P."""
    obs_ptr, oh_b, oz_b, orr_b, oeps_b, oL_b = obs
    obs_lo, obs_hi = obs_ptr[bi, n], obs_ptr[bi, n + 1]
    oh, oz, orr, oeps, oL = oh_b[bi], oz_b[bi], orr_b[bi], oeps_b[bi], oL_b[bi]
    box_c, box_var, circ = box.c[bi], box.var[bi], box.circular[bi]
    d = m.shape[1]
    wk, mk, Pk = work
    cnt = n_in
    for k in range(cnt):
        wk[k] = w[k]
        mk[k] = m[k]
        Pk[k] = P[k]
    for o in range(obs_lo, obs_hi):
        h = oh[o]
        z = oz[o]
        r = orr[o]
        eps = oeps[o]
        L = oL[o]
        # the uniform part's product with the Gaussian part: a new kernel from the box moments
        Lh = 0.0
        for i in range(d):
            Lh += h[i] * h[i] * box_var[i]
        Lh = math.sqrt(12.0 * Lh)
        new_from_u = U > 0.0
        if eps > 0.0:
            base = cnt
            for k in range(cnt):  # outlier branch keeps the kernel as it is
                wk[base + k] = wk[k] * eps / L
                mk[base + k] = mk[k]
                Pk[base + k] = Pk[k]
            for k in range(cnt):
                ll = _kalman(mk[k], Pk[k], h, z, r, d, circ)
                wk[k] *= (1.0 - eps) * math.exp(ll)
            cnt = 2 * cnt
        else:
            for k in range(cnt):
                ll = _kalman(mk[k], Pk[k], h, z, r, d, circ)
                wk[k] *= math.exp(ll)
        if new_from_u:
            for i in range(d):
                mk[cnt, i] = box_c[i]
                for j in range(d):
                    Pk[cnt, i, j] = box_var[i] if i == j else 0.0
            _kalman(mk[cnt], Pk[cnt], h, z, r, d, circ)
            wk[cnt] = U * (1.0 - eps) / Lh
            cnt += 1
            U = U * eps / L
        # normalise and prune
        tot = U
        for k in range(cnt):
            tot += wk[k]
        if not tot > 0.0:  # every kernel underflowed: keep the measurement alone (a restart)
            for i in range(d):
                mk[0, i] = box_c[i]
                for j in range(d):
                    Pk[0, i, j] = box_var[i] if i == j else 0.0
            _kalman(mk[0], Pk[0], h, z, r, d, circ)
            wk[0] = 1.0
            cnt = 1
            tot = 1.0
            U = 0.0
        for k in range(cnt):
            wk[k] /= tot
        cnt = _prune(cnt, wk, mk, Pk, PRUNE_REL)
        U /= tot
        if U < PRUNE_REL:
            U = 0.0
        if cnt > K or (eps > 0.0 and cnt > 1):
            cnt = _reduce_moment(cnt, wk, mk, Pk, d, K)
    for k in range(cnt):
        w[k] = wk[k]
        m[k] = mk[k]
        P[k] = Pk[k]
    return cnt, U


@njit(cache=True)
def _forward_one(bi, n, trans, prior, obs, box, K, fwd, work):
    """Compute filtered message f[n] of block bi (from f[n-1] or the prior); ``work``: arrays
    (w, m, P) of 2K+2 kernels."""
    F, bb, Q = trans
    pw, pm, pP, pU, pn = prior
    circ = box.circular
    fw, fm, fP, fU, fn = fwd
    d = fm.shape[3]
    w = fw[bi, n]
    m = fm[bi, n]
    P = fP[bi, n]
    if n == 0:
        cnt = pn[bi]
        for k in range(cnt):
            w[k] = pw[bi, k]
            m[k] = pm[bi, k]
            P[k] = pP[bi, k]
        U = pU[bi]
    else:
        cnt = fn[bi, n - 1]
        for k in range(cnt):
            w[k] = fw[bi, n - 1, k]
            m[k] = fm[bi, n - 1, k]
            P[k] = fP[bi, n - 1, k]
        U = fU[bi, n - 1]
        _predict_moment(cnt, w, m, P, F[bi, n - 1], bb[bi, n - 1], Q[bi, n - 1], d, circ[bi])
    cnt, U = _filter_node(bi, n, cnt, w, m, P, U, obs, box, K, work)
    fn[bi, n] = cnt
    fU[bi, n] = U


@njit(cache=True)
def _moment_match(cnt, w, m, P, U, box_c, box_var, d, mean, cov):
    tot = U
    for i in range(d):
        mean[i] = U * box_c[i]
    for k in range(cnt):
        tot += w[k]
        for i in range(d):
            mean[i] += w[k] * m[k, i]
    for i in range(d):
        mean[i] /= tot
    for i in range(d):
        for j in range(d):
            bv = box_var[i] if i == j else 0.0
            acc = U * (bv + (box_c[i] - mean[i]) * (box_c[j] - mean[j]))
            for k in range(cnt):
                acc += w[k] * (P[k, i, j] + (m[k, i] - mean[i]) * (m[k, j] - mean[j]))
            cov[i, j] = acc / tot


@njit(cache=True)
def _logaddexp(a, b):
    if a == -np.inf:
        return b
    if b == -np.inf:
        return a
    mx = max(a, b)
    return mx + math.log(math.exp(a - mx) + math.exp(b - mx))


@njit(cache=True)
def _belief_node(bi, n, fwd, bwd, box, bel):
    """Belief moments at node n = f[n] x beta[n]; prunes negligible backward kernels.

    The forward uniform part times a flat backward kernel stays uniform (bel_u is its share);
    times any other backward kernel it is taken as the box's moment-matched Gaussian.
    """
    fw, fm, fP, fU, fn = fwd
    bell, bLam, beta, bn = bwd
    box_c, box_var, circ = box
    bel_m, bel_P, bel_u = bel
    d = fm.shape[3]
    nf = fn[bi, n]
    nb = bn[bi, n]
    npair = (nf + 1) * nb
    lw = np.empty(npair)
    owner = np.empty(npair, dtype=np.int64)
    pm = np.empty((npair, d))
    pP = np.empty((npair, d, d))
    bc = box_c[bi]
    bP = np.zeros((d, d))
    for i in range(d):
        bP[i, i] = box_var[bi, i]
    eta2 = np.empty(d)
    q = 0
    flat_log = -np.inf  # log mass of the part that stays uniform
    for j in range(nb):
        Lam = bLam[bi, n, j]
        ell = bell[bi, n, j]
        for k in range(nf):
            mk = fm[bi, n, k]
            for i in range(d):
                eta2[i] = beta[bi, n, j, i]
            ell2 = ell
            if circ[bi] and Lam[0, 0] > 0.0:
                # move the backward kernel's mean to the image nearest the forward kernel
                mu_b = eta2[0] / Lam[0, 0]
                shift = wrap(mu_b - mk[0]) - (mu_b - mk[0])
                eta2[0] += Lam[0, 0] * shift
                ell2 = ell - 0.5 * Lam[0, 0] * (shift * shift + 2.0 * shift * mu_b)
            lw[q] = info_times_gauss(math.log(fw[bi, n, k]), mk, fP[bi, n, k], ell2, Lam,
                                      eta2, d, pm[q], pP[q])
            owner[q] = j
            q += 1
        if fU[bi, n] > 0.0:
            if _is_flat(Lam, d):
                flat_log = _logaddexp(flat_log, math.log(fU[bi, n]) + ell)
            else:
                lw[q] = info_times_gauss(math.log(fU[bi, n]), bc, bP, ell, Lam, beta[bi, n, j],
                                          d, pm[q], pP[q])
                owner[q] = j
                q += 1
    mx = flat_log
    for i in range(q):
        if lw[i] > mx:
            mx = lw[i]
    tot = 0.0
    wts = np.empty(q)
    for i in range(q):
        wts[i] = math.exp(lw[i] - mx)
        tot += wts[i]
    uw = math.exp(flat_log - mx) if flat_log > -np.inf else 0.0
    tot += uw
    mean = bel_m[bi, n]
    cov = bel_P[bi, n]
    if circ[bi]:
        # circular mean of the kernels (d == 1), then the spread about it
        sx = 0.0
        sy = 0.0
        for i in range(q):
            sx += wts[i] * math.cos(pm[i, 0]) * math.exp(-0.5 * pP[i, 0, 0])
            sy += wts[i] * math.sin(pm[i, 0]) * math.exp(-0.5 * pP[i, 0, 0])
        c = math.atan2(sy, sx) if q > 0 else bc[0]
        mean[0] = c
        acc = uw * bP[0, 0]
        for i in range(q):
            dd = wrap(pm[i, 0] - c)
            acc += wts[i] * (pP[i, 0, 0] + dd * dd)
        cov[0, 0] = acc / tot
    else:
        for a in range(d):
            acc = uw * bc[a]
            for i in range(q):
                acc += wts[i] * pm[i, a]
            mean[a] = acc / tot
        for a in range(d):
            for b in range(d):
                acc = uw * (bP[a, b] + (bc[a] - mean[a]) * (bc[b] - mean[b]))
                for i in range(q):
                    acc += wts[i] * (pP[i, a, b] + (pm[i, a] - mean[a]) * (pm[i, b] - mean[b]))
                cov[a, b] = acc / tot
    bel_u[bi, n] = uw / tot
    # prune backward kernels that contribute nothing to the belief
    keep = np.zeros(nb, dtype=np.bool_)
    for i in range(q):
        if wts[i] > PRUNE_REL * tot:
            keep[owner[i]] = True
    if uw > 0.0:
        for j in range(nb):
            if _is_flat(bLam[bi, n, j], d):
                keep[j] = True
    o = 0
    for j in range(nb):
        if keep[j]:
            if o != j:
                bell[bi, n, o] = bell[bi, n, j]
                bLam[bi, n, o] = bLam[bi, n, j]
                beta[bi, n, o] = beta[bi, n, j]
            o += 1
    if o == 0:  # numerically lost: keep the flat message
        o = 1
        bell[bi, n, 0] = 0.0
        bLam[bi, n, 0] = 0.0
        beta[bi, n, 0] = 0.0
    bn[bi, n] = o


@njit(cache=True)
def _reduce_info(cnt, ell, Lam, eta, ref_m, ref_P, d, K):
    """Reduce backward kernels to K by Runnalls merging in the space of (kernel x reference),
    where every kernel is a proper Gaussian; then divide the reference back out."""
    w = np.empty(cnt)
    m = np.empty((cnt, d))
    P = np.empty((cnt, d, d))
    lw = np.empty(cnt)
    for k in range(cnt):
        lw[k] = info_times_gauss(0.0, ref_m, ref_P, ell[k], Lam[k], eta[k], d, m[k], P[k])
    mx = lw[0]
    for k in range(cnt):
        if lw[k] > mx:
            mx = lw[k]
    for k in range(cnt):
        w[k] = math.exp(lw[k] - mx)
    n = _reduce_moment(cnt, w, m, P, d, K)
    Ri = np.empty((d, d))
    _inv(ref_P, Ri, d)
    Pi = np.empty((d, d))
    for k in range(n):
        _inv(P[k], Pi, d)
        for i in range(d):
            for j in range(d):
                Lam[k, i, j] = Pi[i, j] - Ri[i, j]
        # keep Lam positive semi-definite (merging can widen past the reference)
        if d == 1:
            if Lam[k, 0, 0] < 0.0:
                Lam[k, 0, 0] = 0.0
        else:
            ev, V = np.linalg.eigh(Lam[k].copy())
            neg = False
            for i in range(d):
                if ev[i] < 0.0:
                    ev[i] = 0.0
                    neg = True
            if neg:
                for i in range(d):
                    for j in range(d):
                        acc = 0.0
                        for l in range(d):
                            acc += V[i, l] * ev[l] * V[j, l]
                        Lam[k, i, j] = acc
        for i in range(d):
            acc = 0.0
            acc2 = 0.0
            for j in range(d):
                acc += Pi[i, j] * m[k, j]
                acc2 += Ri[i, j] * ref_m[j]
            eta[k, i] = acc - acc2
        # choose ell so that the kernel times the reference has the merged mass
        mt = np.empty(d)
        Pt = np.empty((d, d))
        l0 = info_times_gauss(0.0, ref_m, ref_P, 0.0, Lam[k], eta[k], d, mt, Pt)
        ell[k] = math.log(w[k]) + mx - l0
    return n


@njit(cache=True)
def _backward_one(bi, n, trans, obs, box, K, fwd, bwd, bel, is_last):
    """Belief at node n, then the backward message beta[n-1] (if n > 0)."""
    F, bb, Q = trans
    obs_ptr, oh, oz, orr, oeps, oL = obs
    box_c, box_var, circ = box
    fw, fm, fP, fU, fn = fwd
    bell, bLam, beta, bn = bwd
    d = fm.shape[3]
    if is_last:
        bn[bi, n] = 1
        bell[bi, n, 0] = 0.0
        bLam[bi, n, 0] = 0.0
        beta[bi, n, 0] = 0.0
    _belief_node(bi, n, fwd, bwd, box, bel)
    if n == 0:
        return
    # beta~[n] = phi[n] x beta[n], in work arrays of 2K+1 kernels
    cnt = bn[bi, n]
    K2 = 2 * K + 2
    ell = np.empty(K2)
    Lam = np.empty((K2, d, d))
    eta = np.empty((K2, d))
    for k in range(cnt):
        ell[k] = bell[bi, n, k]
        Lam[k] = bLam[bi, n, k]
        eta[k] = beta[bi, n, k]
    # reference for circular unwrapping and reduction: moments of the predicted forward message
    ref_m = np.empty(d)
    ref_P = np.empty((d, d))
    _moment_match(fn[bi, n - 1], fw[bi, n - 1], fm[bi, n - 1], fP[bi, n - 1], fU[bi, n - 1],
                  box_c[bi], box_var[bi], d, ref_m, ref_P)
    tw = np.ones(1)
    tm = ref_m.reshape((1, d)).copy()
    tP = ref_P.reshape((1, d, d)).copy()
    _predict_moment(1, tw, tm, tP, F[bi, n - 1], bb[bi, n - 1], Q[bi, n - 1], d, circ[bi])
    ref_m = tm[0]
    ref_P = tP[0]
    for o in range(obs_ptr[bi, n], obs_ptr[bi, n + 1]):
        h = oh[bi, o]
        z = oz[bi, o]
        r = orr[bi, o]
        eps = oeps[bi, o]
        if circ[bi]:  # unwrap the measurement next to the reference
            hm = 0.0
            for i in range(d):
                hm += h[i] * ref_m[i]
            z = hm + wrap(z - hm)
        base = cnt
        if eps > 0.0:
            for k in range(cnt):
                ell[base + k] = ell[k] + math.log(eps / oL[bi, o])
                Lam[base + k] = Lam[k]
                eta[base + k] = eta[k]
        cst = -0.5 * (LOG_2PI + math.log(r) + z * z / r) + (math.log(1.0 - eps) if eps > 0 else 0.0)
        for k in range(cnt):
            for i in range(d):
                eta[k, i] += h[i] * z / r
                for j in range(d):
                    Lam[k, i, j] += h[i] * h[j] / r
            ell[k] += cst
        if eps > 0.0:
            cnt = 2 * cnt
        if cnt > K or (eps > 0.0 and cnt > 1):
            cnt = _reduce_info(cnt, ell, Lam, eta, ref_m, ref_P, d, K)
    mx = ell[0]
    for k in range(cnt):
        if ell[k] > mx:
            mx = ell[k]
    for k in range(cnt):
        ell[k] -= mx
    _predict_info(cnt, ell, Lam, eta, F[bi, n - 1], bb[bi, n - 1], Q[bi, n - 1], d)
    for k in range(cnt):
        bell[bi, n - 1, k] = ell[k]
        bLam[bi, n - 1, k] = Lam[k]
        beta[bi, n - 1, k] = eta[k]
    bn[bi, n - 1] = cnt


@njit(cache=True)
def _changed(bi, n, old_m, old_P, new_m, new_P, d, tol):
    for i in range(d):
        s = math.sqrt(max(old_P[i, i], 1e-300))
        if abs(new_m[bi, n, i] - old_m[i]) > tol * s:
            return True
        if abs(new_P[bi, n, i, i] - old_P[i, i]) > tol * old_P[i, i]:
            return True
    return False


@njit(cache=True, nogil=True)
def sweep_block(bi, trans, prior, obs, box, K, fwd, bwd, bel, span, touched):
    """One forward-backward pass over block ``bi`` (releases the GIL: blocks run in threads),
    writing ``fwd``, ``bwd`` and ``bel``.

    For a full pass: start = 0, stop = N - 1, tol < 0 (``span``).  For an incremental update
    after new measurements on nodes start..stop: the forward pass runs from ``start`` and stops
    once past ``stop`` when the filtered message no longer changes (relative ``tol``); the
    backward pass runs down from where the forward pass stopped and stops once below ``start``
    when the belief no longer changes.  ``touched[bi, n]`` is set for every node recomputed.
    """
    start, stop, tol = span
    box_c, box_var, _circ = box
    fw, fm, fP, fU, fn = fwd
    bel_m, bel_P, _bel_u = bel
    N = fm.shape[1]
    d = fm.shape[3]
    wk = np.empty(2 * K + 2)
    mk = np.empty((2 * K + 2, d))
    Pk = np.empty((2 * K + 2, d, d))
    old_m = np.empty(d)
    old_P = np.empty((d, d))
    last = N - 1
    for n in range(start, N):
        if tol >= 0.0 and n > stop:
            _moment_match(fn[bi, n], fw[bi, n], fm[bi, n], fP[bi, n], fU[bi, n], box_c[bi],
                          box_var[bi], d, old_m, old_P)
        _forward_one(bi, n, trans, prior, obs, box, K, fwd, (wk, mk, Pk))
        touched[bi, n] = True
        if tol >= 0.0 and n > stop:
            nm = np.empty((1, 1, d))
            nP = np.empty((1, 1, d, d))
            _moment_match(fn[bi, n], fw[bi, n], fm[bi, n], fP[bi, n], fU[bi, n], box_c[bi],
                          box_var[bi], d, nm[0, 0], nP[0, 0])
            if not _changed(0, 0, old_m, old_P, nm, nP, d, tol):
                last = n
                break
    top = max(last, stop) if tol >= 0.0 else N - 1
    for n in range(top, -1, -1):
        if tol >= 0.0 and n < start:
            for i in range(d):
                old_m[i] = bel_m[bi, n, i]
                for j in range(d):
                    old_P[i, j] = bel_P[bi, n, i, j]
        _backward_one(bi, n, trans, obs, box, K, fwd, bwd, bel, n == N - 1)
        touched[bi, n] = True
        if tol >= 0.0 and n < start:
            if not _changed(bi, n, old_m, old_P, bel_m, bel_P, d, tol):
                break
