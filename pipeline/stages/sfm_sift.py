"""SIFT descriptors in float precision for OpenCV's SIFT keypoints, for the OpenCV front end
(:mod:`pipeline.stages.sfm_frontend`).

OpenCV's ``SIFT.compute`` rounds every descriptor to integers at L2 norm 512 before it hands it
out (``saturate_cast<uchar>`` even for its float32 output): 30 % of the bins come out 0-2, and
RootSIFT's square root magnifies exactly those bins (an integer 1 becomes ~8 of COLMAP's 512
units, where COLMAP's own unrounded value may be 0.3).  COLMAP computes RootSIFT from VLFeat's
float descriptors and rounds once, after the square root (``FeatureDescriptorsToUnsignedByte``).

This module computes the descriptor of each of OpenCV's keypoints as OpenCV's
``calcSIFTDescriptor`` does (4 x 4 cells of 8 orientations, window 3 sigma per cell, Gaussian
weight, trilinear interpolation, clipped at 0.2 and renormalised), on the Gaussian level the
keypoint was found on, rebuilt as OpenCV builds it (the image doubled with the "precise"
upscale, sigma 1.6, 3 layers per octave, each octave's base every second pixel of the previous
octave's layer 3), but keeps the unit-L2 float vector: rounded, it is OpenCV's descriptor
(tested).  Only the levels keypoints sit on (layers 1-3) and the bases are blurred.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

#: OpenCV's SIFT constants (sift.dispatch.cpp)
SIGMA = 1.6
INIT_SIGMA = 0.5
DESCR_WIDTH = 4
DESCR_HIST_BINS = 8
DESCR_SCL_FCTR = 3.0
DESCR_MAG_THR = 0.2


def gaussian_levels(gray: NDArray[np.uint8], n_octaves: int, layers: int,
                    precise_upscale: bool = True, top: int | None = None
                    ) -> Iterator[tuple[int, int, Any]]:
    """OpenCV's Gaussian pyramid from the doubled image (octave -1), level by level:
    (octave, layer, float32 grey levels 0-255) for layers 0 to ``top`` (default ``layers``;
    the difference of Gaussians needs ``layers + 2``) of octaves -1 to ``n_octaves - 2``, each
    octave's base every second pixel of the previous octave's layer ``layers``.  Only the
    levels being made, their predecessor and the next octave's base are kept (a 12 MP photo's
    doubled level is 120 MB)."""
    import cv2  # heavy: imported where it is used

    top = layers if top is None else top
    img = gray.astype(np.float32)
    h, w = img.shape
    base: Any
    if precise_upscale:  # x -> 2x, as OpenCV's enable_precise_upscale
        m = np.array([[0.5, 0, 0], [0, 0.5, 0]], np.float32)
        base = cv2.warpAffine(img, m, (2 * w, 2 * h),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)
    else:
        base = cv2.resize(img, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
    del img
    sig_diff = math.sqrt(max(SIGMA * SIGMA - 4 * INIT_SIGMA * INIT_SIGMA, 0.01))
    level = cv2.GaussianBlur(base, (0, 0), sig_diff, sigmaY=sig_diff)
    del base
    k = 2.0 ** (1.0 / layers)
    sig = [SIGMA] + [math.sqrt((SIGMA * k ** i) ** 2 - (SIGMA * k ** (i - 1)) ** 2)
                     for i in range(1, top + 1)]
    nxt = level
    for o in range(n_octaves):
        if o:  # the next octave's base: every second pixel of the previous layer ``layers``
            ph, pw = nxt.shape
            level = np.ascontiguousarray(nxt[:ph // 2 * 2:2, :pw // 2 * 2:2])
        yield o - 1, 0, level
        nxt = level
        for i in range(1, top + 1):
            level = cv2.GaussianBlur(level, (0, 0), sig[i], sigmaY=sig[i])
            yield o - 1, i, level
            if i == layers:
                nxt = level


#: OpenCV's fastAtan2 polynomial (degrees, error below 0.01 degrees)
_P1 = 0.9997878412794807 * 57.29577951308232
_P3 = -0.3258083974640975 * 57.29577951308232
_P5 = 0.1555786518463281 * 57.29577951308232
_P7 = -0.04432655554792128 * 57.29577951308232


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def atan2_deg(y, x):  # pragma: no cover
    """atan2(y, x) in degrees, 0-360, as OpenCV's fastAtan2 (its polynomial)."""
    ax = abs(x)
    ay = abs(y)
    if ax >= ay:
        c = ay / (ax + 2.220446049250313e-16)
        c2 = c * c
        a = (((_P7 * c2 + _P5) * c2 + _P3) * c2 + _P1) * c
    else:
        c = ax / (ay + 2.220446049250313e-16)
        c2 = c * c
        a = 90.0 - (((_P7 * c2 + _P5) * c2 + _P3) * c2 + _P1) * c
    if x < 0:
        a = 180.0 - a
    if y < 0:
        a = 360.0 - a
    return a


