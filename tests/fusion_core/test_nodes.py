"""Constant-node types: the registry, and a new type plugged in by its class and one
registration (checked against a dense least-squares solve of the up chain)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

import fusion_core.nodes
from fusion_core import Engine, GraphOptions, PositionFixes, RigidBodyGraph, SolveOptions
from fusion_core.blocks import Observations
from fusion_core.nodes import NODE_TYPES, ConstantNode
from fusion_core.nodes.base import (
    AngleBeliefs,
    Block,
    Reference,
    Rows,
    X,
    as_samples,
    nearest_node,
)
from fusion_core.nodes.base import ConstantNode as BaseConstantNode

#: the engine's up beliefs must equal the dense solve's to this (m, m^2)
oracle_tol = 1e-6


@dataclass
class HeightFixes(ConstantNode):
    """A test type: heights (m, up) with one-sigma sigma_m, e.g. from a barometer."""

    t_s: NDArray[np.float64]
    up_m: NDArray[np.float64]
    sigma_m: float

    def __post_init__(self) -> None:
        self.t_s = as_samples(self.t_s, (), "t_s")
        self.up_m = as_samples(self.up_m, (), "up_m")
        if not self.sigma_m > 0:
            raise ValueError("height sigma must be > 0")

    def observe(self, ref: Reference, angles: AngleBeliefs) -> Sequence[Rows]:
        nodes = nearest_node(ref.t_s, self.t_s)
        n = nodes.size
        h = np.zeros((n, Block.UP.dim))
        h[:, X] = 1.0
        return [Rows(Block.UP, Observations(nodes, h, self.up_m, np.full(n, self.sigma_m**2),
                                            np.zeros(n), np.ones(n)))]


def test_registered_types_are_constant_node_dataclasses():
    assert ConstantNode is BaseConstantNode
    for kind in NODE_TYPES:
        assert issubclass(kind, ConstantNode) and dataclasses.is_dataclass(kind)
        assert "t_s" in {f.name for f in dataclasses.fields(kind)}
        assert getattr(fusion_core.nodes, kind.__name__) is kind
    assert len(set(NODE_TYPES)) == len(NODE_TYPES)


def test_an_unregistered_type_is_refused():
    g = RigidBodyGraph()
    with pytest.raises(TypeError, match="NODE_TYPES"):
        g.add(HeightFixes(np.array([0.0]), np.array([1.0]), 1.0))
    assert g.n_nodes == 0 and not g.streams


def test_graph_attach_picks_the_nearest_rigid_body():
    g = RigidBodyGraph()
    g.add(PositionFixes(np.array([0.0, 1.0, 2.0]), np.zeros((3, 3)), np.ones(3)))
    np.testing.assert_array_equal(g.attach(np.array([-5.0, 0.4, 0.6, 1.5, 9.0])),
                                  [0, 0, 1, 2, 2])


def dense_up_solution(eng: Engine, rows: list[tuple[int, float, float]]
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Means and variances of x_u from the normal equations of the whole up chain: node 0's
    prior is the box's moments, then the chain's own F, Q, and rows (node, z, r) on x_u."""
    assert eng.ver is not None
    c = eng.ver
    N, d = c.N, c.d
    Lam = np.zeros((N * d, N * d))
    eta = np.zeros(N * d)
    B_inv = np.diag(1.0 / c.box_var[0])
    Lam[:d, :d] += B_inv
    eta[:d] += B_inv @ c.box_c[0]
    for n in range(N - 1):
        F, Qi = c.F[0, n], np.linalg.inv(c.Q[0, n])
        A = np.zeros((d, N * d))  # residual s[n+1] - F s[n] - b
        A[:, n * d:(n + 1) * d] = -F
        A[:, (n + 1) * d:(n + 2) * d] = np.eye(d)
        Lam += A.T @ Qi @ A
        eta += A.T @ Qi @ c.b[0, n]
    for node, z, r in rows:
        Lam[node * d, node * d] += 1.0 / r
        eta[node * d] += z / r
    cov = np.linalg.inv(Lam)
    mean = cov @ eta
    return mean[::d], np.diag(cov)[::d]


def test_a_new_type_needs_only_its_class_and_a_registration(monkeypatch, rng):
    monkeypatch.setattr(fusion_core.nodes, "NODE_TYPES", (*NODE_TYPES, HeightFixes))
    t_fix = np.arange(0.0, 20.0, 1.0)
    fixes = PositionFixes(t_fix, rng.normal(0.0, 1.0, (t_fix.size, 3)),
                          np.array([1.0, 1.0, 30.0]), 0.0)
    t_h = np.arange(0.5, 20.0, 2.0)
    heights = HeightFixes(t_h, 0.1 * t_h + rng.normal(0.0, 0.2, t_h.size), 0.2)
    g = RigidBodyGraph(GraphOptions(jerk_psd=0.1, K=1))
    g.add(heights, fixes)
    eng = Engine(g, SolveOptions(threads=1))
    rep = eng.solve()
    assert rep.converged
    assert g.sensors() == {"HeightFixes": t_h.size, "PositionFixes": t_fix.size}
    rows = [(int(n), float(z), 30.0**2) for n, z in zip(g.attach(t_fix), fixes.enu_m[:, 2],
                                                        strict=True)]
    rows += [(int(n), float(z), 0.2**2) for n, z in zip(g.attach(t_h), heights.up_m,
                                                        strict=True)]
    mean, var = dense_up_solution(eng, rows)
    x, sx = eng.position()
    assert np.max(np.abs(x[:, 2] - mean)) < oracle_tol
    assert np.max(np.abs(sx[:, 2] ** 2 - var)) < oracle_tol
    # and the heights did the work: the up track follows them, not the 30 m fixes
    up_error_m = np.abs(x[g.attach(t_h), 2] - 0.1 * t_h)
    max_up_error_m = 0.5
    assert np.max(up_error_m) < max_up_error_m
