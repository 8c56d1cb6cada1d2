"""The rigid-body graph of Hollick et al. (2016), Figs. 1-2, generated from time-stamped
measurements.

Each rigid-body node (time t_n) holds position x, velocity v, acceleration a (per ENU axis, one
joint (x, v, a) block each), orientation and angular rate.  Orientation is held as a world-frame
perturbation delta of a reference rotation: world_from_device = Exp(delta) R_ref.  Its east and
north components are the "up" part (what gravity sees), its up component is the heading (circular,
allowed to stay uniform).  The angular rate R' is tied to the gyro's constant node and enters the
orientation compatibility delta[n+1] = delta[n] + dt (R' - R'_ref) (eqs. 10-11 on SO(3), errata 3);
being white it is marginalised into that function exactly, so the orientation chain carries the
angle alone.

Constant nodes (one per measurement, transformed once and cached):

* :class:`PositionFixes` -> x (GNSS or a photo geotag), with an outlier fraction: the uniform part;
* :class:`SpecificForce` -> a and the up vector (accelerometer: f = R^T (a - g_w), errata 2);
* :class:`AngularRate` -> R' (gyroscope);
* :class:`Headings` -> heading (compass).

Sensors may start and stop at any time; :meth:`RigidBodyGraph.add` merges new measurements into
the graph later (new nodes where needed) and reports which nodes changed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion_core.rotation import G

#: paper limits (Section 3.4)
MAX_SPEED_M_S = 300.0
MAX_ACCEL_M_S2 = 1000.0 * G


def _arr(x: ArrayLike, shape_tail: tuple[int, ...], name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0 and not shape_tail:
        a = a[None]
    if a.shape[1:] != shape_tail:
        raise ValueError(f"{name}: expected shape (n, {', '.join(map(str, shape_tail))}), "
                         f"got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: values must be finite")
    return a


@dataclass
class PositionFixes:
    """Position measurements in the local world frame (ENU metres).

    t_s: (n,) times; enu_m: (n, 3); sigma_m: (n, 3) or (3,) one-sigma per axis;
    outlier_prob: prior probability that a fix is wrong (its uniform part; 0 = Gaussian)."""

    t_s: NDArray[np.float64]
    enu_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    outlier_prob: float = 0.05

    def __post_init__(self) -> None:
        self.t_s = _arr(self.t_s, (), "t_s")
        self.enu_m = _arr(self.enu_m, (3,), "enu_m")
        self.sigma_m = np.broadcast_to(np.asarray(self.sigma_m, float), self.enu_m.shape).copy()
        if np.any(~(self.sigma_m > 0)):
            raise ValueError("position sigma must be > 0")
        if not 0.0 <= self.outlier_prob < 1.0:
            raise ValueError("0 <= outlier_prob < 1")


@dataclass
class SpecificForce:
    """Accelerometer samples (device frame, m/s^2, gravity included: at rest it reads +9.81
    along the device's up axis).  sigma_m_s2: one-sigma noise per axis."""

    t_s: NDArray[np.float64]
    f_m_s2: NDArray[np.float64]
    sigma_m_s2: float | NDArray[np.float64] = 0.03

    def __post_init__(self) -> None:
        self.t_s = _arr(self.t_s, (), "t_s")
        self.f_m_s2 = _arr(self.f_m_s2, (3,), "f_m_s2")
        if np.any(np.linalg.norm(self.f_m_s2, axis=1) > MAX_ACCEL_M_S2):
            raise ValueError("specific force beyond the 1000 g limit")


@dataclass
class AngularRate:
    """Gyroscope samples (device frame, rad/s); sigma_rad_s: one-sigma noise per axis.

    interval_rates: False for samples of a continuous rate (the engine integrates each interval
    with the rate interpolated at its midpoint); True when w[k] is the constant rate over
    [t_k, t_k+1) (summarised streams, :func:`fusion_core.summarise.summarise_gyro`)."""

    t_s: NDArray[np.float64]
    w_rad_s: NDArray[np.float64]
    sigma_rad_s: float = np.deg2rad(0.055)
    interval_rates: bool = False

    def __post_init__(self) -> None:
        self.t_s = _arr(self.t_s, (), "t_s")
        self.w_rad_s = _arr(self.w_rad_s, (3,), "w_rad_s")


@dataclass
class Headings:
    """Heading measurements rho (radians, the angle of world_from_device = Rz(rho) * tilt),
    e.g. from a compass; sigma_rad one-sigma; outlier_prob as for positions."""

    t_s: NDArray[np.float64]
    heading_rad: NDArray[np.float64]
    sigma_rad: float | NDArray[np.float64] = np.deg2rad(10.0)
    outlier_prob: float = 0.05

    def __post_init__(self) -> None:
        self.t_s = _arr(self.t_s, (), "t_s")
        self.heading_rad = _arr(self.heading_rad, (), "heading_rad")
        self.sigma_rad = np.broadcast_to(np.asarray(self.sigma_rad, float),
                                         self.heading_rad.shape).copy()


@dataclass
class VelocityFixes:
    """Velocity measurements in the world frame (ENU m/s), e.g. zero-velocity updates where the
    IMU shows the phone at rest; sigma_m_s one-sigma per axis, (n, 3) or (3,)."""

    t_s: NDArray[np.float64]
    enu_m_s: NDArray[np.float64]
    sigma_m_s: NDArray[np.float64]

    def __post_init__(self) -> None:
        self.t_s = _arr(self.t_s, (), "t_s")
        self.enu_m_s = _arr(self.enu_m_s, (3,), "enu_m_s")
        self.sigma_m_s = np.broadcast_to(np.asarray(self.sigma_m_s, float),
                                         self.enu_m_s.shape).copy()
        if np.any(~(self.sigma_m_s > 0)):
            raise ValueError("velocity sigma must be > 0")


@dataclass
class PreintegratedImu:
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
        self.t0_s = _arr(self.t0_s, (), "t0_s")
        self.t1_s = _arr(self.t1_s, (), "t1_s")
        self.dv_m_s = _arr(self.dv_m_s, (3,), "dv_m_s")
        self.dp_m = _arr(self.dp_m, (3,), "dp_m")
        if np.any(self.t1_s <= self.t0_s):
            raise ValueError("preintegration intervals must have t1 > t0")
        self.t_s = np.unique(np.concatenate([self.t0_s, self.t1_s]))


Stream = (PositionFixes | SpecificForce | AngularRate | Headings | PreintegratedImu
          | VelocityFixes)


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


T = TypeVar("T", PositionFixes, SpecificForce, AngularRate, Headings, PreintegratedImu,
              VelocityFixes)


@dataclass
class NodeIndex(Generic[T]):
    """Which rigid body each measurement of a stream attaches to."""

    stream: T
    node: NDArray[np.int64]


@dataclass
class RigidBodyGraph:
    """Topology: rigid-body times and the constant nodes attached to them (beliefs live in
    :class:`fusion_core.schedule.Beliefs`)."""

    options: GraphOptions = field(default_factory=GraphOptions)
    t_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    streams: list[Stream] = field(default_factory=list)

    def _attach(self, t: NDArray[np.float64]) -> NDArray[np.int64]:
        idx = np.searchsorted(self.t_s, t)
        idx = np.clip(idx, 0, len(self.t_s) - 1)
        left = np.clip(idx - 1, 0, len(self.t_s) - 1)
        pick = np.where(np.abs(self.t_s[left] - t) < np.abs(self.t_s[idx] - t), left, idx)
        return pick.astype(np.int64)

    def add(self, *streams: Stream) -> tuple[NDArray[np.int64], int, int]:
        """Add measurements; one rigid body per distinct measurement time (the paper's graph).

        Returns (old_to_new node index map, first changed node, last changed node)."""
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
        old_to_new = self._attach(old_t) if old_t.size else np.zeros(0, np.int64)
        changed = [self._attach(s.t_s) for s in streams]
        inserted = np.setdiff1d(np.arange(new_t.size), old_to_new)
        allc = np.concatenate(changed + [inserted])
        return old_to_new, int(allc.min()), int(allc.max())

    @property
    def n_nodes(self) -> int:
        return int(self.t_s.size)

    def of_type(self, kind: type[T]) -> list[NodeIndex[T]]:
        return [NodeIndex(s, self._attach(s.t_s)) for s in self.streams if isinstance(s, kind)]

    def sensors(self) -> dict[str, int]:
        """Measurement counts by constant-node type."""
        out: dict[str, int] = {}
        for s in self.streams:
            out[type(s).__name__] = out.get(type(s).__name__, 0) + int(s.t_s.size)
        return out
