"""What every constant-node type shares: the base class, the hooks the engine calls, and the
small named tuples that carry the engine's run-time values to them.

The engine (:class:`fusion_core.schedule.Engine`) holds, per rigid body, the block chains below
(state layout of a block: ``X, V, A`` the position, velocity and acceleration along one ENU axis,
``TILT`` an up angle):

* :attr:`Block.EAST`:  (x_e, v_e, a_e, tilt_n)
* :attr:`Block.NORTH`: (x_n, v_n, a_n, tilt_e)
* :attr:`Block.UP`:    (x_u, v_u, a_u)
* :attr:`Block.HEADING`: the heading perturbation (circular).

A constant-node type is one dataclass deriving from :class:`ConstantNode`.  It overrides only
the hooks it takes part in; the defaults do nothing:

* :meth:`ConstantNode.observe` - scalar measurement rows z = h . s + noise on one block;
* :meth:`ConstantNode.drive` - rewrite the motion model of the intervals it covers;
* :meth:`ConstantNode.gyro_rates` - the angular rate that drives the orientation chain;
* :meth:`ConstantNode.first_up` - the device's up vector at its first sample (the reference's
  start);
* :meth:`ConstantNode.positions_m` - positions that set the position box;
* :meth:`ConstantNode.misfit` - its chi-square terms of :meth:`Engine.objective`.

The recipe for a new type is in :mod:`fusion_core.nodes`.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion_core.blocks import BlockChains, Observations
from fusion_core.rotation import G

#: paper limits (Section 3.4)
MAX_SPEED_M_S = 300.0
MAX_ACCEL_M_S2 = 1000.0 * G

#: share of an angle's belief variance counted as white noise in the IMU-driven motion model:
#: the angles' errors are nearly constant over many intervals (the gyro carries them), so adding
#: their full variance to every interval's process noise would count it thousands of times
WHITE_SHARE = 1e-3
#: variance given to an angle with no information (uniform on the circle)
UNIFORM_ANGLE_VAR = np.pi**2 / 3.0

#: state index within a block: position, velocity, acceleration, up angle
X, V, A, TILT = 0, 1, 2, 3


class Block(enum.IntEnum):
    """The engine's blocks (one per chain of :class:`Chains`)."""

    EAST = 0
    NORTH = 1
    UP = 2
    HEADING = 3

    @property
    def dim(self) -> int:
        """State dimension d of the block."""
        return (4, 4, 3, 1)[self]


class Rows(NamedTuple):
    """Observation rows of one constant-node stream on one block."""

    block: Block
    obs: Observations


class Chains(NamedTuple):
    """The engine's block chains: ``hor`` east and north, ``ver`` up, ``hdg`` heading."""

    hor: BlockChains
    ver: BlockChains
    hdg: BlockChains

    def of(self, block: Block) -> tuple[BlockChains, int]:
        """The chain holding ``block`` and the block's index in it."""
        return ((self.hor, 0), (self.hor, 1), (self.ver, 0), (self.hdg, 0))[block]


class Reference(NamedTuple):
    """Where the engine expands the constant nodes (per rigid body n of N)."""

    #: (N,) rigid-body times, s
    t_s: NDArray[np.float64]
    #: (N, 3, 3) reference orientation R_ref (world_from_device = Exp(delta) R_ref)
    world_from_device: NDArray[np.float64]
    #: (N,) heading of R_ref, rad
    heading_rad: NDArray[np.float64]
    #: (3, 3) bounds per ENU axis (rows) of (x, v, a) (columns): m, m/s, m/s^2
    box_lo: NDArray[np.float64]
    box_hi: NDArray[np.float64]


class AngleBeliefs(NamedTuple):
    """The current beliefs of the orientation perturbation delta (world axes), per rigid body:
    means in rad, variances in rad^2 (a uniform heading: mean 0, variance pi^2/3)."""

    heading_mu: NDArray[np.float64]
    heading_var: NDArray[np.float64]
    tilt_n_mu: NDArray[np.float64]
    tilt_n_var: NDArray[np.float64]
    tilt_e_mu: NDArray[np.float64]
    tilt_e_var: NDArray[np.float64]


class GyroRates(NamedTuple):
    """A gyro stream's rate over the intervals it covers (``inside``: (N,) bool) and the angle
    random walk density there (rad^2/s)."""

    inside: NDArray[np.bool_]
    w_rad_s: NDArray[np.float64]
    walk_rad2_s: float


class Solution(NamedTuple):
    """The engine's current solution, as :meth:`ConstantNode.misfit` reads it."""

    #: (N, 3) posterior mean ENU position, m
    position_m: NDArray[np.float64]
    chains: Chains
    #: a position residual counts at most this many sigma (an outlier counts as one)
    fix_cap_sigma: float


def as_samples(x: ArrayLike, shape_tail: tuple[int, ...], name: str) -> NDArray[np.float64]:
    """``x`` as a float array of shape (n, *shape_tail) with finite values, else ValueError."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0 and not shape_tail:
        a = a[None]
    if a.shape[1:] != shape_tail:
        raise ValueError(f"{name}: expected shape (n, {', '.join(map(str, shape_tail))}), "
                         f"got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: values must be finite")
    return a


def nearest_node(t_nodes: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.int64]:
    """Index of the rigid body nearest each time (t_nodes sorted, s)."""
    idx = np.searchsorted(t_nodes, t)
    idx = np.clip(idx, 0, len(t_nodes) - 1)
    left = np.clip(idx - 1, 0, len(t_nodes) - 1)
    pick = np.where(np.abs(t_nodes[left] - t) < np.abs(t_nodes[idx] - t), left, idx)
    return pick.astype(np.int64)


def per_sample_var(sigma: float | NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """(n, 3) variances from a sigma given as a scalar, per axis (3,), per sample (n,) or
    per sample and axis (n, 3)."""
    s = np.asarray(sigma, dtype=np.float64)
    if s.ndim == 1 and s.shape[0] == n and n != 3:
        s = s[:, None]
    elif s.ndim == 1 and s.shape[0] == 3 and n == 3:
        s = s[None, :]
    return np.broadcast_to(s**2, (n, 3))


class ConstantNode:
    """One stream of measurements of one kind (times ``t_s`` in s, one rigid body per distinct
    time).  Subclasses are dataclasses; they override the hooks they take part in."""

    t_s: NDArray[np.float64]

    def observe(self, ref: Reference, angles: AngleBeliefs) -> Sequence[Rows]:
        """Measurement rows for the blocks, expanded about ``ref`` and the angles' beliefs."""
        return ()

    def drive(self, ref: Reference, angles: AngleBeliefs, chains: Chains,
              unknown_heading_accel_psd: float) -> None:
        """Rewrite the transitions (F, b, Q) of the intervals this stream drives, in place.
        ``unknown_heading_accel_psd``: white acceleration noise, (m/s^2)^2/Hz, of a vertical
        model whose heading is unknown."""

    def gyro_rates(self, t_s: NDArray[np.float64], walk_floor_rad2_s: float) -> GyroRates | None:
        """The angular rate of the interval after each rigid body (times ``t_s``), or None."""
        return None

    def first_up(self) -> tuple[float, NDArray[np.float64]] | None:
        """(time, device-frame up vector) of the stream's first sample, or None."""
        return None

    def positions_m(self) -> NDArray[np.float64] | None:
        """(n, 3) ENU positions the position box must hold, m, or None."""
        return None

    def misfit(self, t_s: NDArray[np.float64], solution: Solution) -> Sequence[float]:
        """This stream's chi-square terms of the MAP objective (summed by the engine in order)."""
        return ()
