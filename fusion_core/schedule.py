"""Schedules: forward-backward sweeps over time, on one or two threads, with a convergence test,
an iteration cap, and incremental updates.

One sweep runs every block chain forward then backward (a flooding schedule would need as many
iterations as the chain is long).  The blocks run in parallel:

* east:  (x_e, v_e, a_e, tilt_n)  - the accelerometer's east equation a_e - m_u tilt_n = ... ties
* north: (x_n, v_n, a_n, tilt_e)    an acceleration to an up angle strongly, so they share a block
                                    and that factor is handled exactly, not by message iteration;
* up:    (x_u, v_u, a_u);
* heading (circular, may stay uniform).

The remaining couplings are weak (they scale with the horizontal specific force) and pass as
messages between sweeps: the up block reads the up angles' beliefs, east and north read the
heading's.  After each sweep the orientation reference is relinearised (world_from_device =
Exp(delta) R_ref, the perturbation means folded into R_ref) and the accelerometer's factors are
re-expanded about it.  Sweeps repeat until no mean moves by more than ``tol`` of its own sigma.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusion_core.blocks import BlockChains, Observations, run_tasks
from fusion_core.graph import RigidBodyGraph
from fusion_core.mixture import BoundedGMM
from fusion_core.nodes.base import (
    MAX_ACCEL_M_S2,
    MAX_SPEED_M_S,
    UNIFORM_ANGLE_VAR,
    AngleBeliefs,
    Block,
    Chains,
    ConstantNode,
    Reference,
    Solution,
)
from fusion_core.rotation import (
    compose_sequence,
    exp_so3,
    heading_of,
    log_so3,
    tilt_from_up,
    wrap_angle,
)


@dataclass
class SolveOptions:
    """Schedule options."""

    #: sweep cap
    max_iterations: int = 20
    #: converged when no mean moves more than this fraction of its own sigma between sweeps
    tol: float = 1e-2
    #: worker threads for the block sweeps
    threads: int = 2
    #: an incremental update stops propagating where beliefs move less than this (in sigma)
    incremental_tol: float = 1e-4
    #: white acceleration noise of the vertical IMU-driven model while the heading is unknown,
    #: (m/s^2)^2 per Hz
    unknown_heading_accel_psd: float = 0.01
    #: first-sweep assumption on the acceleration when aligning the up vector, m/s^2
    initial_accel_sigma_m_s2: float = 1.0


@dataclass
class SolveReport:
    iterations: int
    converged: bool
    seconds: float
    node_updates: int
    changes: list[float] = field(default_factory=list)

    @property
    def node_updates_per_s(self) -> float:
        return self.node_updates / self.seconds if self.seconds > 0 else float("inf")


def _ca_model(dt: NDArray[np.float64], q: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Constant-acceleration model per axis for state (x, v, a) with white jerk of PSD q:

    F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
    Q = q [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]
    """
    n = dt.size
    F = np.zeros((n, 3, 3))
    F[:, 0, 0] = F[:, 1, 1] = F[:, 2, 2] = 1.0
    F[:, 0, 1] = F[:, 1, 2] = dt
    F[:, 0, 2] = dt**2 / 2
    Q = np.empty((n, 3, 3))
    Q[:, 0, 0] = dt**5 / 20
    Q[:, 0, 1] = Q[:, 1, 0] = dt**4 / 8
    Q[:, 0, 2] = Q[:, 2, 0] = dt**3 / 6
    Q[:, 1, 1] = dt**3 / 3
    Q[:, 1, 2] = Q[:, 2, 1] = dt**2 / 2
    Q[:, 2, 2] = dt
    return F, q * Q


def _shift(c: BlockChains, bi: int, k: int, d: NDArray[np.float64],
           circular: bool = False) -> None:
    """Re-express block bi's messages and beliefs in s' = s - d e_k (per node).

    Forward kernels: m_k -= d.  Backward kernels exp(l - s'Lam s/2 + eta's) with s = s' + c,
    c = d e_k:  eta' = eta - Lam c,  l' = l - c'Lam c/2 + eta'c (eta before the change)."""
    dd = d[:, None]
    c.fm[bi, :, :, k] -= dd
    c.bel_m[bi, :, k] -= d
    if circular:
        c.fm[bi, :, :, k] = wrap_angle(c.fm[bi, :, :, k])
        c.bel_m[bi, :, k] = wrap_angle(c.bel_m[bi, :, k])
    lam_kk = c.bLam[bi, :, :, k, k]
    c.bell[bi] += -0.5 * dd**2 * lam_kk + c.beta[bi, :, :, k] * dd
    c.beta[bi] -= c.bLam[bi, :, :, :, k] * dd[:, :, None]


