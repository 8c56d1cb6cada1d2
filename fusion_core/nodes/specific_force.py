"""Accelerometer constant nodes: the specific force ties the acceleration and the up vector."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion_core.blocks import Observations
from fusion_core.nodes.base import (
    MAX_ACCEL_M_S2,
    TILT,
    A,
    AngleBeliefs,
    Block,
    ConstantNode,
    Reference,
    Rows,
    as_samples,
    nearest_node,
    per_sample_var,
)
from fusion_core.rotation import G


@dataclass
class SpecificForce(ConstantNode):
    """Accelerometer samples (device frame, m/s^2, gravity included: at rest it reads +9.81
    along the device's up axis).  sigma_m_s2: one-sigma noise per axis."""

    t_s: NDArray[np.float64]
    f_m_s2: NDArray[np.float64]
    sigma_m_s2: float | NDArray[np.float64] = 0.03

    def __post_init__(self) -> None:
        self.t_s = as_samples(self.t_s, (), "t_s")
        self.f_m_s2 = as_samples(self.f_m_s2, (3,), "f_m_s2")
        if np.any(np.linalg.norm(self.f_m_s2, axis=1) > MAX_ACCEL_M_S2):
            raise ValueError("specific force beyond the 1000 g limit")

    def observe(self, ref: Reference, angles: AngleBeliefs) -> Sequence[Rows]:
        """Errata 2: a = R f + g_w, R = Exp(delta) R_ref, m = R_ref f, expanded about R_ref:

            a_e - m_u d_n = m_e - m_n d_u        (east block, exact in (a_e, d_n))
            a_n + m_u d_e = m_n + m_e d_u        (north block, exact in (a_n, d_e))
            a_u = m_u - g + m_n d_e - m_e d_n    (up block)

        The heading d_u and, in the up block, the up angles enter through their current beliefs
        (their mean in z, their variance times the coefficient squared added to r).
        """
        nodes = nearest_node(ref.t_s, self.t_s)
        n = nodes.size
        du_mu, du_var = angles.heading_mu, angles.heading_var
        sig2 = per_sample_var(self.sigma_m_s2, n).T
        m = np.einsum("nij,nj->ni", ref.world_from_device[nodes], self.f_m_s2)
        me, mn, mu = m[:, 0], m[:, 1], m[:, 2]
        # (the point summaries keep the expansion about the reference heading with the
        # heading's variance: at rest, the usual case for them, the horizontal specific
        # force is the tilt's own signal; the preintegrated model treats motion with an
        # unknown heading exactly, see PreintegratedImu.drive)
        h_e = np.zeros((n, 4))
        h_e[:, A], h_e[:, TILT] = 1.0, -mu
        east = Observations(nodes, h_e, me - mn * du_mu[nodes], sig2[0] + mn**2 * du_var[nodes],
                            np.zeros(n), np.ones(n))
        h_n = np.zeros((n, 4))
        h_n[:, A], h_n[:, TILT] = 1.0, mu
        north = Observations(nodes, h_n, mn + me * du_mu[nodes],
                             sig2[1] + me**2 * du_var[nodes], np.zeros(n), np.ones(n))
        h_u = np.zeros((n, 3))
        h_u[:, A] = 1.0
        up = Observations(nodes, h_u,
                          mu - G + mn * angles.tilt_e_mu[nodes] - me * angles.tilt_n_mu[nodes],
                          sig2[2] + mn**2 * angles.tilt_e_var[nodes]
                          + me**2 * angles.tilt_n_var[nodes], np.zeros(n), np.ones(n))
        return [Rows(Block.EAST, east), Rows(Block.NORTH, north), Rows(Block.UP, up)]

    def first_up(self) -> tuple[float, NDArray[np.float64]] | None:
        if self.t_s.size == 0:
            return None
        i = int(np.argmin(self.t_s))
        return float(self.t_s[i]), self.f_m_s2[i]
