"""The rigid-body graph of Hollick et al. (2016), Figs. 1-2, generated from time-stamped
measurements: topology only (GTSAM's factor graph apart from its ``Values``: the beliefs live in
:class:`fusion_core.schedule.Engine`).

Each rigid-body node (time t_n) holds position x, velocity v, acceleration a (per ENU axis, one
joint (x, v, a) block each), orientation and angular rate.  Orientation is held as a world-frame
perturbation delta of a reference rotation: world_from_device = Exp(delta) R_ref.  Its east and
north components are the "up" part (what gravity sees), its up component is the heading (circular,
allowed to stay uniform).  The angular rate R' is tied to the gyro's constant node and enters the
orientation compatibility delta[n+1] = delta[n] + dt (R' - R'_ref) (eqs. 10-11 on SO(3), errata 3);
being white it is marginalised into that function exactly, so the orientation chain carries the
angle alone.

Constant nodes are the streams of :mod:`fusion_core.nodes` (one module a type, each packing its
own observations): :class:`PositionFixes` (GNSS or a photo geotag, with an outlier fraction),
:class:`SpecificForce` (accelerometer: f = R^T (a - g_w), errata 2), :class:`AngularRate`
(gyroscope), :class:`Headings` (compass), :class:`VelocityFixes` and :class:`PreintegratedImu`.

Sensors may start and stop at any time; :meth:`RigidBodyGraph.add` merges new measurements into
the graph later (new nodes where needed) and reports which nodes changed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from fusion_core import nodes
from fusion_core.nodes import (
    AngularRate,
    ConstantNode,
    Headings,
    PositionFixes,
    PreintegratedImu,
    SpecificForce,
    VelocityFixes,
)
from fusion_core.nodes.base import MAX_ACCEL_M_S2, MAX_SPEED_M_S, nearest_node

T = TypeVar("T", bound=ConstantNode)


@dataclass
class GraphOptions:
    """How the graph is generated and what the compatibility functions assume."""

    #: jerk process noise of the constant-acceleration model, (m/s^3)^2 per second
    jerk_psd: float = 1.0
    #: angle random walk floor added to the gyro's own, rad^2 per second
    gyro_walk_floor: float = 1e-10
    #: extra angular uncertainty per second where there is no gyro, rad^2/s
    no_gyro_walk: float = 1.0
    #: nodes closer in time than this are merged into one rigid body, s
    merge_dt_s: float = 1e-6
    #: kernels per message
    K: int = 5
    #: half-width of the position box around the data, m
    position_margin_m: float = 1e4


@dataclass
class NodeIndex(Generic[T]):
    """Which rigid body each measurement of a stream attaches to."""

    stream: T
    node: NDArray[np.int64]


@dataclass
class RigidBodyGraph:
    """Topology: rigid-body times and the constant nodes attached to them (the beliefs live in
    :class:`fusion_core.schedule.Engine`)."""

    options: GraphOptions = field(default_factory=GraphOptions)
    t_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    streams: list[ConstantNode] = field(default_factory=list)

    def attach(self, t_s: NDArray[np.float64]) -> NDArray[np.int64]:
        """The rigid body nearest each time (s)."""
        return nearest_node(self.t_s, t_s)

    def add(self, *streams: ConstantNode) -> tuple[NDArray[np.int64], int, int]:
        """Add measurements; one rigid body per distinct measurement time (the paper's graph).

        Returns (old_to_new node index map, first changed node, last changed node).  Streams of
        a type not in :data:`fusion_core.nodes.NODE_TYPES` are a TypeError."""
        for s in streams:
            nodes.rank(type(s))
        old_t = self.t_s
        new_t = np.concatenate([old_t] + [s.t_s for s in streams])
        if new_t.size == 0:
            raise ValueError("no measurements")
        new_t = np.unique(new_t)
        if self.options.merge_dt_s > 0 and new_t.size > 1:
            keep = np.concatenate([[True], np.diff(new_t) > self.options.merge_dt_s])
            new_t = new_t[keep]
        self.t_s = new_t
        self.streams.extend(streams)
        old_to_new = self.attach(old_t) if old_t.size else np.zeros(0, np.int64)
        changed = [self.attach(s.t_s) for s in streams]
        inserted = np.setdiff1d(np.arange(new_t.size), old_to_new)
        allc = np.concatenate(changed + [inserted])
        return old_to_new, int(allc.min()), int(allc.max())

    @property
    def n_nodes(self) -> int:
        return int(self.t_s.size)

    def of_type(self, kind: type[T]) -> list[NodeIndex[T]]:
        return [NodeIndex(s, self.attach(s.t_s)) for s in self.streams if isinstance(s, kind)]

    def constant_nodes(self) -> list[ConstantNode]:
        """The streams in :data:`fusion_core.nodes.NODE_TYPES` order (stable): the order the
        engine applies a rigid body's measurements in."""
        return sorted(self.streams, key=lambda s: nodes.rank(type(s)))

    def sensors(self) -> dict[str, int]:
        """Measurement counts by constant-node type."""
        out: dict[str, int] = {}
        for s in self.streams:
            out[type(s).__name__] = out.get(type(s).__name__, 0) + int(s.t_s.size)
        return out


__all__ = [
    "MAX_ACCEL_M_S2",
    "MAX_SPEED_M_S",
    "AngularRate",
    "ConstantNode",
    "GraphOptions",
    "Headings",
    "NodeIndex",
    "PositionFixes",
    "PreintegratedImu",
    "RigidBodyGraph",
    "SpecificForce",
    "VelocityFixes",
]
