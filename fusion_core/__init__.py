"""fusion_core: non-parametric belief propagation of bounded Gaussian mixtures (Hollick et al.
2016, after Sudderth et al. 2003).  Pure numerics: no file I/O, nothing about photos or phones."""

from fusion_core.blocks import BlockChains, Observations
from fusion_core.graph import (
    AngularRate,
    GraphOptions,
    Headings,
    PositionFixes,
    RigidBodyGraph,
    SpecificForce,
)
from fusion_core.mixture import BoundedGMM, convolve, integrated_squared_error, product
from fusion_core.reduce import reduce_runnalls, resample_paper
from fusion_core.schedule import Engine, SolveOptions, SolveReport

__all__ = [
    "AngularRate",
    "BlockChains",
    "BoundedGMM",
    "Engine",
    "GraphOptions",
    "Headings",
    "Observations",
    "PositionFixes",
    "RigidBodyGraph",
    "SolveOptions",
    "SolveReport",
    "SpecificForce",
    "convolve",
    "integrated_squared_error",
    "product",
    "reduce_runnalls",
    "resample_paper",
]