class Engine:
    """Beliefs of a :class:`RigidBodyGraph` and the schedules that compute them.

    The engine knows the blocks and the schedules, not the sensors: every constant node enters
    through the hooks of its class (:mod:`fusion_core.nodes`), called in
    :data:`fusion_core.nodes.NODE_TYPES` order."""

    def __init__(self, graph: RigidBodyGraph, options: SolveOptions | None = None) -> None:
        self.graph = graph
        self.options = options or SolveOptions()
        self.hor: BlockChains | None = None  # east (x, v, a, tilt_n), north (x, v, a, tilt_e)
        self.ver: BlockChains | None = None  # up (x, v, a)
        self.hdg: BlockChains | None = None  # heading
        self.R_ref = np.zeros((0, 3, 3))

    # ------------------------------------------------------------------ building
    def _boxes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Bounds per ENU axis of (x, v, a): the data's extent plus a margin, and the paper's
        limits of 300 m/s and 1000 g."""
        fixes = [p for s in self.graph.constant_nodes() if (p := s.positions_m()) is not None]
        allp = np.concatenate(fixes) if fixes else np.zeros((1, 3))
        margin = self.graph.options.position_margin_m
        lo = np.column_stack([allp.min(0) - margin, np.full(3, -MAX_SPEED_M_S),
                              np.full(3, -MAX_ACCEL_M_S2)])
        hi = np.column_stack([allp.max(0) + margin, np.full(3, MAX_SPEED_M_S),
                              np.full(3, MAX_ACCEL_M_S2)])
        return lo, hi

    def _gyro_at_nodes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Gyro rate of the interval after each node and the angle-walk density (rad^2/s) of the
        interval after it (the gyro's white noise integrated: sigma^2 * sample period)."""
        t = self.graph.t_s
        N = t.size
        w = np.zeros((N, 3))
        walk = np.full(N, self.graph.options.no_gyro_walk)
        for s in self.graph.constant_nodes():
            r = s.gyro_rates(t, self.graph.options.gyro_walk_floor)
            if r is not None:
                w[r.inside] = r.w_rad_s
                walk[r.inside] = r.walk_rad2_s
        return w, walk

    def _init_reference(self) -> None:
        N = self.graph.n_nodes
        w, _ = self._gyro_at_nodes()
        R0 = np.eye(3)
        # the first registered type whose streams give an up vector: its earliest sample
        ups: dict[type, list[tuple[float, NDArray[np.float64]]]] = {}
        for s in self.graph.constant_nodes():
            if (u := s.first_up()) is not None:
                ups.setdefault(type(s), []).append(u)
        if ups:
            first = min(next(iter(ups.values())), key=lambda u: u[0])
            R0 = tilt_from_up(first[1])
        dt = np.diff(self.graph.t_s)
        inc = exp_so3(w[:-1] * dt[:, None]) if N > 1 else np.zeros((0, 3, 3))
        self.R_ref = compose_sequence(R0, inc)

    def _build(self) -> None:
        g = self.graph
        N, K = g.n_nodes, g.options.K
        lo, hi = self._boxes()
        tl = np.full((2, 1), -np.pi)
        self.hor = BlockChains(["e", "n"], N, 4, K, np.hstack([lo[:2], tl]),
                               np.hstack([hi[:2], -tl]), np.zeros(2, dtype=bool))
        self.ver = BlockChains(["u"], N, 3, K, lo[2:], hi[2:], np.zeros(1, dtype=bool))
        self.hdg = BlockChains(["heading"], N, 1, K, np.full((1, 1), -np.pi),
                               np.full((1, 1), np.pi), np.ones(1, dtype=bool))
        self._set_transitions()

    def _set_transitions(self) -> None:
        assert self.hor is not None and self.ver is not None
        dt = np.diff(self.graph.t_s)
        if dt.size == 0:
            return
        F, Q = _ca_model(dt, self.graph.options.jerk_psd)
        self.ver.F[0], self.ver.Q[0] = F, Q
        for bi in range(2):
            self.hor.F[bi, :, :3, :3] = F
            self.hor.Q[bi, :, :3, :3] = Q
        self._set_orientation_transitions()

    def _set_orientation_transitions(self) -> None:
        """delta[n+1] = delta[n] + Log(R_ref[n] Exp(w dt) R_ref[n+1]^T) + N(0, walk dt), per
        world axis (isotropic gyro noise keeps the axes independent)."""
        assert self.hor is not None and self.hdg is not None
        dt = np.diff(self.graph.t_s)
        if dt.size == 0:
            return
        w, walk = self._gyro_at_nodes()
        E = self.R_ref[:-1] @ exp_so3(w[:-1] * dt[:, None]) @ np.swapaxes(self.R_ref[1:], -1, -2)
        b = log_so3(E)
        q = walk[:-1] * dt
        # east block holds tilt_n (world axis 1), north block tilt_e (world axis 0)
        self.hor.b[0, :, 3], self.hor.Q[0, :, 3, 3] = b[:, 1], q
        self.hor.b[1, :, 3], self.hor.Q[1, :, 3, 3] = b[:, 0], q
        self.hdg.b[0, :, 0], self.hdg.Q[0, :, 0, 0] = b[:, 2], q

    # ------------------------------------------------------------------ constant nodes
    def _heading_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Heading perturbation mean and variance per node (uniform -> 0 and pi^2/3)."""
        assert self.hdg is not None
        hu = self.hdg.bel_u[0]
        known = hu < 0.5
        mu = np.where(known, self.hdg.bel_m[0, :, 0], 0.0)
        var = np.where(known, self.hdg.bel_P[0, :, 0, 0], UNIFORM_ANGLE_VAR)
        return mu, var

    def _angle_beliefs(self, first: bool) -> AngleBeliefs:
        """The orientation perturbation's beliefs per node; before the first sweep the up angles
        are 0 with a (0.1 rad)^2 assumption."""
        assert self.hor is not None
        du_mu, du_var = self._heading_state()
        if first:
            z, v = np.zeros(self.graph.n_nodes), np.full(self.graph.n_nodes, 0.1**2)
            return AngleBeliefs(du_mu, du_var, z, v, z, v)
        # the east block holds tilt_n, the north block tilt_e
        return AngleBeliefs(du_mu, du_var, self.hor.bel_m[0, :, 3], self.hor.bel_P[0, :, 3, 3],
                            self.hor.bel_m[1, :, 3], self.hor.bel_P[1, :, 3, 3])

    def _reference(self) -> Reference:
        lo, hi = self._boxes()
        return Reference(self.graph.t_s, self.R_ref, heading_of(self.R_ref), lo, hi)

    def _chain_set(self) -> Chains:
        assert self.hor is not None and self.ver is not None and self.hdg is not None
        return Chains(self.hor, self.ver, self.hdg)

    def _set_observations(self, first: bool) -> None:
        """Constant nodes -> observation rows of the blocks, expanded about the reference
        (each type's :meth:`~fusion_core.nodes.base.ConstantNode.observe`)."""
        chains = self._chain_set()
        ref, angles = self._reference(), self._angle_beliefs(first)
        parts: dict[Block, list[Observations]] = {b: [] for b in Block}
        for s in self.graph.constant_nodes():
            for rows in s.observe(ref, angles):
                parts[rows.block].append(rows.obs)
        for block, obs in parts.items():
            c, bi = chains.of(block)
            c.obs[bi] = Observations.concat(obs, c.d)

    def _set_drives(self, first: bool) -> None:
        """Intervals driven by a constant node (:class:`fusion_core.nodes.PreintegratedImu`)
        get its motion model instead of the constant-acceleration prior (each type's
        :meth:`~fusion_core.nodes.base.ConstantNode.drive`)."""
        if self.graph.n_nodes < 2:
            return
        chains = self._chain_set()
        ref, angles = self._reference(), self._angle_beliefs(first)
        for s in self.graph.constant_nodes():
            s.drive(ref, angles, chains, self.options.unknown_heading_accel_psd)

    # ------------------------------------------------------------------ relinearisation
    def _perturbation(self) -> NDArray[np.float64]:
        """(N, 3) world-frame orientation perturbation means (heading 0 while uniform)."""
        assert self.hor is not None
        du, _ = self._heading_state()
        return np.column_stack([self.hor.bel_m[1, :, 3], self.hor.bel_m[0, :, 3], du])

    def _relinearise(self) -> float:
        """Fold the orientation perturbation means into the reference; returns the largest
        |delta| in its own sigma (0 once converged)."""
        assert self.hor is not None and self.hdg is not None
        d = self._perturbation()
        sig = np.sqrt(np.maximum(np.column_stack([
            self.hor.bel_P[1, :, 3, 3], self.hor.bel_P[0, :, 3, 3],
            np.where(self.hdg.bel_u[0] < 0.5, self.hdg.bel_P[0, :, 0, 0], np.inf)]), 1e-30))
        change = float(np.max(np.abs(d) / sig)) if d.size else 0.0
        self.R_ref = exp_so3(d) @ self.R_ref
        # messages and beliefs move with the reference, so an incremental update later starts
        # from messages consistent with the new expansion point
        _shift(self.hor, 1, 3, d[:, 0])
        _shift(self.hor, 0, 3, d[:, 1])
        _shift(self.hdg, 0, 0, d[:, 2], circular=True)
        self._set_orientation_transitions()
        return change

    # ------------------------------------------------------------------ schedules
    def _chains(self) -> list[BlockChains]:
        assert self.hor is not None and self.ver is not None and self.hdg is not None
        return [self.hor, self.ver, self.hdg]

    def _sweep(self, start: int = 0, stop: int | None = None,
               tol: float = -1.0) -> NDArray[np.bool_]:
        """One forward-backward pass of every block (heaviest first, so two threads balance);
        returns which nodes were recomputed."""
        tasks = []
        masks = []
        for c in self._chains():
            t, m = c.tasks(start, stop, tol)
            tasks += t
            masks.append(m)
        run_tasks(tasks, self.options.threads)
        return np.any(np.vstack(masks), axis=0)

    def solve(self, on_sweep: Callable[[int], None] | None = None) -> SolveReport:
        """Build the chains and sweep until convergence (or the iteration cap);
        ``on_sweep(i)`` is called after sweep i (progress)."""
        t0 = time.perf_counter()
        self._init_reference()
        self._build()
        changes: list[float] = []
        prev_pos = None
        converged = False
        it = 0
        for it in range(1, self.options.max_iterations + 1):
            self._set_observations(first=(it == 1))
            self._set_drives(first=(it == 1))
            self._sweep()
            dtheta = self._relinearise()
            pos_m, pos_s = self.position()
            dpos = float(np.max(np.abs(pos_m - prev_pos) / np.maximum(pos_s, 1e-15))) \
                if prev_pos is not None else np.inf
            prev_pos = pos_m
            change = max(dtheta, dpos)
            changes.append(change)
            if on_sweep is not None:
                on_sweep(it)
            if change < self.options.tol:
                converged = True
                break
        secs = time.perf_counter() - t0
        return SolveReport(it, converged, secs, it * self.graph.n_nodes, changes)

    def add(self, *streams: ConstantNode) -> SolveReport:
        """Add measurements to a solved graph and recompute only the nodes they affect: the
        forward pass starts at the first changed node and the backward pass at the last, each
        stopping once the messages no longer change (``incremental_tol`` of a sigma)."""
        if self.hor is None:
            raise RuntimeError("solve() before add()")
        t0 = time.perf_counter()
        old_N = self.graph.n_nodes
        old_to_new, first, last = self.graph.add(*streams)
        if self.graph.n_nodes != old_N:
            self._reindex(old_to_new)
        self._set_transitions()
        self._set_observations(first=False)
        self._set_drives(first=False)
        touched = self._sweep(first, last, self.options.incremental_tol)
        secs = time.perf_counter() - t0
        return SolveReport(1, True, secs, int(touched.sum()), [])

    def _reindex(self, old_to_new: NDArray[np.int64]) -> None:
        """Move stored messages and the reference to the new node numbering; a new node gets
        the reference of its predecessor carried forward by the gyro."""
        N = self.graph.n_nodes
        R_new = np.zeros((N, 3, 3))
        have = np.zeros(N, dtype=bool)
        R_new[old_to_new] = self.R_ref
        have[old_to_new] = True
        w, _ = self._gyro_at_nodes()
        t = self.graph.t_s
        k0 = int(np.argmax(have))
        for n in range(k0 - 1, -1, -1):
            R_new[n] = R_new[n + 1] @ exp_so3(-w[n] * (t[n + 1] - t[n]))
        for n in range(k0 + 1, N):
            if not have[n]:
                R_new[n] = R_new[n - 1] @ exp_so3(w[n - 1] * (t[n] - t[n - 1]))
        self.R_ref = R_new
        lo, hi = self._boxes()
        out = []
        for old in self._chains():
            new = BlockChains(old.names, N, old.d, old.K, old.box_lo, old.box_hi, old.circular)
            for name in ("fw", "fm", "fP", "fU", "fn", "bell", "bLam", "beta", "bn", "bel_m",
                         "bel_P", "bel_u"):
                getattr(new, name)[:, old_to_new] = getattr(old, name)
            new.pw, new.pm, new.pP, new.pU, new.pn = old.pw, old.pm, old.pP, old.pU, old.pn
            out.append(new)
        self.hor, self.ver, self.hdg = out
        self.hor.box_lo[:, :3], self.hor.box_hi[:, :3] = lo[:2], hi[:2]
        self.ver.box_lo[:], self.ver.box_hi[:] = lo[2:], hi[2:]

    def objective(self, fix_cap_sigma: float = 3.0) -> float:
        """The MAP objective of the current solution, as a chi-square: GNSS residuals (each
        capped at ``fix_cap_sigma`` so an outlier counts as one) plus, on the intervals the
        IMU drives (:class:`~fusion_core.nodes.PreintegratedImu`), the (x, v) transition
        residuals r = s' - F s - b weighted by Q^-1, and the up angles' transitions.  Heading
        constant nodes are left out, so a heading held fixed by tight constant nodes can be
        profiled: J(psi) is the data's misfit at that heading.  (The constant nodes' terms are their
        :meth:`~fusion_core.nodes.base.ConstantNode.misfit`.)"""
        assert self.hor is not None and self.ver is not None
        g = self.graph
        # re-expand the transitions about the current reference (the last relinearisation
        # moved it after the sweep) so residuals and beliefs refer to the same point
        self._set_drives(first=False)
        J = 0.0
        x, _ = self.position()
        solution = Solution(x, self._chain_set(), fix_cap_sigma)
        for s in g.constant_nodes():
            for term in s.misfit(g.t_s, solution):
                J += term
        # the up angles' own chain (gyro-driven): without it a wrong heading could be bought
        # back by a free tilt (in a steady turn one mimics the other)
        for bi in range(2):
            m = self.hor.bel_m[bi, :, 3]
            r = m[1:] - m[:-1] - self.hor.b[bi, :, 3]
            q = self.hor.Q[bi, :, 3, 3]
            J += float(np.sum(r**2 / np.maximum(q, 1e-30)))
        return J

    # ------------------------------------------------------------------ results
    def _xva(self, k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        assert self.hor is not None and self.ver is not None
        m = np.column_stack([self.hor.bel_m[0, :, k], self.hor.bel_m[1, :, k],
                             self.ver.bel_m[0, :, k]])
        v = np.column_stack([self.hor.bel_P[0, :, k, k], self.hor.bel_P[1, :, k, k],
                             self.ver.bel_P[0, :, k, k]])
        return m, np.sqrt(np.maximum(v, 0.0))

    def position(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Posterior mean ENU position (N, 3), m, and its one-sigma (N, 3)."""
        return self._xva(0)

    def velocity(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Posterior mean ENU velocity (N, 3), m/s, and its one-sigma."""
        return self._xva(1)

    def acceleration(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Posterior mean ENU acceleration (N, 3), m/s^2 (gravity removed), and its one-sigma."""
        return self._xva(2)

    def world_from_device(self) -> NDArray[np.float64]:
        """Posterior mean orientation (N, 3, 3)."""
        return exp_so3(self._perturbation()) @ self.R_ref

    def orientation_sigma(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(N, 2) one-sigma of the up angles about east and north (rad), and (N,) the heading's
        share of uniform mass (1 = heading unknown)."""
        assert self.hor is not None and self.hdg is not None
        v = np.column_stack([self.hor.bel_P[1, :, 3, 3], self.hor.bel_P[0, :, 3, 3]])
        return np.sqrt(np.maximum(v, 0.0)), self.hdg.bel_u[0].copy()

    def heading_sigma(self) -> NDArray[np.float64]:
        """(N,) heading one-sigma (rad); inf where the heading is still uniform."""
        assert self.hdg is not None
        return np.where(self.hdg.bel_u[0] < 0.5, np.sqrt(self.hdg.bel_P[0, :, 0, 0]), np.inf)

    def belief(self, node: int, variable: str, axis: int = 0) -> BoundedGMM:
        """The bounded 1-D mixture of one scalar at one node.

        variable: ``x``, ``v``, ``a`` (axis 0, 1, 2 = E, N, U), ``tilt_e``, ``tilt_n`` (the up
        angles about east / north, relative to the reference, rad) or ``heading`` (absolute, rad).
        """
        assert self.hor is not None and self.ver is not None and self.hdg is not None
        if variable in ("x", "v", "a"):
            k = "xva".index(variable)
            if axis < 2:
                return self.hor.marginal(axis, node, k)
            return self.ver.marginal(0, node, k)
        if variable == "tilt_e":
            return self.hor.marginal(1, node, 3)
        if variable == "tilt_n":
            return self.hor.marginal(0, node, 3)
        if variable == "heading":
            gm = self.hdg.marginal(0, node, 0)
            ref = float(heading_of(self.R_ref[node]))
            return BoundedGMM(wrap_angle(gm.means + ref), gm.variances, gm.weights, gm.uniform,
                              -np.pi, np.pi, True)
        raise ValueError(f"unknown variable {variable!r}: x, v, a, tilt_e, tilt_n, heading")
