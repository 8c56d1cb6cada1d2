"""Constant-node types: one module each, registered in :data:`NODE_TYPES`.

Each type is a dataclass deriving from :class:`fusion_core.nodes.base.ConstantNode` that packs
its own measurements for the engine: :meth:`~fusion_core.nodes.base.ConstantNode.observe` turns
them into observation rows z = h . s + noise of the blocks (``Block.EAST``, ``NORTH``, ``UP``,
``HEADING``), expanded about the engine's :class:`~fusion_core.nodes.base.Reference` and
:class:`~fusion_core.nodes.base.AngleBeliefs`; the other hooks (``drive``, ``gyro_rates``,
``first_up``, ``positions_m``, ``misfit``) are there for the types that change the motion model,
carry the orientation, start the reference, set the position box or enter the objective.  The
engine (:class:`fusion_core.schedule.Engine`) only calls these hooks.

Recipe: adding a constant-node type (for example a barometer's height)

1. one new module ``fusion_core/nodes/<name>.py``: a ``@dataclass`` subclass of
   ``ConstantNode`` with ``t_s`` (s) and its measurements (units in the names), validated in
   ``__post_init__`` (``ValueError`` saying what is wrong), overriding the hooks it takes part
   in; a measurement of x, v or a along an axis is ``observe`` returning
   ``[Rows(Block.UP, Observations(nearest_node(ref.t_s, self.t_s), h, z, r, eps, L))]`` with
   ``h`` of length ``Block.UP.dim``;
2. one registration line: add the class to :data:`NODE_TYPES` below (and import it here);
3. tests in ``tests/fusion_core/test_nodes.py``: its validation, its rows (an oracle where it has
   one: a dense least-squares solve of a short chain), and a solve that uses it.

The engine, the graph and the schedules need no change.  Export it from ``fusion_core`` if the
pipeline is to use it.
"""

from __future__ import annotations

from fusion_core.nodes.angular_rate import AngularRate
from fusion_core.nodes.base import ConstantNode
from fusion_core.nodes.heading import Headings
from fusion_core.nodes.position import PositionFixes
from fusion_core.nodes.preintegrated import PreintegratedImu
from fusion_core.nodes.specific_force import SpecificForce
from fusion_core.nodes.velocity import VelocityFixes

#: the registered constant-node types; a rigid body's measurements are applied in this order
#: (and the first type here whose streams give an up vector starts the orientation reference)
NODE_TYPES: tuple[type[ConstantNode], ...] = (
    PositionFixes,
    VelocityFixes,
    SpecificForce,
    AngularRate,
    Headings,
    PreintegratedImu,
)


def rank(kind: type[ConstantNode]) -> int:
    """Position of a type in :data:`NODE_TYPES`; TypeError for an unregistered one."""
    try:
        return NODE_TYPES.index(kind)
    except ValueError:
        raise TypeError(f"{kind.__name__} is not a registered constant-node type: add it to "
                        "fusion_core.nodes.NODE_TYPES") from None


__all__ = [
    "NODE_TYPES",
    "AngularRate",
    "ConstantNode",
    "Headings",
    "PositionFixes",
    "PreintegratedImu",
    "SpecificForce",
    "VelocityFixes",
    "rank",
]
