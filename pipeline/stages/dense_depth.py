"""One photo's depth and normal maps: the kernels' inputs packed (:func:`_problem`), PatchMatch
coarse to fine (:func:`compute_depth_map`), the geometric pass (:func:`refine_geometric`), and
the pixels dropped near textureless areas.  The kernels are in
:mod:`pipeline.stages.dense_kernels`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.stages.dense_kernels import (
    G_A,
    G_B,
    G_BACK,
    G_C,
    G_E,
    G_H,
    G_W,
    N_GEO,
    N_PARAMS,
    P_GEOM_MAX_PX,
    P_GEOM_WEIGHT,
    P_INV_HI,
    P_INV_LO,
    P_MAX_TRI_COS,
    P_MIN_AREA,
    P_MIN_INCIDENCE_COS,
    P_MIN_TRI_COS,
    P_MIN_VALID,
    P_MIN_VAR,
    P_RADIUS,
    P_STEP,
    P_TOP_K,
    REGION_COUNTS,
    REGIONS,
    patch_match_init,
    patch_match_sweep,
    plane_sweep,
    window_stats,
)
from pipeline.stages.dense_views import ImageCache, View, map_size, scaled_K

#: PatchMatch: a view counts for a pixel only between these triangulation angles
MIN_TRIANGULATION_DEG = 1.0
MAX_TRIANGULATION_DEG = 60.0
#: planes seen at more than this angle from their normal are not matched (grazing views)
MAX_INCIDENCE_DEG = 80.0
#: windows with less contrast than this (grey levels 0..1, one sigma) are not matched, in the
#: photo or in a source
MIN_TEXTURE = 0.01
#: a source sees the window at most this much smaller or larger (linear scale; beyond it detail
#: is compared with blur, and tiny footprints match smooth gradients anywhere)
MAX_SCALE = 3.0
#: pixels this many window radii from a textureless one (sky, fog) are dropped
TEXTURELESS_MARGIN = 2.0
#: a pixel needs at least this many usable source views: one.  A surface that only one source
#: sees (walking forward, the near side of the street has left the frames ahead) is matched on
#: it, and the fusion's check that other photos' maps agree (min_consistent_views) is what
#: keeps a bad match out.  Against 2: the real Lund street
#: 30,274 -> 43,811 points; the rendered walks 1.2-1.4x the points, 16-31 % more of the surface
#: within 5 cm, the same median error and share within 3x of it (benchmarks/bench_dense.py)
MIN_VALID_VIEWS = 1
#: the geometric pass: cost weight per pixel of reprojection error, and its cap (COLMAP's
#: geom_consistency_regularizer and geom_consistency_max_cost)
GEOM_WEIGHT = 0.3
GEOM_MAX_PX = 3.0


@dataclass
class _Problem:
    """One photo and its sources at one depth-map size, as the kernels take them."""

    grey: NDArray[np.float32]
    mean: NDArray[np.float32]
    std: NDArray[np.float32]
    srcs: NDArray[np.float32]
    src_depth: NDArray[np.float32]
    geo: NDArray[np.float64]
    K: NDArray[np.float64]
    kinv: NDArray[np.float64]
    prm: NDArray[np.float64]

    def args(self) -> tuple:
        return (self.grey, self.mean, self.std, self.srcs, self.src_depth, self.geo, self.kinv,
                self.prm)


def _problem(ref: View, sources: list[View], images: ImageCache, max_size: int,
             drange: tuple[float, float], preset: dict[str, Any],
             source_depths: list[NDArray] | None = None) -> _Problem:
    """The kernels' inputs; with ``source_depths`` (the sources' depth maps at this size) the
    cost gets the geometric-consistency term."""
    size = map_size(ref, max_size)
    K = scaled_K(ref, size)
    kinv = np.linalg.inv(K)
    grey = images.get(ref, size)
    rad, step = int(preset["window_radius"]), int(preset["window_step"])
    if rad % step:
        raise ValueError(f"window radius {rad} is not a multiple of the step {step}")
    mean, std = window_stats(grey, rad, step, MIN_TEXTURE)
    n = len(sources)
    sizes = [map_size(v, max_size) for v in sources]
    hmax, wmax = max(s[1] for s in sizes), max(s[0] for s in sizes)
    srcs = np.zeros((n, hmax, wmax), dtype=np.float32)
    src_depth = np.zeros((n, hmax, wmax) if source_depths is not None else (n, 1, 1),
                         dtype=np.float32)
    geo = np.zeros((n, N_GEO))
    for k, (v, sz) in enumerate(zip(sources, sizes, strict=True)):
        srcs[k, :sz[1], :sz[0]] = images.get(v, sz)
        if source_depths is not None:
            src_depth[k, :sz[1], :sz[0]] = source_depths[k]
        R = v.R @ ref.R.T
        t = v.t - R @ ref.t
        Ks = scaled_K(v, sz)
        geo[k, G_A:G_A + 9] = (Ks @ R @ kinv).ravel()
        geo[k, G_B:G_B + 3] = Ks @ t
        geo[k, G_C:G_C + 3] = -R.T @ t
        geo[k, G_BACK:G_BACK + 9] = (K @ R.T @ np.linalg.inv(Ks)).ravel()
        geo[k, G_E:G_E + 3] = K @ R.T @ t
        geo[k, G_H] = sz[1]
        geo[k, G_W] = sz[0]
    prm = np.zeros(N_PARAMS)
    prm[P_RADIUS] = rad
    prm[P_STEP] = step
    prm[P_MIN_AREA] = 1.0 / MAX_SCALE ** 2
    prm[P_MIN_VAR] = MIN_TEXTURE ** 2
    prm[P_MIN_TRI_COS] = math.cos(math.radians(MIN_TRIANGULATION_DEG))
    prm[P_MAX_TRI_COS] = math.cos(math.radians(MAX_TRIANGULATION_DEG))
    prm[P_MIN_INCIDENCE_COS] = math.cos(math.radians(MAX_INCIDENCE_DEG))
    prm[P_TOP_K] = min(preset["top_k"], n)
    prm[P_MIN_VALID] = min(MIN_VALID_VIEWS, n)
    prm[P_INV_LO] = 1.0 / drange[1]
    prm[P_INV_HI] = 1.0 / drange[0]
    if source_depths is not None:
        prm[P_GEOM_WEIGHT] = GEOM_WEIGHT
        prm[P_GEOM_MAX_PX] = GEOM_MAX_PX
    return _Problem(grey, mean, std, srcs, src_depth, geo, np.asarray(K, dtype=np.float64),
                    np.asarray(kinv, dtype=np.float64), prm)


def _patch_match(p: _Problem, depth: NDArray, normal: NDArray, iterations: int, seed: int,
                 first_sigma: float = 1.0, random_trials: bool = True) -> NDArray:
    """PatchMatch from the given planes (depth 0: a random one); returns the costs.  Without
    ``random_trials`` (refining planes that are mostly right already) each pixel tries only
    its near neighbours' planes and perturbed planes of its own."""
    cost = np.full(depth.shape, 2.0)
    # the kernels are numba dispatchers (mypy does not see their signatures)
    patch_match_init(depth, normal, cost, *p.args(), seed)  # type: ignore[call-arg]
    for it in range(iterations):
        ds = 0.2 * first_sigma * 0.5 ** it
        ns = 0.4 * first_sigma * 0.5 ** it
        for colour in (0, 1):
            patch_match_sweep(colour, it, depth, normal, cost, *p.args(),  # type: ignore[call-arg]
                              REGIONS, REGION_COUNTS, len(REGIONS) if random_trials else 4,
                              seed, ds, ns, 0 if random_trials else 2)
    return cost


