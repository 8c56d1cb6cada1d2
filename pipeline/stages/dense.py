"""Dense point clouds on the CPU: depth maps by PatchMatch stereo in numba, fused by COLMAP.

For every registered photo of a pycolmap ``Reconstruction`` (the SfM frame):

1. the model is undistorted into a COLMAP dense workspace (``pycolmap.undistort_images``:
   ``images/``, ``sparse/``, ``stereo/``);
2. its source views are chosen from the sparse model (:func:`select_sources`): photos sharing
   its 3D points, each shared point scored by the triangulation angle (nothing below
   ``MIN_SOURCE_ANGLE_DEG``, full weight from ``GOOD_SOURCE_ANGLE_DEG``) and the ratio of the
   distances to it (a photo seeing the point from twice as far counts a quarter), then taken
   greedily so that a second photo on the same side counts less (a forward walk needs the
   photos behind it for the near ground and those ahead for the far facades).  They are
   written to ``stereo/patch-match.cfg`` as COLMAP reads them;
3. a depth and a normal map at ``max_image_size`` by PatchMatch stereo (Bleyer et al. 2011;
   red-black checkerboard propagation over eight neighbouring regions and random refinement
   as in Gipuma / ACMH): each pixel holds a plane, scored per source view by 1 - NCC of a
   window and its homography image, averaged over the best ``top_k`` views that see the plane
   from the front (incidence below ``MAX_INCIDENCE_DEG``) at a usable triangulation angle
   and scale.  The depth range of a photo comes from the sparse points it sees.  The search
   runs coarse to fine (random planes at half size, then the upsampled planes at full size);
   the ``high`` preset adds a geometric pass as COLMAP's: PatchMatch again with each view's
   forward-backward reprojection error through the source's depth map added to its cost, so
   that the maps agree.
   Pixels whose plane stays poor (cost above ``max_cost``), whose window has no texture, or
   that lie within ``TEXTURELESS_MARGIN`` windows of the sky are left empty.  The maps go to
   ``stereo/depth_maps`` and ``stereo/normal_maps`` as ``NAME.geometric.bin`` (with the
   geometric pass its inputs as ``NAME.photometric.bin``);
4. the maps are fused by ``pycolmap.stereo_fusion`` (``stereo/fusion.cfg``): COLMAP's
   consistency filter merges the pixels of different photos that agree in depth
   (``max_depth_error``), reprojection (``max_reproj_error_px``) and normal
   (``max_normal_error_deg``); points that fewer than ``min_consistent_views`` photos support,
   or whose photos' rays meet at less than ``min_triangulation_deg``, are dropped (from
   ``fused.ply.vis``).  Colours come from the photos.

One photo is processed at a time (its sources are read again through a small cache of
prepared photos; the geometric pass reads the sources' maps back from the workspace), so the
depth maps' peak memory does not grow with the number of photos (walk: 289 MB for 10 photos,
293 MB for 30); the fusion runs on COLMAP's cached workspace, bounded by ``FUSION_CACHE_GB``,
and grows only with the fused points (about 1 KB each inside pycolmap's fusion).  The
kernels draw their random numbers from a hash of (seed, pass, pixel), so a depth map is the
same whatever the number of threads.  With CUDA
(``pycolmap.has_cuda``, e.g. ``pycolmap-cuda12``) the depth maps come from
``pycolmap.patch_match_stereo`` instead, with the same source views.

Why PatchMatch (measured on the rendered walk, ``benchmarks/bench_dense.py``, BENCHMARKS.md):
OpenCV's StereoSGBM needs rectified pairs, and a walk's photos look along their baselines (the
epipole lies inside the image for every chosen pair of the walk), where planar rectification
does not exist; a fronto-parallel plane sweep (96 planes) with the same cost, views and fusion
took 4.7x PatchMatch's time (both without the geometric pass: 182 s against 39 s) for 44 % of
its points and 36 % of its completeness (the ground, which a walking camera sees at 50-80
degrees incidence, is not fronto-parallel).

Pixel convention: pixel (row, col) of a depth map is the point (x, y) = (col, row) of the
camera scaled to the map's size, which is how COLMAP's fusion reads it; photos are resampled
to that grid before matching.  ``pycolmap.NormalMap.from_array`` is not used: in 4.2.1 it
copies the (H, W, 3) array's interleaved bytes into COLMAP's planar layout
(:func:`write_normal_map`).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from pipeline.cache import StageCache, tree_digest
from pipeline.cache import key as cache_key
from pipeline.errors import FusemapError
from pipeline.progress import progress as report_progress

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: bump when the depth maps or the fused cloud change for the same inputs and options
DENSE_VERSION = 1
#: source views: shared points seen at less than this triangulation angle do not count
MIN_SOURCE_ANGLE_DEG = 1.0
#: ... and from this angle a shared point counts fully
GOOD_SOURCE_ANGLE_DEG = 5.0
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
#: the photo's depth range: the sparse points' 1st and 99th depth percentiles, widened by these
DEPTH_RANGE_WIDEN = (0.6, 1.5)
#: pixels this many window radii from a textureless one (sky, fog) are dropped
TEXTURELESS_MARGIN = 2.0
#: a pixel needs at least this many usable source views
MIN_VALID_VIEWS = 2
#: the geometric pass: cost weight per pixel of reprojection error, and its cap (COLMAP's
#: geom_consistency_regularizer and geom_consistency_max_cost)
GEOM_WEIGHT = 0.3
GEOM_MAX_PX = 3.0
#: COLMAP's fusion: each photo's pixels are checked against its this many most overlapping
#: photos, and the workspace holds at most this many GB of maps and photos (a working set of
#: ~25 photos at 480 px; memory then grows only with the fused points)
FUSION_CHECK_IMAGES = 12
FUSION_CACHE_GB = 0.1
#: the undistorted workspace photos' longest side, in depth-map sizes
UNDISTORT_SIZE_FACTOR = 2
#: prepared photos (grey, on the map's grid) kept for the next photos' sources
IMAGE_CACHE = 12


class DenseFailed(FusemapError):
    """No dense cloud: the model has too few photos or points."""


# ----------------------------------------------------------------------------------- options
#: quality presets: the depth maps' longest side (px); source views per photo and how many of
#: them (the best) a pixel's cost averages; PatchMatch iterations at half that size, at full
#: size, and in the geometric pass (0: none; on the walk it adds ~25 % to the time for a 9 %
#: lower median error and 1 point more completeness); the window (radius and step, px on the
#: map); the largest matching cost kept (1 - NCC, plus in the geometric pass the weight of
#: max_geom_error_px)
PRESETS: dict[str, dict[str, Any]] = {
    "fast": {"max_image_size": 320, "source_views": 3, "top_k": 2, "coarse_iterations": 2,
             "fine_iterations": 1, "geom_iterations": 0, "window_radius": 4, "window_step": 2,
             "max_cost": 0.4, "max_geom_error_px": 1.0},
    "default": {"max_image_size": 480, "source_views": 3, "top_k": 2, "coarse_iterations": 2,
                "fine_iterations": 1, "geom_iterations": 0, "window_radius": 4,
                "window_step": 2, "max_cost": 0.4, "max_geom_error_px": 1.0},
    "high": {"max_image_size": 640, "source_views": 5, "top_k": 3, "coarse_iterations": 3,
             "fine_iterations": 2, "geom_iterations": 2, "window_radius": 4, "window_step": 2,
             "max_cost": 0.4, "max_geom_error_px": 1.0},
}
QUALITIES = tuple(PRESETS)


@dataclass
class DenseOptions:
    """``[dense]`` in fusemap.toml."""

    enabled: bool = True  # compute the dense cloud (cloud.ply/.las); False: the sparse points
    quality: str = "default"  # fast | default | high (see PRESETS)
    max_image_size: int = 0  # longest side of the depth maps, px; 0: the preset's
    source_views: int = 0  # source photos per photo; 0: the preset's
    min_consistent_views: int = 2  # photos whose pixels must agree on a point
    max_reproj_error_px: float = 0.7  # fusion: reprojection error between agreeing pixels, px
    max_depth_error: float = 0.02  # fusion: relative depth difference between agreeing pixels
    max_normal_error_deg: float = 25.0  # fusion: normal difference between agreeing pixels
    # fused points whose photos' rays meet at less than this are dropped (poorly triangulated)
    min_triangulation_deg: float = 4.0
    threads: int = 2  # numba threads (and COLMAP's)
    seed: int = 0  # PatchMatch random seed
    gpu: bool = True  # with CUDA: pycolmap.patch_match_stereo instead of the CPU kernels

    def resolved(self) -> dict[str, Any]:
        """The preset with this object's explicit values over it."""
        if self.quality not in PRESETS:
            raise FusemapError(f"[dense] quality = {self.quality!r}: use one of "
                               f"{', '.join(QUALITIES)}")
        p = dict(PRESETS[self.quality])
        if self.max_image_size > 0:
            p["max_image_size"] = int(self.max_image_size)
        if self.source_views > 0:
            p["source_views"] = int(self.source_views)
        p["top_k"] = min(p["top_k"], p["source_views"])
        return p


