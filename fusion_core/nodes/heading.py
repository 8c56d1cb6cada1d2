"""Heading constant nodes (compass, phone orientation stream, SfM cameras)."""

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
    as_samples,
    nearest_node,
)
from fusion_core.rotation import wrap_angle


@dataclass
class Headings(ConstantNode):
    """Heading measurements rho (radians, the angle of world_from_device = Rz(rho) * tilt),
    e.g. from a compass; sigma_rad one-sigma; outlier_prob as for positions."""

    t_s: NDArray[np.float64]
    heading_rad: NDArray[np.float64]
    sigma_rad: float | NDArray[np.float64] = np.deg2rad(10.0)
    outlier_prob: float = 0.05

    def __post_init__(self) -> None:
        self.t_s = as_samples(self.t_s, (), "t_s")
        self.heading_rad = as_samples(self.heading_rad, (), "heading_rad")
        self.sigma_rad = np.broadcast_to(np.asarray(self.sigma_rad, float),
                                         self.heading_rad.shape).copy()

    def observe(self, ref: Reference, angles: AngleBeliefs) -> Sequence[Rows]:
        """The heading perturbation d_u = wrap(rho - heading(R_ref)), uniform part on the
        circle.  (Left out of the objective: a heading held by it can be profiled.)"""
        nodes = nearest_node(ref.t_s, self.t_s)
        n = nodes.size
        z = wrap_angle(self.heading_rad - ref.heading_rad[nodes])
        return [Rows(Block.HEADING, Observations(nodes, np.ones((n, 1)), z,
                                                 np.asarray(self.sigma_rad) ** 2,
                                                 np.full(n, self.outlier_prob),
                                                 np.full(n, 2 * np.pi)))]