@njit(cache=True, nogil=True, fastmath=True)
def _gradients(img, mag, ang):  # pragma: no cover
    """The gradient's modulus and angle (degrees) of every inner pixel of ``img``, as
    :func:`_describe` computes them."""
    rows, cols = img.shape
    for r in range(1, rows - 1):
        for c in range(1, cols - 1):
            dx = img[r, c + 1] - img[r, c - 1]
            dy = img[r - 1, c] - img[r + 1, c]
            mag[r, c] = math.sqrt(dx * dx + dy * dy)
            ang[r, c] = atan2_deg(dy, dx)


#: a level's gradients are computed once for all its keypoints when it has at least one
#: keypoint per this many pixels (else each keypoint's window computes its own)
GRADIENT_MAP_PIXELS_PER_KEYPOINT = 4000


@njit(cache=True, nogil=True, fastmath=True)
def _describe(img, mag_map, ang_map, use_maps, pts, oris, scls, out):  # pragma: no cover
    """OpenCV's calcSIFTDescriptor for each keypoint (position ``pts`` in the level's pixels,
    orientation ``oris`` in degrees as the descriptor takes it, ``scls`` = size / 2 in the
    level's pixels) into ``out`` rows: unit L2 float32, not rounded.  With ``use_maps`` the
    gradients are read from ``mag_map`` and ``ang_map`` (:func:`_gradients` of ``img``)."""
    d = DESCR_WIDTH
    n = DESCR_HIST_BINS
    rows, cols = img.shape
    hist = np.empty((d + 2) * (d + 2) * (n + 2), np.float32)
    raw = np.empty(d * d * n, np.float32)
    wgt = np.empty(2 * int(math.sqrt(float(cols) * cols + float(rows) * rows)) + 3, np.float64)
    bins_per_deg = n / 360.0
    exp_scale = -1.0 / (d * d * 0.5)
    for q in range(pts.shape[0]):
        px = int(np.rint(pts[q, 0]))
        py = int(np.rint(pts[q, 1]))
        ori = oris[q]
        hist_width = DESCR_SCL_FCTR * scls[q]
        radius = int(np.rint(hist_width * 1.4142135623730951 * (d + 1) * 0.5))
        radius = min(radius, int(math.sqrt(float(cols) * cols + float(rows) * rows)))
        cos_t = math.cos(ori * math.pi / 180.0) / hist_width
        sin_t = math.sin(ori * math.pi / 180.0) / hist_width
        hist[:] = 0.0
        # the window's weight exp((c_rot^2 + r_rot^2) exp_scale): the rotation keeps the norm,
        # so it is exp(i^2 e) exp(j^2 e), e = exp_scale / hist_width^2, one factor per row
        # and one per column
        e = exp_scale / (hist_width * hist_width)
        for t in range(2 * radius + 1):
            wgt[t] = math.exp((t - radius) * (t - radius) * e)
        half = d / 2 + 0.5  # |r_rot|, |c_rot| below this: rbin, cbin within (-1, d)
        for i in range(-radius, radius + 1):
            r = py + i
            if r <= 0 or r >= rows - 1:
                continue
            # the columns whose rotated coordinates can fall in the window (one more each
            # side for rounding; the exact test below decides)
            j_lo = -radius
            j_hi = radius
            for a, b in ((cos_t, -i * sin_t), (sin_t, i * cos_t)):  # rot = a j + b
                if abs(a) > 1e-12:
                    lo = (-half - b) / a
                    hi = (half - b) / a
                    if lo > hi:
                        lo, hi = hi, lo
                    j_lo = max(j_lo, int(math.floor(lo)) - 1)
                    j_hi = min(j_hi, int(math.ceil(hi)) + 1)
                elif abs(b) >= half:
                    j_hi = j_lo - 1
            for j in range(max(j_lo, 1 - px), min(j_hi, cols - 2 - px) + 1):
                c = px + j
                c_rot = j * cos_t - i * sin_t
                r_rot = j * sin_t + i * cos_t
                rbin = r_rot + d / 2 - 0.5
                cbin = c_rot + d / 2 - 0.5
                if not (rbin > -1 and rbin < d and cbin > -1 and cbin < d):
                    continue
                if use_maps:
                    mag = mag_map[r, c] * wgt[i + radius] * wgt[j + radius]
                    o = ang_map[r, c]
                else:
                    dx = img[r, c + 1] - img[r, c - 1]
                    dy = img[r - 1, c] - img[r + 1, c]
                    mag = math.sqrt(dx * dx + dy * dy) * wgt[i + radius] * wgt[j + radius]
                    o = atan2_deg(dy, dx)
                obin = (o - ori) * bins_per_deg
                r0 = math.floor(rbin)
                c0 = math.floor(cbin)
                o0 = math.floor(obin)
                rbin -= r0
                cbin -= c0
                obin -= o0
                o0 = int(o0) % n
                v_r1 = mag * rbin
                v_r0 = mag - v_r1
                v_rc11 = v_r1 * cbin
                v_rc10 = v_r1 - v_rc11
                v_rc01 = v_r0 * cbin
                v_rc00 = v_r0 - v_rc01
                idx = ((int(r0) + 1) * (d + 2) + int(c0) + 1) * (n + 2) + o0
                hist[idx] += v_rc00 - v_rc00 * obin
                hist[idx + 1] += v_rc00 * obin
                hist[idx + (n + 2)] += v_rc01 - v_rc01 * obin
                hist[idx + (n + 3)] += v_rc01 * obin
                hist[idx + (d + 2) * (n + 2)] += v_rc10 - v_rc10 * obin
                hist[idx + (d + 2) * (n + 2) + 1] += v_rc10 * obin
                hist[idx + (d + 3) * (n + 2)] += v_rc11 - v_rc11 * obin
                hist[idx + (d + 3) * (n + 2) + 1] += v_rc11 * obin
        for i in range(d):  # the orientation histograms are circular
            for j in range(d):
                idx = ((i + 1) * (d + 2) + (j + 1)) * (n + 2)
                hist[idx] += hist[idx + n]
                hist[idx + 1] += hist[idx + n + 1]
                for k in range(n):
                    raw[(i * d + j) * n + k] = hist[idx + k]
        nrm2 = 0.0
        for k in range(d * d * n):
            nrm2 += raw[k] * raw[k]
        thr = math.sqrt(nrm2) * DESCR_MAG_THR
        nrm2 = 0.0
        for k in range(d * d * n):
            v = min(raw[k], thr)
            raw[k] = v
            nrm2 += v * v
        inv = 1.0 / max(math.sqrt(nrm2), 1.1920929e-07)
        for k in range(d * d * n):
            out[q, k] = raw[k] * inv


