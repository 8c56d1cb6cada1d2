"""Structure-of-arrays container for chains of blocks and the Python face of ``chain.sweep``."""

from __future__ import annotations

import functools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusion_core import chain
from fusion_core.mixture import BoundedGMM


@dataclass
class Observations:
    """Scalar measurements z = h . s + noise on the nodes of one block chain (constant nodes).

    Each row: node index, h (d), z, variance r, outlier fraction eps (0 = Gaussian) and the range
    L of z over which the outlier part is uniform.
    """

    node: NDArray[np.int64]
    h: NDArray[np.float64]
    z: NDArray[np.float64]
    r: NDArray[np.float64]
    eps: NDArray[np.float64]
    L: NDArray[np.float64]

    @classmethod
    def empty(cls, d: int) -> Observations:
        return cls(np.zeros(0, np.int64), np.zeros((0, d)), np.zeros(0), np.zeros(0),
                   np.zeros(0), np.zeros(0))

    @classmethod
    def concat(cls, parts: list[Observations], d: int) -> Observations:
        parts = [p for p in parts if p.node.size]
        if not parts:
            return cls.empty(d)
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("node", "h", "z", "r", "eps", "L")))

    def __len__(self) -> int:
        return int(self.node.size)


@dataclass
class BlockChains:
    """B chains of N nodes, each node holding a d-dimensional block; K kernels per message.

    Topology and measurements (F, b, Q, observations, prior, box) live here; the messages and
    beliefs they produce are in the ``f*``, ``b*`` and ``bel_*`` arrays.
    """

    names: list[str]
    N: int
    d: int
    K: int
    box_lo: NDArray[np.float64]  # (B, d)
    box_hi: NDArray[np.float64]  # (B, d)
    circular: NDArray[np.bool_]  # (B,)
    F: NDArray[np.float64] = field(init=False)
    b: NDArray[np.float64] = field(init=False)
    Q: NDArray[np.float64] = field(init=False)

    def __post_init__(self) -> None:
        B, N, d, K = len(self.names), self.N, self.d, self.K
        if np.any(self.circular) and d != 1:
            raise ValueError("circular blocks must be one-dimensional")
        self.F = np.broadcast_to(np.eye(d), (B, max(N - 1, 1), d, d)).copy()
        self.b = np.zeros((B, max(N - 1, 1), d))
        self.Q = np.broadcast_to(np.eye(d) * 1e-12, (B, max(N - 1, 1), d, d)).copy()
        self.obs = [Observations.empty(d) for _ in range(B)]
        # prior on node 0: default = the uniform box
        self.pw = np.zeros((B, K))
        self.pm = np.zeros((B, K, d))
        self.pP = np.zeros((B, K, d, d))
        self.pU = np.ones(B)
        self.pn = np.zeros(B, np.int64)
        self._alloc()

    def _alloc(self) -> None:
        B, N, d, K = len(self.names), self.N, self.d, self.K
        self.fw = np.zeros((B, N, K))
        self.fm = np.zeros((B, N, K, d))
        self.fP = np.zeros((B, N, K, d, d))
        self.fU = np.zeros((B, N))
        self.fn = np.zeros((B, N), np.int64)
        self.bell = np.zeros((B, N, K))
        self.bLam = np.zeros((B, N, K, d, d))
        self.beta = np.zeros((B, N, K, d))
        self.bn = np.zeros((B, N), np.int64)
        self.bel_m = np.zeros((B, N, d))
        self.bel_P = np.zeros((B, N, d, d))
        # before the first sweep every belief is uniform (no information yet)
        self.bel_u = np.ones((B, N))

    @property
    def B(self) -> int:
        return len(self.names)

    @property
    def box_c(self) -> NDArray[np.float64]:
        return 0.5 * (self.box_lo + self.box_hi)

    @property
    def box_var(self) -> NDArray[np.float64]:
        return (self.box_hi - self.box_lo) ** 2 / 12.0

    def set_prior(self, block: int, means: NDArray[np.float64], covs: NDArray[np.float64],
                  weights: NDArray[np.float64], uniform_mass: float = 0.0) -> None:
        """Prior on node 0 of one block: kernels (means (k, d), covs (k, d, d), weights (k,))."""
        k = len(weights)
        if k > self.K:
            raise ValueError(f"prior has {k} kernels, more than K={self.K}")
        tot = float(np.sum(weights)) + uniform_mass
        self.pn[block] = k
        self.pw[block, :k] = np.asarray(weights) / tot
        self.pm[block, :k] = means
        self.pP[block, :k] = covs
        self.pU[block] = uniform_mass / tot

    def _pack_obs(self) -> chain.ObservationRows:
        B, N, d = self.B, self.N, self.d
        M = max([len(o) for o in self.obs] + [1])
        ptr = np.zeros((B, N + 1), np.int64)
        oh = np.zeros((B, M, d))
        oz = np.zeros((B, M))
        orr = np.ones((B, M))
        oeps = np.zeros((B, M))
        oL = np.ones((B, M))
        for bi, o in enumerate(self.obs):
            if len(o) == 0:
                continue
            if np.any((o.node < 0) | (o.node >= N)):
                raise ValueError(f"block {self.names[bi]}: observation on a node outside 0..{N-1}")
            if np.any(~(o.r > 0)) or np.any(~np.isfinite(o.z)):
                raise ValueError(f"block {self.names[bi]}: observations need finite z and r > 0")
            order = np.argsort(o.node, kind="stable")
            k = len(o)
            oh[bi, :k] = o.h[order]
            oz[bi, :k] = o.z[order]
            orr[bi, :k] = o.r[order]
            oeps[bi, :k] = o.eps[order]
            oL[bi, :k] = o.L[order]
            counts = np.bincount(o.node, minlength=N)
            ptr[bi, 1:] = np.cumsum(counts)
        return chain.ObservationRows(ptr, oh, oz, orr, oeps, oL)

    def tasks(
        self, start: int = 0, stop: int | None = None, tol: float = -1.0,
        blocks: list[int] | None = None,
    ) -> tuple[list[Callable[[], None]], NDArray[np.bool_]]:
        """One forward-backward pass as one task per block (each releases the GIL), and the
        touched-node mask those tasks fill in."""
        obs = self._pack_obs()
        touched = np.zeros((self.B, self.N), dtype=np.bool_)
        trans = chain.Transitions(self.F, self.b, self.Q)
        prior = chain.Prior(self.pw, self.pm, self.pP, self.pU, self.pn)
        box = chain.Box(self.box_c, self.box_var, self.circular)
        fwd = chain.Forward(self.fw, self.fm, self.fP, self.fU, self.fn)
        bwd = chain.Backward(self.bell, self.bLam, self.beta, self.bn)
        bel = chain.Beliefs(self.bel_m, self.bel_P, self.bel_u)
        span = chain.Span(int(start), int(self.N - 1 if stop is None else stop), float(tol))

        def task(bi: int) -> None:
            chain.sweep_block(bi, trans, prior, obs, box, self.K, fwd, bwd, bel, span, touched)

        ids = range(self.B) if blocks is None else blocks
        return [functools.partial(task, bi) for bi in ids], touched

    def run(self, start: int = 0, stop: int | None = None, tol: float = -1.0,
            threads: int = 1) -> NDArray[np.bool_]:
        """One forward-backward pass over every block; returns the touched-node mask."""
        tasks, touched = self.tasks(start, stop, tol)
        run_tasks(tasks, threads)
        return touched


    def marginal(self, block: int, node: int, dim: int = 0) -> BoundedGMM:
        """The belief of one scalar of one block at one node as a bounded 1-D mixture.

        Built from the stored forward and backward messages (all kernel pairs, unreduced)."""
        d = self.d
        lo, hi = float(self.box_lo[block, dim]), float(self.box_hi[block, dim])
        means, variances, logw = [], [], []
        pm = np.empty(d)
        pP = np.empty((d, d))
        flat_log = -np.inf
        bP = np.diag(self.box_var[block])
        for j in range(self.bn[block, node]):
            Lam = self.bLam[block, node, j]
            eta = self.beta[block, node, j]
            ell = self.bell[block, node, j]
            srcs = [(np.log(self.fw[block, node, k]), self.fm[block, node, k],
                     self.fP[block, node, k]) for k in range(self.fn[block, node])]
            if self.fU[block, node] > 0:
                if not np.any(Lam):
                    flat_log = np.logaddexp(flat_log, np.log(self.fU[block, node]) + ell)
                else:
                    srcs.append((np.log(self.fU[block, node]), self.box_c[block], bP))
            for lw0, m, P in srcs:
                eta2, ell2 = eta.copy(), ell
                if self.circular[block] and Lam[0, 0] > 0:
                    mu_b = eta[0] / Lam[0, 0]
                    shift = chain.wrap(mu_b - m[0]) - (mu_b - m[0])
                    eta2[0] += Lam[0, 0] * shift
                    ell2 = ell - 0.5 * Lam[0, 0] * (shift * shift + 2 * shift * mu_b)
                lw = chain.info_times_gauss(lw0, m, P, ell2, Lam, eta2, d, pm, pP)
                means.append(pm[dim])
                variances.append(pP[dim, dim])
                logw.append(lw)
        allw = np.asarray(logw + [flat_log])
        mx = np.max(allw)
        w = np.exp(allw - mx)
        w /= w.sum()
        circ = bool(self.circular[block])
        gm = BoundedGMM(means, variances, np.ones(len(means)), 0.0, lo, hi, circ)
        mass = w[:-1] * (1.0 if circ else gm.truncation())
        return BoundedGMM(means, variances, mass, w[-1] / (hi - lo), lo, hi, circ)


def run_tasks(tasks: list[Callable[[], None]], threads: int) -> None:
    """Run GIL-free tasks on ``threads`` threads (in order on one)."""
    if threads <= 1 or len(tasks) <= 1:
        for t in tasks:
            t()
        return
    pool = _pool(threads)
    for f in [pool.submit(t) for t in tasks]:
        f.result()


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(threads: int) -> ThreadPoolExecutor:
    """One long-lived pool per thread count (starting threads for every sweep cost more than
    the sweep on short logs)."""
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(max_workers=threads,
                                             thread_name_prefix="fusemap-sweep")
    return _POOLS[threads]