def _upsample(coarse: NDArray, shape: tuple[int, int]) -> NDArray:
    """Nearest-neighbour upsampling on the maps' grid (pixel (r, c) is the point (c, r) of the
    scaled camera: fine (r, c) reads coarse (r * ky, c * kx))."""
    h, w = shape
    ky = coarse.shape[0] / h
    kx = coarse.shape[1] / w
    rows = np.clip(np.rint(np.arange(h) * ky).astype(int), 0, coarse.shape[0] - 1)
    cols = np.clip(np.rint(np.arange(w) * kx).astype(int), 0, coarse.shape[1] - 1)
    return coarse[rows][:, cols]


def _drop_near_textureless(depth: NDArray, std: NDArray, rad: int) -> NDArray:
    """Depth 0 within ``TEXTURELESS_MARGIN`` window radii of a textureless pixel (sky, fog;
    the image border, where the window does not fit, does not count): the windows there
    straddle a silhouette, and the near surface bleeds into the sky beside it."""
    import cv2  # heavy: imported where it is used

    flat = (std <= 0).astype(np.uint8)
    flat[:rad + 1] = 0
    flat[-rad - 1:] = 0
    flat[:, :rad + 1] = 0
    flat[:, -rad - 1:] = 0
    m = int(TEXTURELESS_MARGIN * rad)
    if m <= 0 or not flat.any():
        return depth
    near = cv2.dilate(flat, np.ones((2 * m + 1, 2 * m + 1), np.uint8)) > 0
    return np.where(near, 0.0, depth)