@dataclass
class DenseResult:
    """The fused cloud in the SfM frame, and how it was made."""

    points_xyz: NDArray[np.float64]  # (n, 3) SfM frame
    points_rgb: NDArray[np.uint8]  # (n, 3)
    points_normal: NDArray[np.float32]  # (n, 3) unit normals, SfM frame
    method: str
    photos: int  # photos with a depth map
    depth_map_size: tuple[int, int]  # (width, height) of the first photo's map
    valid_pixels: dict[str, int] = field(default_factory=dict)  # per photo: pixels kept
    sources: dict[str, list[str]] = field(default_factory=dict)  # per photo: its source views
    timings_s: dict[str, float] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {"points": int(len(self.points_xyz)), "method": self.method,
                "photos": self.photos, "depth_map_size": list(self.depth_map_size),
                "settings": self.settings}


# ------------------------------------------------------------------------------ random numbers
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)
_STAR = np.uint64(0x2545F4914F6CDD1D)


@njit(cache=True, fastmath=True, inline="always")
def _mix64(x):
    """splitmix64's finaliser (uint64 -> uint64)."""
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


@njit(cache=True, fastmath=True, inline="always")
def _seed(seed, a, b, c):
    """A generator state from the seed, the pass and the pixel."""
    x = _mix64(np.uint64(seed) * _GOLD + np.uint64(a))
    x = _mix64(x ^ (np.uint64(b) * _GOLD))
    return _mix64(x ^ (np.uint64(c) * _M1)) | np.uint64(1)


@njit(cache=True, fastmath=True, inline="always")
def _next(state):
    """xorshift64*: (new state, a number in [0, 1))."""
    x = state
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    out = (x * _STAR) >> np.uint64(11)
    return x, np.float64(out) * (1.0 / 9007199254740992.0)


# ------------------------------------------------------------------------------ the kernels
#: the kernels' parameters, packed in one float array
(P_MIN_TRI_COS, P_MAX_TRI_COS, P_MIN_INCIDENCE_COS, P_TOP_K, P_MIN_VALID, P_INV_LO,
 P_INV_HI, P_RADIUS, P_STEP, P_MIN_AREA, P_MIN_VAR, P_GEOM_WEIGHT, P_GEOM_MAX_PX) = range(13)
N_PARAMS = 13
#: each source view's geometry, packed in one row: A = K_s R K^-1 (9), b = K_s t (3) map the
#: photo's camera into the source's pixels (X_s = R X + t); the source centre in the photo's
#: axes (3); B = K R^T K_s^-1 (9) and e = K R^T t (3) map back; the source map's height, width
G_A, G_B, G_C, G_BACK, G_E, G_H, G_W = 0, 9, 12, 15, 24, 27, 28
N_GEO = 29


