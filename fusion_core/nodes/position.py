"""GNSS fixes or photo geotags: position constant nodes with an outlier fraction."""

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
    Solution,
    X,
    as_samples,
    nearest_node,
)


@dataclass
class PositionFixes(ConstantNode):
    """Position measurements in the local world frame (ENU metres).

    t_s: (n,) times; enu_m: (n, 3); sigma_m: (n, 3) or (3,) one-sigma per axis;
    outlier_prob: prior probability that a fix is wrong (its uniform part; 0 = Gaussian)."""

    t_s: NDArray[np.float64]
    enu_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    outlier_prob: float = 0.05

    def __post_init__(self) -> None:
        self.t_s = as_samples(self.t_s, (), "t_s")
        self.enu_m = as_samples(self.enu_m, (3,), "enu_m")
        self.sigma_m = np.broadcast_to(np.asarray(self.sigma_m, float), self.enu_m.shape).copy()
        if np.any(~(self.sigma_m > 0)):
            raise ValueError("position sigma must be > 0")
        if not 0.0 <= self.outlier_prob < 1.0:
            raise ValueError("0 <= outlier_prob < 1")

    def observe(self, ref: Reference, angles: AngleBeliefs) -> Sequence[Rows]:
        """z = x_axis: (1 - eps) N(x, sigma^2) + eps / L, L the position box's width."""
        nodes = nearest_node(ref.t_s, self.t_s)
        n = nodes.size
        out = []
        for block in (Block.EAST, Block.NORTH, Block.UP):
            L = float(ref.box_hi[block, X] - ref.box_lo[block, X])
            h = np.zeros((n, block.dim))
            h[:, X] = 1.0
            out.append(Rows(block, Observations(nodes, h, self.enu_m[:, block],
                                                self.sigma_m[:, block] ** 2,
                                                np.full(n, self.outlier_prob), np.full(n, L))))
        return out

    def positions_m(self) -> NDArray[np.float64]:
        return self.enu_m

    def misfit(self, t_s: NDArray[np.float64], solution: Solution) -> Sequence[float]:
        """Squared normalised residuals, each capped at ``fix_cap_sigma`` squared."""
        node = nearest_node(t_s, self.t_s)
        r2 = ((self.enu_m - solution.position_m[node]) / self.sigma_m) ** 2
        return [float(np.minimum(r2, solution.fix_cap_sigma**2).sum())]