def compute_depth_map(ref: View, sources: list[View], images: ImageCache,
                      drange: tuple[float, float], preset: dict[str, Any], seed: int,
                      method: str = "patchmatch"
                      ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32],
                                 NDArray[np.float64]]:
    """The photometric pass: depth (0 = none), normal (camera axes) and cost maps of one
    photo, and the scaled K.

    PatchMatch runs ``coarse_iterations`` at half the size from random planes, then
    ``fine_iterations`` at full size from the upsampled planes (near neighbours and perturbed
    planes only).  ``method="planesweep"``: the fronto-parallel sweep instead (for the
    comparison in benchmarks/bench_dense.py)."""
    p = _problem(ref, sources, images, preset["max_image_size"], drange, preset)
    h, w = p.grey.shape
    depth = np.zeros((h, w))
    normal = np.zeros((h, w, 3))
    if method == "planesweep":
        cost = np.full((h, w), 2.0)
        plane_sweep(depth, normal, cost, *p.args(),  # type: ignore[call-arg]  # numba
                     int(preset.get("sweep_depths", 96)))
    else:
        pc = _problem(ref, sources, images, preset["max_image_size"] // 2, drange, preset)
        dc = np.zeros(pc.grey.shape)
        nc = np.zeros((*pc.grey.shape, 3))
        cc = _patch_match(pc, dc, nc, preset["coarse_iterations"], seed)
        good = (dc > 0) & (cc < 1.0)
        depth = _upsample(np.where(good, dc, 0.0), (h, w)).copy()
        normal = _upsample(np.where(good[..., None], nc, 0.0), (h, w)).copy()
        cost = _patch_match(p, depth, normal, preset["fine_iterations"], seed + 1,
                            first_sigma=0.25, random_trials=False)
    keep = (cost <= preset["max_cost"]) & (depth > 0)
    depth = _drop_near_textureless(np.where(keep, depth, 0.0), p.std,
                                   int(preset["window_radius"])).astype(np.float32)
    keep &= depth > 0
    if method == "planesweep":
        nrm = normals_from_depth(depth, p.kinv)
        depth[np.all(nrm == 0, axis=-1)] = 0.0
    else:
        nrm = np.where(keep[..., None], normal, 0.0).astype(np.float32)
    return (np.asarray(depth, dtype=np.float32), np.asarray(nrm, dtype=np.float32),
            cost.astype(np.float32), p.K)


def refine_geometric(ref: View, sources: list[View], images: ImageCache,
                     drange: tuple[float, float], preset: dict[str, Any], seed: int,
                     depth: NDArray, normal: NDArray, source_depths: list[NDArray]
                     ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """The geometric pass (as COLMAP's): PatchMatch again from the photometric planes, the
    cost now including each source's forward-backward reprojection error through its
    photometric depth map, so that the maps agree with each other.  Pixels whose cost stays
    above ``max_cost`` plus the weight of ``max_geom_error_px`` are dropped."""
    p = _problem(ref, sources, images, preset["max_image_size"], drange, preset,
                 source_depths=source_depths)
    d = np.asarray(depth, dtype=np.float64).copy()
    n = np.asarray(normal, dtype=np.float64).copy()
    texture = p.std.copy()
    p.std[d <= 0] = 0.0  # what the photometric pass could not match stays empty
    cost = _patch_match(p, d, n, preset["geom_iterations"], seed + 2, first_sigma=0.25,
                        random_trials=False)
    keep = (cost <= preset["max_cost"] + GEOM_WEIGHT * preset["max_geom_error_px"]) & (d > 0)
    keep &= _drop_near_textureless(np.where(keep, d, 0.0), texture,
                                   int(preset["window_radius"])) > 0
    return (np.where(keep, d, 0.0).astype(np.float32),
            np.where(keep[..., None], n, 0.0).astype(np.float32), cost.astype(np.float32))


def normals_from_depth(depth: NDArray, kinv: NDArray) -> NDArray[np.float32]:
    """Unit normals (camera axes, facing the camera) from a depth map by central differences
    of the back-projected points; zero where a neighbour has no depth."""
    h, w = depth.shape
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([kinv[0, 0] * jj + kinv[0, 1] * ii + kinv[0, 2],
                     kinv[1, 0] * jj + kinv[1, 1] * ii + kinv[1, 2], np.ones_like(jj)], -1)
    X = rays * depth[..., None]
    dx = np.zeros_like(X)
    dy = np.zeros_like(X)
    dx[:, 1:-1] = X[:, 2:] - X[:, :-2]
    dy[1:-1] = X[2:] - X[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = (norm[..., 0] > 0) & (depth > 0)
    ok[:, 1:-1] &= (depth[:, 2:] > 0) & (depth[:, :-2] > 0)
    ok[1:-1] &= (depth[2:] > 0) & (depth[:-2] > 0)
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-30), 0.0)
    flip = np.sum(n * rays, axis=-1) > 0
    n[flip] *= -1.0
    return n.astype(np.float32)