@njit(cache=True, fastmath=True)
def _hypothesis_cost(ref, ref_mean, ref_std, srcs, src_depth, geo, kinv, r, c, d, nx, ny, nz,
                     prm, costs):
    """Matching cost of the plane through depth ``d`` at pixel (r, c) with normal n (the
    photo's camera axes): per source view 1 - NCC of the window and its homography image, plus,
    with a geometric weight w > 0, w * min(e, e_max) for the forward-backward reprojection
    error e (px) through the source's depth map; 2 for a view that cannot see the patch
    (outside, behind, back-facing, grazing, too small or large a triangulation angle, squeezed,
    no texture).  Returns the mean of the best ``top_k`` usable views (2 if fewer than
    ``min_valid`` are usable); ``costs`` is left holding them sorted."""
    min_cos = prm[P_MIN_TRI_COS]
    max_cos = prm[P_MAX_TRI_COS]
    min_incidence_cos = prm[P_MIN_INCIDENCE_COS]
    top_k = int(prm[P_TOP_K])
    min_valid = int(prm[P_MIN_VALID])
    min_area = prm[P_MIN_AREA]
    min_var = prm[P_MIN_VAR]
    geom_w = prm[P_GEOM_WEIGHT]
    geom_max = prm[P_GEOM_MAX_PX]
    rad = int(prm[P_RADIUS])
    step = int(prm[P_STEP])
    n_side = rad // step * 2 + 1
    n_win = n_side * n_side
    qx = kinv[0, 0] * c + kinv[0, 1] * r + kinv[0, 2]
    qy = kinv[1, 0] * c + kinv[1, 1] * r + kinv[1, 2]
    X0 = d * qx
    X1 = d * qy
    X2 = d
    rho = nx * X0 + ny * X1 + nz * X2  # the plane: n . X = rho
    dist_ref = math.sqrt(X0 * X0 + X1 * X1 + X2 * X2)
    if rho >= -min_incidence_cos * dist_ref:  # back-facing, or seen at a grazing angle
        return 2.0
    # the homography of source s is H = A + b m^T, with m = K^-T n / rho
    m0 = (kinv[0, 0] * nx + kinv[1, 0] * ny) / rho
    m1 = (kinv[0, 1] * nx + kinv[1, 1] * ny) / rho
    m2 = (kinv[0, 2] * nx + kinv[1, 2] * ny + nz) / rho
    n_src = srcs.shape[0]
    a_mean = ref_mean[r, c]
    a_std = ref_std[r, c]
    for s in range(n_src):
        costs[s] = 2.0
        g = geo[s]
        v0 = X0 - g[G_C]
        v1 = X1 - g[G_C + 1]
        v2 = X2 - g[G_C + 2]
        dist_src = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if nx * v0 + ny * v1 + nz * v2 >= -min_incidence_cos * dist_src:
            continue
        cos_tri = (X0 * v0 + X1 * v1 + X2 * v2) / (dist_ref * dist_src)
        if cos_tri > min_cos or cos_tri < max_cos:
            continue
        h00 = g[0] + g[G_B] * m0
        h01 = g[1] + g[G_B] * m1
        h02 = g[2] + g[G_B] * m2
        h10 = g[3] + g[G_B + 1] * m0
        h11 = g[4] + g[G_B + 1] * m1
        h12 = g[5] + g[G_B + 1] * m2
        h20 = g[6] + g[G_B + 2] * m0
        h21 = g[7] + g[G_B + 2] * m1
        h22 = g[8] + g[G_B + 2] * m2
        hgt = int(g[G_H])
        wid = int(g[G_W])
        # the window's corners inside the source (the map is projective and the whole window
        # in front, so then all of it is), and its footprint there
        ok = True
        area = 0.0
        pu = 0.0
        pv = 0.0
        fu0 = 0.0
        fv0 = 0.0
        for corner in range(4):  # (-,-), (+,-), (+,+), (-,+)
            x = c + rad if corner == 1 or corner == 2 else c - rad
            y = r + rad if corner >= 2 else r - rad
            hz = h20 * x + h21 * y + h22
            if hz <= 1e-9:
                ok = False
                break
            u = (h00 * x + h01 * y + h02) / hz
            v = (h10 * x + h11 * y + h12) / hz
            if u < 0.0 or v < 0.0 or u > wid - 1.001 or v > hgt - 1.001:
                ok = False
                break
            if corner == 0:
                fu0 = u
                fv0 = v
            else:
                area += pu * v - u * pv
            pu = u
            pv = v
        if not ok:
            continue
        # a window squeezed or stretched beyond max_scale^2 compares detail with blur
        area = 0.5 * abs(area + pu * fv0 - fu0 * pv)
        ratio = area / (4.0 * rad * rad)
        if ratio < min_area or ratio > 1.0 / min_area:
            continue
        sb = 0.0
        sbb = 0.0
        sab = 0.0
        for dy in range(-rad, rad + 1, step):
            y = r + dy
            x0 = c - rad
            ax = h00 * x0 + h01 * y + h02
            ay = h10 * x0 + h11 * y + h12
            az = h20 * x0 + h21 * y + h22
            for dx in range(0, 2 * rad + 1, step):
                iz = 1.0 / (az + h20 * dx)
                u = (ax + h00 * dx) * iz
                v = (ay + h10 * dx) * iz
                j = int(u)
                i = int(v)
                fu = u - j
                fv = v - i
                p00 = srcs[s, i, j]
                p01 = srcs[s, i, j + 1]
                p10 = srcs[s, i + 1, j]
                p11 = srcs[s, i + 1, j + 1]
                top = p00 + fu * (p01 - p00)
                val = top + fv * (p10 + fu * (p11 - p10) - top)
                sb += val
                sbb += val * val
                sab += val * ref[y, x0 + dx]
        mb = sb / n_win
        vb = sbb / n_win - mb * mb
        if vb <= min_var:  # no texture in the source's window either
            continue
        cst = 1.0 - (sab / n_win - a_mean * mb) / (a_std * math.sqrt(vb))
        if geom_w > 0.0:
            # forward-backward: the point into the source, the source's depth there, back
            # K_s (R X + t) = d A (c, r, 1) + b
            px = d * (g[0] * c + g[1] * r + g[2]) + g[G_B]
            py = d * (g[3] * c + g[4] * r + g[5]) + g[G_B + 1]
            pz = d * (g[6] * c + g[7] * r + g[8]) + g[G_B + 2]
            err = geom_max
            if pz > 1e-9:
                j = int(px / pz + 0.5)
                i = int(py / pz + 0.5)
                if 0 <= i < hgt and 0 <= j < wid:
                    ds = src_depth[s, i, j]
                    if ds > 0.0:
                        k = ds / pz  # the source's own point on the same source ray
                        bx = g[G_BACK] * px + g[G_BACK + 1] * py + g[G_BACK + 2] * pz
                        by = g[G_BACK + 3] * px + g[G_BACK + 4] * py + g[G_BACK + 5] * pz
                        bz = g[G_BACK + 6] * px + g[G_BACK + 7] * py + g[G_BACK + 8] * pz
                        qx2 = k * bx - g[G_E]
                        qy2 = k * by - g[G_E + 1]
                        qz2 = k * bz - g[G_E + 2]
                        if qz2 > 1e-9:
                            eu = qx2 / qz2 - c
                            ev = qy2 / qz2 - r
                            err = min(math.sqrt(eu * eu + ev * ev), geom_max)
            cst += geom_w * err
        costs[s] = min(cst, 1.999)
    # the mean of the best top_k usable views (insertion sort of a handful)
    n_valid = 0
    for i in range(n_src):
        v = costs[i]
        if v < 2.0:
            n_valid += 1
        j = i - 1
        while j >= 0 and costs[j] > v:
            costs[j + 1] = costs[j]
            j -= 1
        costs[j + 1] = v
    if n_valid < min_valid or n_valid == 0:
        return 2.0
    k = min(top_k, n_valid)
    total = 0.0
    for i in range(k):
        total += costs[i]
    return total / k


@njit(cache=True, fastmath=True)
def _window_stats(ref, rad, step, min_std):
    """Mean and standard deviation of the window (every ``step``-th pixel within ``rad``) at
    every pixel; std 0 where the window leaves the image or its texture is too weak to
    match."""
    h, w = ref.shape
    mean = np.zeros((h, w), dtype=np.float32)
    std = np.zeros((h, w), dtype=np.float32)
    n_side = rad // step * 2 + 1
    n = n_side * n_side
    for r in range(rad, h - rad):
        for c in range(rad, w - rad):
            s = 0.0
            ss = 0.0
            for dy in range(-rad, rad + 1, step):
                for dx in range(-rad, rad + 1, step):
                    v = ref[r + dy, c + dx]
                    s += v
                    ss += v * v
            m = s / n
            var = ss / n - m * m
            if var > min_std * min_std:
                mean[r, c] = m
                std[r, c] = math.sqrt(var)
    return mean, std


@njit(cache=True, fastmath=True, inline="always")
def _random_normal(state, qx, qy):
    """A random unit normal facing the camera (n . ray < 0; the ray is (qx, qy, 1))."""
    state, a = _next(state)
    state, b = _next(state)
    z = 2.0 * a - 1.0
    t = 2.0 * math.pi * b
    s = math.sqrt(max(0.0, 1.0 - z * z))
    nx = s * math.cos(t)
    ny = s * math.sin(t)
    nz = z
    if nx * qx + ny * qy + nz > 0.0:
        nx, ny, nz = -nx, -ny, -nz
    return state, nx, ny, nz


@njit(cache=True, fastmath=True, inline="always")
def _perturb_normal(state, nx, ny, nz, sigma, qx, qy):
    """The normal moved by up to ``sigma`` on each axis (kept if that would face away)."""
    state, a = _next(state)
    state, b = _next(state)
    state, e = _next(state)
    px = nx + sigma * (2.0 * a - 1.0)
    py = ny + sigma * (2.0 * b - 1.0)
    pz = nz + sigma * (2.0 * e - 1.0)
    norm = math.sqrt(px * px + py * py + pz * pz)
    px /= norm
    py /= norm
    pz /= norm
    if px * qx + py * qy + pz > 0.0:
        return state, nx, ny, nz
    return state, px, py, pz


