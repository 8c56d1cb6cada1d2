"""Preintegrated accelerometer intervals: they drive the motion model between rigid bodies."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusion_core.nodes.base import (
    UNIFORM_ANGLE_VAR,
    WHITE_SHARE,
    AngleBeliefs,
    Chains,
    ConstantNode,
    Reference,
    Solution,
    as_samples,
    nearest_node,
)
from fusion_core.rotation import G


@dataclass
class PreintegratedImu(ConstantNode):
    """Accelerometer samples summarised over the intervals [t0, t1] between consecutive rigid
    bodies (the default graph; see :mod:`fusion_core.summarise`):

        dv = integral of R(t0)^T R(t) f dt,   dp = double integral,

    in the device frame at t0 (gravity reaction included, so a phone at rest has dv = g dt
    along its up axis).  In the engine they drive the motion model instead of the
    constant-acceleration prior: v1 = v0 + R0 dv + g_w dt, x1 = x0 + v0 dt + R0 dp + g_w dt^2/2.
    var_dv, var_dp, cov_dpdv: per-axis (isotropic) noise of dv, dp and their covariance."""

    t0_s: NDArray[np.float64]
    t1_s: NDArray[np.float64]
    dv_m_s: NDArray[np.float64]
    dp_m: NDArray[np.float64]
    var_dv: NDArray[np.float64]
    var_dp: NDArray[np.float64]
    cov_dpdv: NDArray[np.float64]
    t_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        self.t0_s = as_samples(self.t0_s, (), "t0_s")
        self.t1_s = as_samples(self.t1_s, (), "t1_s")
        self.dv_m_s = as_samples(self.dv_m_s, (3,), "dv_m_s")
        self.dp_m = as_samples(self.dp_m, (3,), "dp_m")
        if np.any(self.t1_s <= self.t0_s):
            raise ValueError("preintegration intervals must have t1 > t0")
        self.t_s = np.unique(np.concatenate([self.t0_s, self.t1_s]))

    def first_up(self) -> tuple[float, NDArray[np.float64]] | None:
        if self.t0_s.size == 0:
            return None
        i = int(np.argmin(self.t0_s))
        return float(self.t0_s[i]), self.dv_m_s[i]

    def drive(self, ref: Reference, angles: AngleBeliefs, chains: Chains,
              unknown_heading_accel_psd: float) -> None:
        """The IMU-driven motion model on the intervals this stream covers, instead of the
        constant-acceleration prior.  With R = Exp(delta) R_ref at the interval start,
        m_v = R_ref dv, m_p = R_ref dp (world) and delta x m = the tilt and heading terms (as
        for the accelerometer's constant nodes):

            v_e' = v_e + m_v,e + m_v,u d_n - m_v,n d_u          (east block: (x, v, a, d_n))
            v_n' = v_n + m_v,n - m_v,u d_e + m_v,e d_u          (north block: (x, v, a, d_e))
            v_u' = v_u + m_v,u - g dt + m_v,n d_e - m_v,e d_n   (up block)

        and likewise x' = x + v dt + m_p (+ the same terms with m_p); a' = the interval's mean
        acceleration (v' - v) / dt.  The heading (and, in the up block, the up angles) enter by
        their current beliefs: mean into b, WHITE_SHARE of the variance times the coefficient
        squared into Q.
        """
        if self.t0_s.size == 0:
            return
        hor, ver = chains.hor, chains.ver
        du_mu, du_var = angles.heading_mu, angles.heading_var
        dn_mu, dn_var = angles.tilt_n_mu, angles.tilt_n_var
        de_mu, de_var = angles.tilt_e_mu, angles.tilt_e_var
        N = ref.t_s.size
        n0 = nearest_node(ref.t_s, self.t0_s)
        ok = (n0 < N - 1) & (np.abs(ref.t_s[np.minimum(n0 + 1, N - 1)] - self.t1_s) < 1e-6)
        n0 = n0[ok]
        if n0.size == 0:
            return
        dt = (self.t1_s - self.t0_s)[ok]
        mv = np.einsum("nij,nj->ni", ref.world_from_device[n0], self.dv_m_s[ok])
        mp = np.einsum("nij,nj->ni", ref.world_from_device[n0], self.dp_m[ok])
        vdv, vdp, cpv = self.var_dv[ok], self.var_dp[ok], self.cov_dpdv[ok]
        base = np.zeros((n0.size, 3, 3))
        base[:, 0, 0], base[:, 0, 1], base[:, 1, 0] = vdp, cpv, cpv
        base[:, 1, 1] = vdv
        base[:, 0, 2] = base[:, 2, 0] = cpv / dt
        base[:, 1, 2] = base[:, 2, 1] = vdv / dt
        base[:, 2, 2] = vdv / dt**2

        def coeff(cp: NDArray[np.float64], cv: NDArray[np.float64],
                  dt: NDArray[np.float64] = dt) -> NDArray[np.float64]:
            return np.column_stack([cp, cv, cv / dt])

        hu_mu, hu_var = du_mu[n0], du_var[n0]
        # an unknown (uniform) heading: the horizontal increments are rotated by a uniform
        # angle, mean zero and covariance (u_i . u_j) / 2 between the x, v, a rows (u the
        # horizontal increment vectors); a known heading enters linearised
        unk = hu_var >= UNIFORM_ANGLE_VAR
        uh = np.stack([mp[:, :2], mv[:, :2], mv[:, :2] / dt[:, None]], axis=1)
        Q_unk = np.einsum("nik,njk->nij", uh, uh) / 2
        h_white = np.where(unk, 0.0, hu_var * WHITE_SHARE)
        for bi, (i_own, i_other, sgn_tilt, sgn_h) in enumerate(((0, 1, 1.0, -1.0),
                                                                 (1, 0, -1.0, 1.0))):
            F = np.zeros((n0.size, 4, 4))
            F[:, 0, 0] = F[:, 1, 1] = F[:, 3, 3] = 1.0
            F[:, 0, 1] = dt
            F[:, 0, 3] = sgn_tilt * mp[:, 2]
            F[:, 1, 3] = sgn_tilt * mv[:, 2]
            F[:, 2, 3] = sgn_tilt * mv[:, 2] / dt
            # with the heading unknown a moving phone's tilt cannot be told from its
            # horizontal acceleration: the up angles are not updated from these intervals
            # (they keep the gyro's propagation of the start) until the heading is known
            F[unk, :3, 3] = 0.0
            c = coeff(mp[:, i_other], mv[:, i_other]) * sgn_h
            bb = coeff(mp[:, i_own], mv[:, i_own]) + c * hu_mu[:, None]
            bb[unk] = 0.0
            Q = base + np.einsum("ni,nj->nij", c, c) * h_white[:, None, None]
            Q[unk] += Q_unk[unk]
            hor.F[bi, n0] = F
            hor.b[bi, n0, :3] = bb
            hor.Q[bi, n0, :3, :3] = Q
            hor.Q[bi, n0, :3, 3] = 0.0
            hor.Q[bi, n0, 3, :3] = 0.0
        F = np.zeros((n0.size, 3, 3))
        F[:, 0, 0] = F[:, 1, 1] = 1.0
        F[:, 0, 1] = dt
        ce = coeff(mp[:, 1], mv[:, 1])  # times d_e
        cn = -coeff(mp[:, 0], mv[:, 0])  # times d_n
        grav = coeff(-G * dt**2 / 2, -G * dt)
        bb = coeff(mp[:, 2], mv[:, 2]) + grav + ce * de_mu[n0, None] + cn * dn_mu[n0, None]
        Q = base + WHITE_SHARE * (np.einsum("ni,nj->nij", ce, ce) * de_var[n0, None, None]
                                  + np.einsum("ni,nj->nij", cn, cn) * dn_var[n0, None, None])
        # while the heading is unknown the up angles are too (a moving phone's tilt and its
        # horizontal acceleration separate only once the heading is known): their leak
        # into the vertical is a slowly varying bias, covered by a white acceleration noise
        # so the GNSS can hold the height
        qa = unknown_heading_accel_psd
        wa = np.zeros((n0.size, 3, 3))
        wa[:, 0, 0], wa[:, 0, 1], wa[:, 1, 0] = dt**3 / 3, dt**2 / 2, dt**2 / 2
        wa[:, 1, 1] = dt
        wa[:, 2, 2] = 1.0 / dt
        wa[:, 0, 2] = wa[:, 2, 0] = dt / 2
        wa[:, 1, 2] = wa[:, 2, 1] = 1.0
        Q[unk] += qa * wa[unk]
        ver.F[0, n0] = F
        ver.b[0, n0] = bb
        ver.Q[0, n0] = Q

    def misfit(self, t_s: NDArray[np.float64], solution: Solution) -> Sequence[float]:
        """The (x, v) transition residuals r = s' - F s - b of the intervals it drives,
        weighted by Q^-1 (east, north, up)."""
        if self.t0_s.size == 0:
            return ()
        n0 = nearest_node(t_s, self.t0_s)
        n0 = n0[n0 < t_s.size - 1]
        hor, ver = solution.chains.hor, solution.chains.ver
        out = []
        for c, bi in ((hor, 0), (hor, 1), (ver, 0)):
            m0, m1 = c.bel_m[bi, n0], c.bel_m[bi, n0 + 1]
            pred = np.einsum("nij,nj->ni", c.F[bi, n0], m0) + c.b[bi, n0]
            r = (m1 - pred)[:, :2]
            Q = c.Q[bi, n0][:, :2, :2]
            det = Q[:, 0, 0] * Q[:, 1, 1] - Q[:, 0, 1] ** 2
            ok = det > 0
            qi00, qi11, qi01 = Q[:, 1, 1] / det, Q[:, 0, 0] / det, -Q[:, 0, 1] / det
            q = qi00 * r[:, 0] ** 2 + qi11 * r[:, 1] ** 2 + 2 * qi01 * r[:, 0] * r[:, 1]
            out.append(float(q[ok].sum()))
        return out