def descriptors(gray: NDArray[np.uint8], octave: NDArray[np.int64], xy: NDArray[np.float64],
                size: NDArray[np.float64], angle: NDArray[np.float64], layers: int,
                precise_upscale: bool = True,
                levels: dict[tuple[int, int], Any] | None = None) -> NDArray[np.float32]:
    """Unit-L2 float32 SIFT descriptors (n, 128) of OpenCV's keypoints on ``gray`` (their
    packed ``octave``, ``pt``, ``size`` and ``angle``), as OpenCV computes them, unrounded.
    ``levels``: the Gaussian levels by (octave, layer) when already made (the same levels:
    :func:`pipeline.stages.sfm_detect.octaves`), else they are made here."""
    out = np.zeros((len(xy), DESCR_WIDTH * DESCR_WIDTH * DESCR_HIST_BINS), np.float32)
    if not len(xy):
        return out
    o = (octave & 255).astype(np.int8).astype(np.int64)
    layer = (octave >> 8) & 255
    scale = np.where(o >= 0, 1.0 / np.exp2(np.maximum(o, 0)), np.exp2(np.maximum(-o, 0)))
    ori = 360.0 - angle
    ori[np.abs(ori - 360.0) < 1.1920929e-07] = 0.0
    key = o * 16 + layer
    made: Any = ((oc, ly, img) for (oc, ly), img in sorted(levels.items())) if levels else \
        gaussian_levels(gray, int(o.max()) + 2, layers, precise_upscale)
    for oc, ly, img in made:
        sel = np.flatnonzero(key == oc * 16 + ly)
        if not len(sel):
            continue
        res = np.empty((len(sel), out.shape[1]), np.float32)
        use_maps = len(sel) * GRADIENT_MAP_PIXELS_PER_KEYPOINT >= img.size
        shape = img.shape if use_maps else (1, 1)  # the maps, or stand-ins never read
        mag, ang = np.zeros(shape, np.float32), np.zeros(shape, np.float64)
        if use_maps:
            _gradients(img, mag, ang)
        _describe(img, mag, ang, use_maps,
                  np.ascontiguousarray(xy[sel] * scale[sel, None]),
                  np.ascontiguousarray(ori[sel]), np.ascontiguousarray(size[sel] * scale[sel] / 2),
                  res)
        out[sel] = res
    return out