@njit(cache=True, fastmath=True, parallel=True)
def _init(depth, normal, cost, ref, ref_mean, ref_std, srcs, src_depth, geo, kinv, prm, seed):
    """The planes' costs, after a random plane (inverse depth uniform in the range, normal
    facing the camera) for each pixel whose depth is 0 on entry; pixels that are not matched
    get depth 0 and cost 2."""
    h, w = ref.shape
    inv_lo = prm[P_INV_LO]
    inv_hi = prm[P_INV_HI]
    for r in prange(h):
        costs = np.empty(srcs.shape[0])
        for c in range(w):
            if ref_std[r, c] <= 0.0:
                cost[r, c] = 2.0
                depth[r, c] = 0.0
                continue
            d = depth[r, c]
            nx = normal[r, c, 0]
            ny = normal[r, c, 1]
            nz = normal[r, c, 2]
            if d <= 0.0:
                state = _seed(seed, 0, r, c)
                state, u = _next(state)
                d = 1.0 / (inv_lo + u * (inv_hi - inv_lo))
                qx = kinv[0, 0] * c + kinv[0, 1] * r + kinv[0, 2]
                qy = kinv[1, 0] * c + kinv[1, 1] * r + kinv[1, 2]
                state, nx, ny, nz = _random_normal(state, qx, qy)
                depth[r, c] = d
                normal[r, c, 0] = nx
                normal[r, c, 1] = ny
                normal[r, c, 2] = nz
            cost[r, c] = _hypothesis_cost(ref, ref_mean, ref_std, srcs, src_depth, geo, kinv,
                                          r, c, d, nx, ny, nz, prm, costs)


