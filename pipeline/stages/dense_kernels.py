"""The dense stage's numba kernels: PatchMatch stereo and a fronto-parallel plane sweep, both
scoring a pixel's plane by 1 - NCC of a window and its homography image in each source view.

The kernels take the photo and its sources as packed arrays (:mod:`pipeline.stages.dense_depth`
builds them): the parameters in one float array (``P_*`` indices), each source view's geometry
in one row (``G_*`` offsets).  Their random numbers come from a hash of (seed, pass, pixel)
(splitmix64, then xorshift64*), so a depth map is the same whatever the number of threads.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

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
def window_stats(ref, rad, step, min_std):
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
def patch_match_init(depth, normal, cost, ref, ref_mean, ref_std, srcs, src_depth, geo, kinv, prm,
                     seed):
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
def patch_match_sweep(colour, it, depth, normal, cost, ref, ref_mean, ref_std, srcs, src_depth,
                      geo, kinv, prm, regions, region_counts, n_reg, seed, depth_sigma,
                      normal_sigma, first_trial):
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
def plane_sweep(depth, normal, cost, ref, ref_mean, ref_std, srcs, src_depth, geo, kinv, prm,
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
