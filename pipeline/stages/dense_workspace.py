"""The dense stage's COLMAP workspace: its depth and normal map files, the fused cloud and its
visibility, and COLMAP's stereo fusion of the maps (``pycolmap.stereo_fusion``).

``pycolmap.NormalMap.from_array`` is not used: in 4.2.1 it copies the (H, W, 3) array's
interleaved bytes into COLMAP's planar layout (:func:`write_normal_map`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol

import numpy as np
from numba import njit
from numpy.typing import NDArray

from pipeline.errors import FusemapError

#: COLMAP's fusion: each photo's pixels are checked against its this many most overlapping
#: photos, and the workspace holds at most this many GB of maps and photos (a working set of
#: ~25 photos at 480 px; memory then grows only with the fused points)
FUSION_CHECK_IMAGES = 12
FUSION_CACHE_GB = 0.1


class DenseFailed(FusemapError):
    """No dense cloud: the model has too few photos or points."""


class FusionOptions(Protocol):
    """What :func:`fuse` reads of the ``[dense]`` options
    (:class:`pipeline.stages.dense.DenseOptions`)."""

    min_consistent_views: int
    max_reproj_error_px: float
    max_depth_error: float
    max_normal_error_deg: float
    min_triangulation_deg: float
    threads: int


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
    import pycolmap  # heavy: imported where it is used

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


# ------------------------------------------------------------------------------ fusion
def fuse(ws: Path, options: FusionOptions) -> tuple[NDArray, NDArray, NDArray]:
    """COLMAP's stereo fusion of the workspace's geometric maps; the points that fewer than
    ``min_consistent_views`` distinct photos support are dropped."""
    import pycolmap  # heavy: imported where it is used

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


# ------------------------------------------------------------------- visibility of the points
#: a fused point is *occluded* in a photo when it lies beyond this (relative) behind the
#: farthest depth of that photo's map around it (3x3 pixels), *seen* when within it of the map
VISIBILITY_DEPTH_TOL = 0.1
#: a point occluded in more than this many times the photos that see it is dropped
OCCLUDED_PER_SEEN = 2


def occluded_points(xyz: NDArray, maps: Iterable[tuple[NDArray, NDArray, NDArray, NDArray]]
                    ) -> tuple[NDArray[np.bool_], NDArray[np.int32], NDArray[np.int32]]:
    """The visibility check of the fused points ``xyz`` (SfM frame) against photos' depth maps.

    COLMAP's fusion keeps a point that a few photos agree on, and never asks the other photos
    that look at the same place: a wrong depth far behind the surface (a point under the
    street, inside a wall) can be agreed on by two photos while every other photo's map sees
    the surface in front of it (the stability idea of Merrell et al. 2007).  ``maps``: per
    photo its depth map (H, W; 0 where empty), its intrinsics scaled to the map and its
    cam_from_world R, t (an iterable: one map need be in memory at a time).  Returns the points
    to drop (occluded in more than ``OCCLUDED_PER_SEEN`` x the photos that see them) and, per
    point, the photos that see it and those in which it is occluded."""
    import cv2  # heavy: imported where it is used

    n = len(xyz)
    seen = np.zeros(n, np.int32)
    occluded = np.zeros(n, np.int32)
    kernel = np.ones((3, 3), np.uint8)
    for D, K, R, t in maps:
        D = np.asarray(D, dtype=np.float32)
        h, w = D.shape
        far = cv2.dilate(D, kernel)
        Xc = xyz @ R.T + t
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * Xc[:, 0] / z + K[0, 1] * Xc[:, 1] / z + K[0, 2]
            v = K[1, 1] * Xc[:, 1] / z + K[1, 2]
        inside = (z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        idx = np.flatnonzero(inside)
        # pixel (row, col) of a map is the point (col, row) of its camera
        col = np.clip(np.rint(u[idx]).astype(np.int64), 0, w - 1)
        row = np.clip(np.rint(v[idx]).astype(np.int64), 0, h - 1)
        d, zz = D[row, col], z[idx]
        valid = d > 0
        seen[idx[valid & (np.abs(zz - d) <= VISIBILITY_DEPTH_TOL * d)]] += 1
        occluded[idx[valid & (zz > far[row, col] * (1.0 + VISIBILITY_DEPTH_TOL))]] += 1
    return occluded > OCCLUDED_PER_SEEN * seen.astype(np.int64), seen, occluded