def _regions() -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Propagation: 8 regions (up, right, down, left; near and far), each a list of offsets
    (dr, dc) of the other checkerboard colour (odd |dr| + |dc|): the near ones a V of 7
    pixels, the far ones every other pixel from 7 to 25 px along the axis."""
    near = [(-1, 0), (-2, -1), (-2, 1), (-3, 0), (-4, -1), (-4, 1), (-5, 0)]
    far = [(-k, 0) for k in range(7, 26, 2)]
    groups = []
    for group in (near, far):  # the 4 near regions first
        for rot in range(4):
            pts = []
            for dr, dc in group:
                for _ in range(rot):
                    dr, dc = dc, -dr
                pts.append((dr, dc))
            groups.append(pts)
    n = max(len(g) for g in groups)
    arr = np.zeros((len(groups), n, 2), dtype=np.int64)
    cnt = np.zeros(len(groups), dtype=np.int64)
    for i, g in enumerate(groups):
        arr[i, :len(g)] = g
        cnt[i] = len(g)
    return arr, cnt


REGIONS, REGION_COUNTS = _regions()


@njit(cache=True, fastmath=True, parallel=True)
def _sweep(colour, it, depth, normal, cost, ref, ref_mean, ref_std, srcs, src_depth, geo, kinv,
           prm, regions, region_counts, n_reg, seed, depth_sigma, normal_sigma, first_trial):
    """One half-sweep of PatchMatch over the pixels of one checkerboard colour: each pixel
    tries the cheapest plane of each of the 8 neighbouring regions (by their current cost),
    (the first ``n_reg``: 4 are the near ones), then random and perturbed planes of its own
    (trials ``first_trial`` to 4: a random plane, a
    random depth, a perturbed normal, a perturbed depth, both perturbed), and keeps the
    cheapest.  The pixels of one colour read only pixels of the other, so the rows run in
    parallel without races."""
    h, w = ref.shape
    inv_lo = prm[P_INV_LO]
    inv_hi = prm[P_INV_HI]
    for r in prange(h):
        costs = np.empty(srcs.shape[0])
        for c in range((r + colour) % 2, w, 2):
            if ref_std[r, c] <= 0.0:
                continue
            best = cost[r, c]
            bd = depth[r, c]
            bx = normal[r, c, 0]
            by = normal[r, c, 1]
            bz = normal[r, c, 2]
            px = kinv[0, 0] * c + kinv[0, 1] * r + kinv[0, 2]
            py = kinv[1, 0] * c + kinv[1, 1] * r + kinv[1, 2]
            for g in range(n_reg):
                cand = 2.0
                cr = -1
                cc = -1
                for k in range(region_counts[g]):
                    rr = r + regions[g, k, 0]
                    kk = c + regions[g, k, 1]
                    if rr < 0 or rr >= h or kk < 0 or kk >= w:
                        continue
                    if cost[rr, kk] < cand:
                        cand = cost[rr, kk]
                        cr = rr
                        cc = kk
                if cr < 0:
                    continue
                # the neighbour's plane, met by this pixel's ray
                nx = normal[cr, cc, 0]
                ny = normal[cr, cc, 1]
                nz = normal[cr, cc, 2]
                qx = kinv[0, 0] * cc + kinv[0, 1] * cr + kinv[0, 2]
                qy = kinv[1, 0] * cc + kinv[1, 1] * cr + kinv[1, 2]
                rho = depth[cr, cc] * (nx * qx + ny * qy + nz)
                den = nx * px + ny * py + nz
                if den >= -1e-9:
                    continue
                d = rho / den
                if d <= 0.0 or 1.0 / d < inv_lo or 1.0 / d > inv_hi:
                    continue
                if abs(d - bd) < 1e-4 * bd and nx * bx + ny * by + nz * bz > 0.99999:
                    continue  # the plane this pixel holds already
                cst = _hypothesis_cost(ref, ref_mean, ref_std, srcs, src_depth, geo, kinv, r,
                                       c, d, nx, ny, nz, prm, costs)
                if cst < best:
                    best = cst
                    bd = d
                    bx = nx
                    by = ny
                    bz = nz
            # refinement: random and perturbed planes
            state = _seed(seed, 1 + 2 * it + colour, r, c)
            for trial in range(first_trial, 5):
                state, u = _next(state)
                if trial == 0:  # a random plane
                    d = 1.0 / (inv_lo + u * (inv_hi - inv_lo))
                    state, nx, ny, nz = _random_normal(state, px, py)
                elif trial == 1:  # a random depth, the same normal
                    d = 1.0 / (inv_lo + u * (inv_hi - inv_lo))
                    nx, ny, nz = bx, by, bz
                elif trial == 2:  # the same depth, a perturbed normal
                    d = bd
                    state, nx, ny, nz = _perturb_normal(state, bx, by, bz, normal_sigma, px, py)
                elif trial == 3:  # a perturbed depth, the same normal
                    d = bd * (1.0 + depth_sigma * (2.0 * u - 1.0))
                    nx, ny, nz = bx, by, bz
                else:  # both perturbed
                    d = bd * (1.0 + depth_sigma * (2.0 * u - 1.0))
                    state, nx, ny, nz = _perturb_normal(state, bx, by, bz, normal_sigma, px, py)
                if d <= 0.0 or 1.0 / d < inv_lo or 1.0 / d > inv_hi:
                    continue
                cst = _hypothesis_cost(ref, ref_mean, ref_std, srcs, src_depth, geo, kinv, r,
                                       c, d, nx, ny, nz, prm, costs)
                if cst < best:
                    best = cst
                    bd = d
                    bx = nx
                    by = ny
                    bz = nz
            cost[r, c] = best
            depth[r, c] = bd
            normal[r, c, 0] = bx
            normal[r, c, 1] = by
            normal[r, c, 2] = bz


@njit(cache=True, fastmath=True, parallel=True)
def _plane_sweep(depth, normal, cost, ref, ref_mean, ref_std, srcs, src_depth, geo, kinv, prm,
                 n_depths):
    """The fronto-parallel plane sweep (for comparison): ``n_depths`` planes uniform in inverse
    depth, each pixel keeps the cheapest and refines it by a parabola through its neighbours'
    costs; the normal is the ray's (the maps' normals are then taken from the depth map)."""
    h, w = ref.shape
    inv_lo = prm[P_INV_LO]
    inv_hi = prm[P_INV_HI]
    for r in prange(h):
        costs = np.empty(srcs.shape[0])
        curve = np.empty(n_depths)
        for c in range(w):
            depth[r, c] = 0.0
            cost[r, c] = 2.0
            if ref_std[r, c] <= 0.0:
                continue
            qx = kinv[0, 0] * c + kinv[0, 1] * r + kinv[0, 2]
            qy = kinv[1, 0] * c + kinv[1, 1] * r + kinv[1, 2]
            qn = math.sqrt(qx * qx + qy * qy + 1.0)
            nx = -qx / qn
            ny = -qy / qn
            nz = -1.0 / qn
            best = 0
            for k in range(n_depths):
                inv = inv_lo + (inv_hi - inv_lo) * (k + 0.5) / n_depths
                curve[k] = _hypothesis_cost(ref, ref_mean, ref_std, srcs, src_depth, geo, kinv,
                                            r, c, 1.0 / inv, nx, ny, nz, prm, costs)
                if curve[k] < curve[best]:
                    best = k
            off = 0.0
            if 0 < best < n_depths - 1:
                a = curve[best - 1]
                b = curve[best]
                e = curve[best + 1]
                den = a - 2.0 * b + e
                if den > 1e-12:
                    off = 0.5 * (a - e) / den
            inv = inv_lo + (inv_hi - inv_lo) * (best + 0.5 + off) / n_depths
            depth[r, c] = 1.0 / inv
            cost[r, c] = curve[best]
            normal[r, c, 0] = nx
            normal[r, c, 1] = ny
            normal[r, c, 2] = nz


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


# ------------------------------------------------------------------------------ file formats
def write_normal_map(path: Path, normals: NDArray) -> None:
    """A COLMAP normal map file: ``W&H&3&`` then float32 little-endian, one channel after the
    other (COLMAP's ``Mat`` stores slice by slice).  Written here and not through
    ``pycolmap.NormalMap.from_array``, which in pycolmap 4.2.1 copies the (H, W, 3) array's
    interleaved bytes into that planar layout (the fusion then reads scrambled normals and
    finds almost no consistent pixels)."""
    n = np.asarray(normals, dtype="<f4")
    h, w, _ = n.shape
    with open(path, "wb") as f:
        f.write(f"{w}&{h}&3&".encode())
        f.write(np.ascontiguousarray(n.transpose(2, 0, 1)).tobytes())


def write_depth_map(path: Path, depth: NDArray) -> None:
    """A COLMAP depth map file through ``pycolmap.DepthMap`` (0 = no depth)."""
    import pycolmap

    d = np.ascontiguousarray(depth, dtype=np.float32)
    ok = d[d > 0]
    lo, hi = (float(ok.min()), float(ok.max())) if ok.size else (0.0, 1.0)
    pycolmap.DepthMap.from_array(d, lo, hi).write(str(path))


def read_mat(path: Path) -> NDArray[np.float32]:
    """A COLMAP depth or normal map file as (H, W) or (H, W, C)."""
    data = Path(path).read_bytes()
    head = 0
    for _ in range(3):
        head = data.index(b"&", head) + 1
    w, h, ch = (int(v) for v in data[:head - 1].split(b"&"))
    arr = np.frombuffer(data, dtype="<f4", offset=head, count=w * h * ch)
    arr = arr.reshape(ch, h, w).transpose(1, 2, 0)
    return arr[..., 0].copy() if ch == 1 else arr.copy()


def read_fused_ply(path: Path) -> tuple[NDArray, NDArray, NDArray]:
    """COLMAP's fused.ply (binary little-endian: x y z nx ny nz float, red green blue uchar)."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    n = 0
    props: list[tuple[str, str]] = []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["property"]:
            props.append((parts[2], {"float": "<f4", "double": "<f8", "uchar": "u1",
                                     "int": "<i4"}[parts[1]]))
    if "binary_little_endian" not in raw[:end].decode("ascii"):
        raise DenseFailed(f"{path}: expected a binary little-endian PLY")
    arr = np.frombuffer(raw, dtype=np.dtype(props), count=n, offset=end)
    xyz = np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(np.float64)
    nrm = np.column_stack([arr["nx"], arr["ny"], arr["nz"]]).astype(np.float32) \
        if arr.dtype.names and "nx" in arr.dtype.names else np.zeros((n, 3), np.float32)
    rgb = np.column_stack([arr["red"], arr["green"], arr["blue"]]).astype(np.uint8)
    return xyz, rgb, nrm


# ------------------------------------------------------------------------- views and images
@dataclass
class _View:
    """A registered, undistorted photo: intrinsics (full size), pose, sparse depths."""

    name: str
    image_id: int
    K: NDArray[np.float64]
    width: int
    height: int
    R: NDArray[np.float64]  # cam_from_world rotation
    t: NDArray[np.float64]
    centre: NDArray[np.float64]
    point_ids: NDArray[np.int64]


def _views(rec) -> dict[int, _View]:
    out = {}
    for iid, im in rec.images.items():
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        cfw = im.cam_from_world()
        ids = np.array([p.point3D_id for p in im.points2D if p.has_point3D()], dtype=np.int64)
        out[iid] = _View(im.name, iid, np.asarray(cam.calibration_matrix(), dtype=float),
                         int(cam.width), int(cam.height),
                         np.asarray(cfw.rotation.matrix(), dtype=float),
                         np.asarray(cfw.translation, dtype=float),
                         np.asarray(im.projection_center(), dtype=float), ids)
    return out


def select_sources(views: dict[int, _View], points: dict[int, NDArray], ref: int, n: int
                   ) -> list[int]:
    """Up to ``n`` source views of photo ``ref`` by co-visibility: each shared sparse point
    adds min(angle / GOOD_SOURCE_ANGLE_DEG, 1)^2 x min(ratio, 1 / ratio)^2 (triangulation angle,
    ratio of the two distances to the point; nothing below MIN_SOURCE_ANGLE_DEG), then the
    views are taken greedily, each candidate's score scaled by (3 - cos) / 4 of the smallest
    angle between its baseline and those already taken (a second photo on the same side
    counts half)."""
    v0 = views[ref]
    ids = v0.point_ids
    if not len(ids):
        return []
    ids = np.unique(ids)
    X = np.array([points[i] for i in ids])
    a = X - v0.centre
    la = np.linalg.norm(a, axis=1)
    score: dict[int, float] = {}
    lo = math.radians(MIN_SOURCE_ANGLE_DEG)
    for j, vj in views.items():
        if j == ref:
            continue
        _, m, _ = np.intersect1d(ids, vj.point_ids, assume_unique=False, return_indices=True)
        if not len(m):
            continue
        b = X[m] - vj.centre
        lb = np.linalg.norm(b, axis=1)
        cosang = np.clip(np.sum(a[m] * b, axis=1) / np.maximum(la[m] * lb, 1e-30), -1.0, 1.0)
        ang = np.arccos(cosang)
        w = np.minimum(ang / math.radians(GOOD_SOURCE_ANGLE_DEG), 1.0) ** 2
        ratio = lb / np.maximum(la[m], 1e-30)
        w *= np.minimum(ratio, 1.0 / np.maximum(ratio, 1e-30)) ** 2
        w[ang < lo] = 0.0
        total = float(w.sum())
        if total > 0:
            score[j] = total
    dirs = {}
    for j in score:
        d = views[j].centre - v0.centre
        dirs[j] = d / max(float(np.linalg.norm(d)), 1e-30)
    chosen: list[int] = []
    while len(chosen) < min(n, len(score)):
        best, best_v = -1, -1.0
        for j in sorted(score):
            if j in chosen:
                continue
            sim = max((float(dirs[j] @ dirs[k]) for k in chosen), default=-1.0)
            v = score[j] * (3.0 - sim) / 4.0
            if v > best_v:
                best, best_v = j, v
        chosen.append(best)
    return chosen


def _map_size(view: _View, max_size: int) -> tuple[int, int]:
    s = min(1.0, max_size / max(view.width, view.height))
    return max(8, int(round(view.width * s))), max(8, int(round(view.height * s)))


def _scaled_K(view: _View, size: tuple[int, int]) -> NDArray[np.float64]:
    K = view.K.copy()
    K[0] *= size[0] / view.width
    K[1] *= size[1] / view.height
    return K


def _grey_on_grid(path: Path, view: _View, size: tuple[int, int]) -> NDArray[np.float32]:
    """The photo in grey levels 0..1 on the depth map's grid: element (i, j) is the image at
    the point (j, i) of the scaled camera (COLMAP's continuous coordinates, whose pixel centres
    are at +0.5), low-passed before it is shrunk."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DenseFailed(f"{path}: cannot read the undistorted photo")
    img = img.astype(np.float32) * np.float32(1.0 / 255.0)
    sx, sy = size[0] / img.shape[1], size[1] / img.shape[0]
    if sx < 1.0 or sy < 1.0:
        sig = 0.5 * math.sqrt(max(1.0 / min(sx, sy) ** 2 - 1.0, 0.0))
        img = cv2.GaussianBlur(img, (0, 0), sig)
    M = np.array([[1.0 / sx, 0.0, -0.5], [0.0, 1.0 / sy, -0.5]])
    return np.asarray(cv2.warpAffine(img, M, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_REPLICATE), dtype=np.float32)


class _ImageCache:
    """Prepared photos, the most recent ``size`` kept (bounded memory)."""

    def __init__(self, folder: Path, size: int) -> None:
        self.folder = folder
        self.size = size
        self.items: OrderedDict[tuple[str, tuple[int, int]], NDArray[np.float32]] = \
            OrderedDict()

    def get(self, view: _View, size: tuple[int, int]) -> NDArray[np.float32]:
        k = (view.name, size)
        if k in self.items:
            self.items.move_to_end(k)
            return self.items[k]
        img = _grey_on_grid(self.folder / view.name, view, size)
        self.items[k] = img
        while len(self.items) > self.size:
            self.items.popitem(last=False)
        return img


def depth_range(view: _View, points: dict[int, NDArray]) -> tuple[float, float] | None:
    """The photo's depth range from the sparse points it sees (None with fewer than 5)."""
    if len(view.point_ids) < 5:
        return None
    X = np.array([points[i] for i in view.point_ids])
    z = X @ view.R[2] + view.t[2]
    z = z[z > 0]
    if len(z) < 5:
        return None
    lo, hi = np.percentile(z, [1.0, 99.0])
    return float(lo * DEPTH_RANGE_WIDEN[0]), float(hi * DEPTH_RANGE_WIDEN[1])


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


def _problem(ref: _View, sources: list[_View], images: _ImageCache, max_size: int,
             drange: tuple[float, float], preset: dict[str, Any],
             source_depths: list[NDArray] | None = None) -> _Problem:
    """The kernels' inputs; with ``source_depths`` (the sources' depth maps at this size) the
    cost gets the geometric-consistency term."""
    size = _map_size(ref, max_size)
    K = _scaled_K(ref, size)
    kinv = np.linalg.inv(K)
    grey = images.get(ref, size)
    rad, step = int(preset["window_radius"]), int(preset["window_step"])
    if rad % step:
        raise ValueError(f"window radius {rad} is not a multiple of the step {step}")
    mean, std = _window_stats(grey, rad, step, MIN_TEXTURE)
    n = len(sources)
    sizes = [_map_size(v, max_size) for v in sources]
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
        Ks = _scaled_K(v, sz)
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
    _init(depth, normal, cost, *p.args(), seed)  # type: ignore[call-arg]  # numba dispatcher
    for it in range(iterations):
        ds = 0.2 * first_sigma * 0.5 ** it
        ns = 0.4 * first_sigma * 0.5 ** it
        for colour in (0, 1):
            _sweep(colour, it, depth, normal, cost, *p.args(),  # type: ignore[call-arg]
                   REGIONS, REGION_COUNTS,
                   len(REGIONS) if random_trials else 4, seed, ds, ns, 0 if random_trials else 2)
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
    import cv2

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


def compute_depth_map(ref: _View, sources: list[_View], images: _ImageCache,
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
        _plane_sweep(depth, normal, cost, *p.args(),  # type: ignore[call-arg]  # numba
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


def refine_geometric(ref: _View, sources: list[_View], images: _ImageCache,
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


def read_visibility(path: Path) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """COLMAP's ``fused.ply.vis``: per fused point the indices of the photos (in the order of
    the workspace model's registered images) whose pixels it merged, as (offsets, indices):
    point i's are ``indices[offsets[i]:offsets[i + 1]]``."""
    raw = np.frombuffer(Path(path).read_bytes(), dtype="<u4")
    n = int(raw[0]) | (int(raw[1]) << 32)
    return _vis_offsets(raw[2:].astype(np.int64), n)


@njit(cache=True)
def _vis_offsets(body, n):
    offsets = np.zeros(n + 1, dtype=np.int64)
    idx = np.empty(len(body), dtype=np.int64)
    pos = 0
    m = 0
    for i in range(n):
        k = body[pos]
        for j in range(k):
            idx[m + j] = body[pos + 1 + j]
        m += k
        offsets[i + 1] = m
        pos += 1 + k
    return offsets, idx[:m]


@njit(cache=True)
def support(xyz, offsets, idx, centres):
    """Per fused point: the number of distinct photos behind it and the largest angle (degrees)
    between the rays from their centres (how well its depth is triangulated)."""
    n = xyz.shape[0]
    views = np.zeros(n, dtype=np.int64)
    angle = np.zeros(n)
    for i in range(n):
        a, b = offsets[i], offsets[i + 1]
        lo = 1.0
        count = 0
        for p in range(a, b):
            dup = False
            for q in range(a, p):
                if idx[q] == idx[p]:
                    dup = True
                    break
            if dup:
                continue
            count += 1
            u0 = xyz[i, 0] - centres[idx[p], 0]
            u1 = xyz[i, 1] - centres[idx[p], 1]
            u2 = xyz[i, 2] - centres[idx[p], 2]
            nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            for q in range(a, p):
                v0 = xyz[i, 0] - centres[idx[q], 0]
                v1 = xyz[i, 1] - centres[idx[q], 1]
                v2 = xyz[i, 2] - centres[idx[q], 2]
                nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
                cs = (u0 * v0 + u1 * v1 + u2 * v2) / max(nu * nv, 1e-30)
                lo = min(lo, cs)
        views[i] = count
        angle[i] = math.degrees(math.acos(max(-1.0, min(1.0, lo))))
    return views, angle


# ------------------------------------------------------------------------------ the stage
def _constants() -> list[float]:
    """The module constants that change the cloud (part of the stage's cache key)."""
    return [MIN_SOURCE_ANGLE_DEG, GOOD_SOURCE_ANGLE_DEG, MIN_TRIANGULATION_DEG,
            MAX_TRIANGULATION_DEG, MAX_INCIDENCE_DEG, MIN_TEXTURE, MAX_SCALE, *DEPTH_RANGE_WIDEN,
            TEXTURELESS_MARGIN, MIN_VALID_VIEWS, GEOM_WEIGHT, GEOM_MAX_PX, FUSION_CHECK_IMAGES,
            UNDISTORT_SIZE_FACTOR]


def _model_digest(folder: Path) -> list[tuple[str, str]]:
    return tree_digest(sorted(p for p in folder.iterdir() if p.is_file()), folder)


def run(reconstruction, images_dir: Path, work_dir: Path, options: DenseOptions,
        cache: StageCache | None = None,
        progress: Callable[[str], None] | None = None) -> DenseResult:
    """Depth maps of every registered photo of ``reconstruction`` (pycolmap, SfM frame) and
    their fusion; scratch files go to ``work_dir``.  With a ``cache``, the result is reused
    when the model, the photos' bytes and the options are unchanged."""
    import pycolmap

    try:
        pycolmap.logging.minloglevel = 2
    except AttributeError:  # pragma: no cover - older pycolmap
        pass
    say = progress or (lambda msg: log.info(msg))
    preset = options.resolved()
    cache = cache or StageCache(None)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    model_dir = work_dir / "dense-model"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    model_dir.mkdir()
    reconstruction.write(str(model_dir))
    names = sorted(im.name for im in reconstruction.images.values() if im.has_pose)
    if len(names) < 2 or reconstruction.num_points3D() < 5:
        raise DenseFailed(f"{len(names)} photos and {reconstruction.num_points3D()} sparse "
                          "points: a dense cloud needs at least 2 photos and 5 points")
    gpu = bool(options.gpu and getattr(pycolmap, "has_cuda", False))
    method = "COLMAP PatchMatch stereo (CUDA)" if gpu else "PatchMatch stereo (numba, CPU)"
    settings = {"quality": options.quality, **preset,
                "min_consistent_views": options.min_consistent_views,
                "max_reproj_error_px": options.max_reproj_error_px,
                "max_depth_error": options.max_depth_error,
                "max_normal_error_deg": options.max_normal_error_deg,
                "min_triangulation_deg": options.min_triangulation_deg}
    k = cache_key("dense", DENSE_VERSION, pycolmap.__version__, _model_digest(model_dir),
                  tree_digest([Path(images_dir) / n for n in names], Path(images_dir)),
                  settings, options.seed, gpu, _constants())
    hit = cache.get("dense", k)
    if hit is not None:
        return _load(hit)
    ws = work_dir / "dense"
    if ws.exists():
        shutil.rmtree(ws)
    t0 = time.perf_counter()
    say(f"dense: undistorting {len(names)} photos")
    uopt = pycolmap.UndistortCameraOptions()
    # the workspace's photos at twice the maps' size at most (they are shrunk for matching
    # anyway; the fusion takes its colours from them)
    uopt.max_image_size = UNDISTORT_SIZE_FACTOR * int(preset["max_image_size"])
    pycolmap.undistort_images(str(ws), str(model_dir), str(images_dir), image_names=names,
                              undistort_options=uopt, num_threads=options.threads)
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    views = _views(rec)
    points = {pid: np.asarray(p.xyz, dtype=float) for pid, p in rec.points3D.items()}
    order = sorted(views, key=lambda i: views[i].name)
    sources = {i: select_sources(views, points, i, preset["source_views"]) for i in order}
    timings["undistort"] = round(time.perf_counter() - t0, 3)
    stereo = ws / "stereo"
    # the source views, in COLMAP's format (patch_match_stereo reads it)
    (stereo / "patch-match.cfg").write_text("".join(
        f"{views[i].name}\n{', '.join(views[j].name for j in sources[i])}\n"
        for i in order if sources[i]))
    t0 = time.perf_counter()
    sizes: dict[str, tuple[int, int]] = {}
    if gpu:
        valid = _gpu_depth_maps(ws, preset, options)
    else:
        _set_threads(options.threads)
        valid, sizes = _cpu_depth_maps(ws, views, points, order, sources, preset, options, say)
    timings["depth_maps"] = round(time.perf_counter() - t0, 3)
    with_maps = [views[i].name for i in order if views[i].name in valid]
    if not with_maps:
        raise DenseFailed("no depth map could be computed (no photo has source views)")
    (stereo / "fusion.cfg").write_text("".join(f"{n}\n" for n in with_maps))
    t0 = time.perf_counter()
    say(f"dense: fusing {len(with_maps)} depth maps")
    report_progress("fuse depth maps", 0, len(with_maps), "photos")
    xyz, rgb, nrm = fuse(ws, options)
    report_progress("fuse depth maps", len(with_maps), len(with_maps), "photos")
    timings["fusion"] = round(time.perf_counter() - t0, 3)
    timings["total"] = round(time.perf_counter() - t_all, 3)
    first = sizes.get(with_maps[0], _map_size(views[order[0]], preset["max_image_size"]))
    result = DenseResult(xyz, rgb, nrm, method, len(with_maps), first, valid,
                         {views[i].name: [views[j].name for j in sources[i]] for i in order},
                         timings, settings)
    _store(result, work_dir / "dense-entry", cache, k)
    return result


def _cpu_depth_maps(ws: Path, views: dict[int, _View], points: dict[int, NDArray],
                    order: list[int], sources: dict[int, list[int]], preset: dict[str, Any],
                    options: DenseOptions, say: Callable[[str], None]
                    ) -> tuple[dict[str, int], dict[str, tuple[int, int]]]:
    """Both passes over the photos, one photo at a time: the photometric maps
    (``NAME.photometric.bin``), then, when the preset has ``geom_iterations``, the geometric
    ones from them (``NAME.geometric.bin``; else the photometric maps are written under that
    name).  Returns each photo's kept pixels and map size."""
    stereo = ws / "stereo"
    images = _ImageCache(ws / "images", IMAGE_CACHE)
    geometric = preset.get("geom_iterations", 0) > 0
    todo = [i for i in order if sources[i] and depth_range(views[i], points) is not None]
    n = len(order)
    say(f"dense: depth maps of {n} photos ({options.quality}: {preset['max_image_size']} px, "
        f"{preset['source_views']} source views{', geometric pass' if geometric else ''})")
    task = "dense depth maps" + (" (photometric)" if geometric else "")
    report_progress(task, 0, n, "photos")
    valid: dict[str, int] = {}
    sizes: dict[str, tuple[int, int]] = {}
    kind = "photometric" if geometric else "geometric"
    for done, i in enumerate(order, start=1):
        drange = depth_range(views[i], points)
        if i in todo and drange is not None:
            v = views[i]
            depth, nrm, _, _ = compute_depth_map(v, [views[j] for j in sources[i]], images,
                                                 drange, preset, options.seed)
            write_depth_map(stereo / "depth_maps" / f"{v.name}.{kind}.bin", depth)
            write_normal_map(stereo / "normal_maps" / f"{v.name}.{kind}.bin", nrm)
            valid[v.name] = int((depth > 0).sum())
            sizes[v.name] = (depth.shape[1], depth.shape[0])
            del depth, nrm
        report_progress(task, done, n, "photos")
    if not geometric:
        return valid, sizes
    task = "dense depth maps (geometric)"
    report_progress(task, 0, n, "photos")
    maps = stereo / "depth_maps"
    for done, i in enumerate(order, start=1):
        v = views[i]
        if v.name in valid:
            srcs = [views[j] for j in sources[i] if views[j].name in valid]
            drange = depth_range(v, points)
            if drange is not None and len(srcs) >= min(MIN_VALID_VIEWS, len(sources[i])):
                depth = read_mat(maps / f"{v.name}.photometric.bin")
                nrm = read_mat(stereo / "normal_maps" / f"{v.name}.photometric.bin")
                src_depths = [read_mat(maps / f"{s.name}.photometric.bin") for s in srcs]
                depth, nrm, _ = refine_geometric(v, srcs, images, drange,
                                                 preset, options.seed, depth, nrm, src_depths)
                del src_depths
            else:
                depth = read_mat(maps / f"{v.name}.photometric.bin")
                nrm = read_mat(stereo / "normal_maps" / f"{v.name}.photometric.bin")
            write_depth_map(maps / f"{v.name}.geometric.bin", depth)
            write_normal_map(stereo / "normal_maps" / f"{v.name}.geometric.bin", nrm)
            valid[v.name] = int((depth > 0).sum())
            del depth, nrm
        report_progress(task, done, n, "photos")
    return valid, sizes


def fuse(ws: Path, options: DenseOptions) -> tuple[NDArray, NDArray, NDArray]:
    """COLMAP's stereo fusion of the workspace's geometric maps; the points that fewer than
    ``min_consistent_views`` distinct photos support are dropped."""
    import pycolmap

    fopt = pycolmap.StereoFusionOptions()
    fopt.min_num_pixels = int(options.min_consistent_views)
    fopt.max_reproj_error = float(options.max_reproj_error_px)
    fopt.max_depth_error = float(options.max_depth_error)
    fopt.max_normal_error = float(options.max_normal_error_deg)
    fopt.num_threads = int(options.threads)
    fopt.use_cache = True  # maps and photos are read on demand, at most cache_size GB
    fopt.cache_size = FUSION_CACHE_GB
    fopt.check_num_images = FUSION_CHECK_IMAGES
    out = Path(ws) / "fused.ply"
    pycolmap.stereo_fusion(str(out), str(ws), input_type="geometric", options=fopt,
                           output_type="ply")
    if not out.exists():
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32)
    xyz, rgb, nrm = read_fused_ply(out)
    vis = Path(str(out) + ".vis")
    if vis.exists() and len(xyz):
        rec = pycolmap.Reconstruction(str(Path(ws) / "sparse"))
        centres = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()],
                           dtype=np.float64).reshape(-1, 3)
        offsets, idx = read_visibility(vis)
        views, angle = support(xyz, offsets, idx, centres)
        keep = (views >= options.min_consistent_views) & (
            angle >= options.min_triangulation_deg)
        xyz, rgb, nrm = xyz[keep], rgb[keep], nrm[keep]
    return xyz, rgb, nrm


def _set_threads(n: int) -> None:
    import numba

    numba.set_num_threads(max(1, min(int(n), int(getattr(numba.config, "NUMBA_NUM_THREADS",
                                                             1)))))


def _gpu_depth_maps(ws: Path, preset: dict[str, Any], options: DenseOptions) -> dict[str, int]:
    """COLMAP's CUDA PatchMatch on the workspace (photometric then geometric consistency),
    with this module's source views (patch-match.cfg)."""
    import pycolmap

    popt = pycolmap.PatchMatchOptions()
    popt.max_image_size = int(preset["max_image_size"])
    popt.geom_consistency = True  # COLMAP runs the photometric pass, then the geometric one
    popt.filter = True
    popt.num_threads = int(options.threads)
    pycolmap.patch_match_stereo(str(ws), options=popt)
    out = {}
    for f in sorted((ws / "stereo" / "depth_maps").glob("*.geometric.bin")):
        out[f.name[:-len(".geometric.bin")]] = int((read_mat(f) > 0).sum())
    return out


def _store(result: DenseResult, entry: Path, cache: StageCache, k: str) -> None:
    if cache.folder is None:
        return
    if entry.exists():
        shutil.rmtree(entry)
    entry.mkdir(parents=True)
    np.savez(entry / "cloud.npz", xyz=result.points_xyz, rgb=result.points_rgb,
             normal=result.points_normal)
    meta = asdict(result)
    for f in ("points_xyz", "points_rgb", "points_normal"):
        meta.pop(f)
    (entry / "meta.json").write_text(json.dumps(meta))
    cache.put("dense", k, entry)


def _load(entry: Path) -> DenseResult:
    with np.load(entry / "cloud.npz") as z:
        xyz, rgb, nrm = z["xyz"], z["rgb"], z["normal"]
    meta = json.loads((entry / "meta.json").read_text())
    meta["depth_map_size"] = tuple(meta["depth_map_size"])
    return DenseResult(points_xyz=xyz, points_rgb=rgb, points_normal=nrm, **meta)


# ------------------------------------------------------------------------------ density
def density(xyz: NDArray, cell_m: float = 0.5) -> dict[str, float]:
    """Points per square metre of ground (horizontal x, y of an ENU cloud): over the occupied
    ``cell_m`` grid cells (``per_m2_occupied``, the area the cloud covers), and over its
    horizontal convex hull (``per_m2_hull``, which counts the gaps inside it too)."""
    xyz = np.asarray(xyz, dtype=float)
    out = {"points": int(len(xyz)), "cell_m": cell_m}
    if len(xyz) < 3:
        return {**out, "occupied_m2": 0.0, "per_m2_occupied": 0.0, "hull_m2": 0.0,
                "per_m2_hull": 0.0}
    cells = np.unique(np.floor(xyz[:, :2] / cell_m).astype(np.int64), axis=0)
    occ = float(len(cells) * cell_m * cell_m)
    try:
        from scipy.spatial import ConvexHull

        hull = float(ConvexHull(xyz[:, :2]).volume)  # a 2-D hull's volume is its area
    except Exception:  # noqa: BLE001 - collinear points: no area
        hull = 0.0
    return {**out, "occupied_m2": round(occ, 3),
            "per_m2_occupied": round(len(xyz) / occ, 3) if occ > 0 else 0.0,
            "hull_m2": round(hull, 3),
            "per_m2_hull": round(len(xyz) / hull, 3) if hull > 0 else 0.0}
