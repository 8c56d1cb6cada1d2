"""Velocity constant nodes (world frame), e.g. zero-velocity updates."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion_core.blocks import Observations
from fusion_core.nodes.base import (
    AngleBeliefs,
    Block,
    ConstantNode,
    Reference,
    Rows,
    V,
    as_samples,
    nearest_node,
)


@dataclass
class VelocityFixes(ConstantNode):
    """Velocity measurements in the world frame (ENU m/s), e.g. zero-velocity updates where the
    IMU shows the phone at rest; sigma_m_s one-sigma per axis, (n, 3) or (3,)."""

    t_s: NDArray[np.float64]
    enu_m_s: NDArray[np.float64]
    sigma_m_s: NDArray[np.float64]

    def __post_init__(self) -> None:
        self.t_s = as_samples(self.t_s, (), "t_s")
        self.enu_m_s = as_samples(self.enu_m_s, (3,), "enu_m_s")
        self.sigma_m_s = np.broadcast_to(np.asarray(self.sigma_m_s, float),
                                         self.enu_m_s.shape).copy()
        if np.any(~(self.sigma_m_s > 0)):
            raise ValueError("velocity sigma must be > 0")

    def observe(self, ref: Reference, angles: AngleBeliefs) -> Sequence[Rows]:
        """z = v_axis + N(0, sigma^2) (Gaussian)."""
        nodes = nearest_node(ref.t_s, self.t_s)
        n = nodes.size
        out = []
        for block in (Block.EAST, Block.NORTH, Block.UP):
            h = np.zeros((n, block.dim))
            h[:, V] = 1.0
            out.append(Rows(block, Observations(nodes, h, self.enu_m_s[:, block],
                                                self.sigma_m_s[:, block] ** 2, np.zeros(n),
                                                np.ones(n))))
        return out
