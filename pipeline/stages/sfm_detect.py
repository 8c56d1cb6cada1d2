"""SIFT keypoints found as COLMAP's SIFT (VLFeat) finds them, for the OpenCV front end
(:mod:`pipeline.stages.sfm_frontend`).

OpenCV's ``SIFT.detect`` keeps about 15 % fewer detections than COLMAP's VLFeat on the same
image, and the ones it drops are the ones that count: its sub-pixel refinement must settle
within 0.5 px in five steps or the extremum is dropped, and every octave loses a 5 px border.
VLFeat moves the extremum at most five times too, but keeps it whenever the final offset is
below 1.5 px.  Measured on the sample walk with COLMAP's keypoints and fusemap's descriptors
and matcher, camera RMSE 0.053-0.057 m; with OpenCV's keypoints 0.078-0.094 m (pycolmap's
own front end 0.070-0.077 m; benchmarks/bench_frontend.py); with this module's, on COLMAP's
grey levels (:func:`pipeline.stages.sfm_frontend.read_gray`), 0.047-0.067 m (0.045-0.059 m
with every verifying sequential pair matched: ``sfm_options.SEQUENTIAL_GO_ON_INLIERS``).  No
OpenCV setting changes either rule, so this module finds the keypoints itself:

* the Gaussian scale space as OpenCV and VLFeat both build it (the image doubled with the
  "precise" upscale, sigma 1.6 at the base, :data:`LAYERS` layers per octave, each octave's
  base every second pixel of the previous octave's layer ``LAYERS``:
  :func:`pipeline.stages.sfm_sift.gaussian_levels`), COLMAP's :data:`NUM_OCTAVES` octaves from
  the doubled one;
* extrema of the difference of Gaussians over their 26 neighbours, at least 0.8 x the peak
  threshold (VLFeat's ``vl_sift_detect``), refined as VLFeat refines them (a 3 x 3 Newton step
  in x, y and scale; a move of one pixel while the offset exceeds 0.6, at most five; kept when
  the contrast exceeds the peak threshold, the edge score is below (r + 1)^2 / r and every
  offset is below 1.5);
* orientations as VLFeat assigns them (36 bins filled bilinearly over a window of 1.5 sigma,
  smoothed six times, peaks above 80 % of the highest), returned as OpenCV keypoints in every
  convention the rest of the front end uses (``pt``, ``size``, ``angle``, packed ``octave``).

The thresholds are COLMAP's (``SiftExtractionOptions``: peak 0.02 / 3 on grey levels 0-1,
edge 10).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from pipeline.stages.sfm_sift import SIGMA, atan2_deg, gaussian_levels

#: COLMAP's SiftExtractionOptions: octaves from the doubled image, layers per octave,
#: the peak threshold (grey levels 0-1) and the edge threshold
NUM_OCTAVES = 4
LAYERS = 3
PEAK_THRESHOLD = 0.02 / LAYERS
EDGE_THRESHOLD = 10.0
#: VLFeat's orientation histogram: bins, window (x sigma), peaks kept within this of the highest
ORI_HIST_BINS = 36
ORI_SIG_FCTR = 1.5
ORI_PEAK_RATIO = 0.8
#: VLFeat's refinement: steps, the offset that moves the extremum a pixel, the largest offset
MAX_REFINE_STEPS = 5
MOVE_OFFSET = 0.6
MAX_OFFSET = 1.5


def octaves(gray: NDArray[np.uint8], n_octaves: int = NUM_OCTAVES, layers: int = LAYERS
            ) -> Iterator[tuple[int, list[Any]]]:
    """The Gaussian scale space, one octave at a time: (octave, its ``layers + 3`` levels as
    float32 grey levels 0-255), octave -1 the doubled image, octaves of at least 8 px: the
    levels of :func:`pipeline.stages.sfm_sift.gaussian_levels` with the two extra levels per
    octave the difference of Gaussians needs.  Only one octave is held (a 3200 px photo's
    doubled level is 120 MB)."""
    side = 2 * min(gray.shape)  # the doubled image's; each octave halves it (rounding down)
    n = sum(1 for o in range(n_octaves) if side >> o >= 8)
    levels: list[Any] = []
    for o, i, level in gaussian_levels(gray, n, layers, True, top=layers + 2):
        levels.append(level)
        if i == layers + 2:
            yield o, levels
            levels = []


@njit(cache=True, nogil=True, fastmath=False)
def _solve3(a, g):  # pragma: no cover
    """x with a x = -g (3 x 3, Gaussian elimination with partial pivoting, as VLFeat); zeros
    when a is singular (no step)."""
    m = np.empty((3, 4))
    for i in range(3):
        for j in range(3):
            m[i, j] = a[i, j]
        m[i, 3] = -g[i]
    for j in range(3):
        p = j
        best = abs(m[j, j])
        for i in range(j + 1, 3):
            if abs(m[i, j]) > best:
                best = abs(m[i, j])
                p = i
        if best < 1e-10:
            return np.zeros(3)
        if p != j:
            for c in range(4):
                t = m[j, c]
                m[j, c] = m[p, c]
                m[p, c] = t
        for i in range(j + 1, 3):
            f = m[i, j] / m[j, j]
            for c in range(j, 4):
                m[i, c] -= f * m[j, c]
    x = np.zeros(3)
    for i in range(2, -1, -1):
        s = m[i, 3]
        for c in range(i + 1, 3):
            s -= m[i, c] * x[c]
        x[i] = s / m[i, i]
    return x


@njit(cache=True, nogil=True, inline="always")
def _extremum(dog, s, y, x, v, sign):  # pragma: no cover
    """Whether ``v`` at (s, y, x) is strictly beyond its 26 neighbours (above for ``sign``
    1, below for -1)."""
    for ds in range(-1, 2):
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                if (ds or dy or dx) and sign * dog[s + ds, y + dy, x + dx] >= sign * v:
                    return False
    return True


@njit(cache=True, nogil=True)
def _extrema(dog, threshold, edge, out):  # pragma: no cover
    """VLFeat's detection and refinement on one octave's difference of Gaussians ``dog``
    (levels, rows, cols; grey levels 0-1).  Rows of ``out``: integer x, y, layer, refined
    x, y, layer offset, contrast; returns how many (at most ``out.shape[0]``)."""
    ns, h, w = dog.shape
    n = 0
    a = np.empty((3, 3))
    g = np.empty(3)
    pre = 0.8 * threshold
    edge_max = (edge + 1.0) * (edge + 1.0) / edge
    for s in range(1, ns - 1):
        for y0 in range(1, h - 1):
            for x0 in range(1, w - 1):
                v = dog[s, y0, x0]
                if v >= pre:
                    if not _extremum(dog, s, y0, x0, v, 1.0):
                        continue
                elif v <= -pre:
                    if not _extremum(dog, s, y0, x0, v, -1.0):
                        continue
                else:
                    continue
                x = x0
                y = y0
                b = np.zeros(3)
                for _ in range(MAX_REFINE_STEPS):
                    c = dog[s, y, x]
                    g[0] = 0.5 * (dog[s, y, x + 1] - dog[s, y, x - 1])
                    g[1] = 0.5 * (dog[s, y + 1, x] - dog[s, y - 1, x])
                    g[2] = 0.5 * (dog[s + 1, y, x] - dog[s - 1, y, x])
                    a[0, 0] = dog[s, y, x + 1] + dog[s, y, x - 1] - 2.0 * c
                    a[1, 1] = dog[s, y + 1, x] + dog[s, y - 1, x] - 2.0 * c
                    a[2, 2] = dog[s + 1, y, x] + dog[s - 1, y, x] - 2.0 * c
                    a[0, 1] = a[1, 0] = 0.25 * (dog[s, y + 1, x + 1] + dog[s, y - 1, x - 1]
                                                - dog[s, y - 1, x + 1] - dog[s, y + 1, x - 1])
                    a[0, 2] = a[2, 0] = 0.25 * (dog[s + 1, y, x + 1] + dog[s - 1, y, x - 1]
                                                - dog[s - 1, y, x + 1] - dog[s + 1, y, x - 1])
                    a[1, 2] = a[2, 1] = 0.25 * (dog[s + 1, y + 1, x] + dog[s - 1, y - 1, x]
                                                - dog[s - 1, y + 1, x] - dog[s + 1, y - 1, x])
                    b = _solve3(a, g)
                    mx = 0
                    if b[0] > MOVE_OFFSET and x < w - 2:
                        mx = 1
                    elif b[0] < -MOVE_OFFSET and x > 1:
                        mx = -1
                    my = 0
                    if b[1] > MOVE_OFFSET and y < h - 2:
                        my = 1
                    elif b[1] < -MOVE_OFFSET and y > 1:
                        my = -1
                    if mx == 0 and my == 0:
                        break
                    x += mx
                    y += my
                # the derivatives and offset are those of the last position visited: VLFeat
                # moves at the start of a step, so a fifth move is followed by no new solve
                val = dog[s, y, x] + 0.5 * (g[0] * b[0] + g[1] * b[1] + g[2] * b[2])
                det = a[0, 0] * a[1, 1] - a[0, 1] * a[0, 1]
                tr = a[0, 0] + a[1, 1]
                score = tr * tr / det if det != 0.0 else -1.0
                xn = x + b[0]
                yn = y + b[1]
                if (abs(val) > threshold and 0.0 <= score < edge_max
                        and abs(b[0]) < MAX_OFFSET and abs(b[1]) < MAX_OFFSET
                        and abs(b[2]) < MAX_OFFSET and 0.0 <= xn <= w - 1
                        and 0.0 <= yn <= h - 1):
                    if n < out.shape[0]:
                        out[n, 0] = x
                        out[n, 1] = y
                        out[n, 2] = s
                        out[n, 3] = xn
                        out[n, 4] = yn
                        out[n, 5] = b[2]
                        out[n, 6] = val
                    n += 1
    return n


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _gradient(img, r, c):  # pragma: no cover
    """VLFeat's gradient at (r, c): central differences inside, one-sided at the border;
    (modulus, angle in 0-2 pi, y down)."""
    rows, cols = img.shape
    if c == 0:
        gx = img[r, 1] - img[r, 0]
    elif c == cols - 1:
        gx = img[r, c] - img[r, c - 1]
    else:
        gx = 0.5 * (img[r, c + 1] - img[r, c - 1])
    if r == 0:
        gy = img[1, c] - img[0, c]
    elif r == rows - 1:
        gy = img[r, c] - img[r - 1, c]
    else:
        gy = 0.5 * (img[r + 1, c] - img[r - 1, c])
    return math.sqrt(gx * gx + gy * gy), atan2_deg(gy, gx) * (math.pi / 180.0)


@njit(cache=True, nogil=True, fastmath=True)
def _orientations(img, x, y, sigma, out):  # pragma: no cover
    """VLFeat's ``vl_sift_calc_keypoint_orientations`` for a keypoint at (x, y) (refined, in
    the level's pixels) with ``sigma`` in the level's pixels, on its Gaussian level ``img``:
    36 bins filled bilinearly over a circular window of 1.5 sigma, smoothed six times, peaks
    above 80 % of the highest, interpolated.  The angles (radians, y down, ascending: as
    COLMAP takes them, its first two) into ``out``; returns how many (at most 4)."""
    n = ORI_HIST_BINS
    rows, cols = img.shape
    xi = int(x + 0.5)
    yi = int(y + 0.5)
    sigmaw = ORI_SIG_FCTR * sigma
    W = max(int(math.floor(3.0 * sigmaw)), 1)
    hist = np.zeros(n)
    if xi < 0 or xi > cols - 1 or yi < 0 or yi > rows - 1:
        return 0
    for ys in range(max(-W, -yi), min(W, rows - 1 - yi) + 1):
        for xs in range(max(-W, -xi), min(W, cols - 1 - xi) + 1):
            dx = xi + xs - x
            dy = yi + ys - y
            r2 = dx * dx + dy * dy
            if r2 >= W * W + 0.6:
                continue
            wgt = math.exp(-r2 / (2.0 * sigmaw * sigmaw))
            mod, ang = _gradient(img, yi + ys, xi + xs)
            fbin = n * ang / (2.0 * math.pi)
            b = int(math.floor(fbin - 0.5))
            rbin = fbin - b - 0.5
            hist[(b + n) % n] += (1.0 - rbin) * mod * wgt
            hist[(b + 1) % n] += rbin * mod * wgt
    for _ in range(6):
        prev = hist[n - 1]
        first = hist[0]
        for i in range(n - 1):
            newh = (prev + hist[i] + hist[i + 1]) / 3.0
            prev = hist[i]
            hist[i] = newh
        hist[n - 1] = (prev + hist[n - 1] + first) / 3.0
    maxh = hist.max()
    k = 0
    for i in range(n):
        h0 = hist[i]
        hm = hist[(i - 1 + n) % n]
        hp = hist[(i + 1) % n]
        if h0 > ORI_PEAK_RATIO * maxh and h0 > hm and h0 > hp:
            di = -0.5 * (hp - hm) / (hp + hm - 2.0 * h0)
            out[k] = 2.0 * math.pi * (i + di + 0.5) / n
            k += 1
            if k == 4:
                break
    return k


@njit(cache=True, nogil=True)
def _orientations_all(img, xs, ys, sigmas, out):  # pragma: no cover
    """:func:`_orientations` of each keypoint into the rows of ``out``; the counts."""
    counts = np.zeros(xs.shape[0], np.int64)
    for q in range(xs.shape[0]):
        counts[q] = _orientations(img, xs[q], ys[q], sigmas[q], out[q])
    return counts


#: the Gaussian levels keypoints sit on are kept for the descriptors up to this many pixels
#: in the doubled image (a 1024 px photo: 3.1 M, about 50 MB of levels); larger images have
#: them made again (:func:`pipeline.stages.sfm_sift.gaussian_levels`)
KEEP_LEVELS_MAX_PIXELS = 4_200_000


def detect(gray: NDArray[np.uint8], n_octaves: int = NUM_OCTAVES,
           levels_out: dict[tuple[int, int], Any] | None = None
           ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Keypoints of ``gray`` as OpenCV keypoints: rows (x, y, size, angle) in the image's
    pixels (OpenCV's ``pt``, ``size`` = 2 sigma, ``angle`` in degrees) and their packed
    ``octave`` (octave & 255 | layer << 8), one row per orientation.  ``levels_out``, when
    given and the doubled image has at most :data:`KEEP_LEVELS_MAX_PIXELS`, receives the
    Gaussian levels keypoints sit on, by (octave, layer)."""
    rows: list[NDArray[np.float64]] = []
    packed: list[NDArray[np.int64]] = []
    keep = levels_out is not None and 4 * gray.size <= KEEP_LEVELS_MAX_PIXELS
    for o, levels in octaves(gray, n_octaves):
        if keep:
            assert levels_out is not None
            for layer in range(1, LAYERS + 1):
                levels_out[(o, layer)] = levels[layer]
        dog = np.empty((len(levels) - 1, *levels[0].shape), np.float32)
        for i in range(len(levels) - 1):
            np.subtract(levels[i + 1], levels[i], out=dog[i])
        dog *= np.float32(1.0 / 255.0)  # VLFeat's grey levels 0-1
        cap = max(1024, dog[0].size // 64)
        out = np.empty((cap, 7))
        n = _extrema(dog, PEAK_THRESHOLD, EDGE_THRESHOLD, out)
        if n > cap:  # more extrema than room: once more with room for all
            out = np.empty((n, 7))
            n = _extrema(dog, PEAK_THRESHOLD, EDGE_THRESHOLD, out)
        found = out[:n]
        del dog
        scale = 2.0 ** o
        for layer in range(1, LAYERS + 1):
            at = found[found[:, 2] == layer]
            if not len(at):
                continue
            scl = SIGMA * 2.0 ** ((layer + at[:, 5]) / LAYERS)  # sigma in the octave's pixels
            angles = np.empty((len(at), 4))
            counts = _orientations_all(levels[layer], np.ascontiguousarray(at[:, 3]),
                                       np.ascontiguousarray(at[:, 4]), scl, angles)
            idx = np.repeat(np.arange(len(at)), counts)
            ang = angles[np.arange(4)[None, :] < counts[:, None]]  # row by row, in order
            # VLFeat's angle (y down) is OpenCV's keypoint angle, in degrees
            rows.append(np.column_stack([at[idx, 3] * scale, at[idx, 4] * scale,
                                         2.0 * scl[idx] * scale, np.degrees(ang) % 360.0]))
            packed.append(np.full(len(idx), (o & 255) | (layer << 8), np.int64))
    if not rows:
        return np.zeros((0, 4)), np.zeros(0, np.int64)
    return np.concatenate(rows), np.concatenate(packed)
