"""fusion_core: non-parametric belief propagation of bounded Gaussian mixtures (Hollick et al.
2016, after Sudderth et al. 2003).  Pure numerics: no file I/O, nothing about photos or phones.

The constant-node types (one module each) are in :mod:`fusion_core.nodes`, which also says how
to add one."""

from fusion_core.blocks import BlockChains, Observations
from fusion_core.graph import GraphOptions, RigidBodyGraph
from fusion_core.mixture import BoundedGMM, convolve, integrated_squared_error, product
from fusion_core.nodes import (
    NODE_TYPES,
    AngularRate,
    ConstantNode,
    Headings,
    PositionFixes,
    PreintegratedImu,
    SpecificForce,
    VelocityFixes,
)
from fusion_core.reduce import reduce_runnalls, resample_paper
from fusion_core.schedule import Engine, SolveOptions, SolveReport

__all__ = [
    "NODE_TYPES",
    "AngularRate",
    "BlockChains",
    "BoundedGMM",
    "ConstantNode",
    "Engine",
    "GraphOptions",
    "Headings",
    "Observations",
    "PositionFixes",
    "PreintegratedImu",
    "RigidBodyGraph",
    "SolveOptions",
    "SolveReport",
    "SpecificForce",
    "VelocityFixes",
    "convolve",
    "integrated_squared_error",
    "product",
    "reduce_runnalls",
    "resample_paper",
]
