"""Exact nearest-neighbour matching of SIFT descriptors with COLMAP's rules, for the OpenCV
front end (:mod:`pipeline.stages.sfm_frontend`).

One photo against its partners at once: one matrix product of the uint8 descriptors (as
float32) per block of up to :data:`MAX_BLOCK_CELLS` descriptor pairs, then per row and column
the best and second best score (:func:`_top2`, numba).  COLMAP's SIFT matching rules decide:
the angle ``acos(d1 . d2 / 512^2)`` at most :data:`MAX_DISTANCE`, Lowe's ratio
:data:`MAX_RATIO` both ways, a mutual check.  The integer dot products are exact in float32
(sums below 2^24), so the matches do not depend on the BLAS, its threads or the order.
"""

from __future__ import annotations

import threading

import numpy as np
from numba import njit
from numpy.typing import NDArray

#: COLMAP's SIFT matching defaults (SiftMatchingOptions): angle between descriptors, ratio
MAX_DISTANCE = 0.7
MAX_RATIO = 0.8
#: COLMAP's cap on the matches of a pair (FeatureMatchingOptions.max_num_matches)
MAX_NUM_MATCHES = 32768
#: COLMAP's uint8 descriptors are round(512 x) of unit vectors: dot products scale by 512^2
DESCRIPTOR_SCALE = 512.0
#: descriptor pairs (rows x columns) of one matrix product; 16 M float32 = 64 MB per worker
MAX_BLOCK_CELLS = 1 << 24

#: lanes of the row search in :func:`_top2` (one AVX-512 register of float32)
_LANES = 16


@njit(cache=True, nogil=True, fastmath=True)
def _top2(S, offsets, r_best, r_second, r_idx, c_best, c_second, c_idx):  # pragma: no cover
    """Per row and partner segment (columns ``offsets[k]:offsets[k+1]``) the best and second
    best score and the best column (relative to the segment, -1 for an empty one); per column
    the best and second best score and the best row.  Ties keep the lowest index (as argmax).
    The row search runs in :data:`_LANES` interleaved lanes and the column update along the
    row, so that both vectorise."""
    n1, n2 = S.shape
    nseg = offsets.shape[0] - 1
    lb = np.empty(_LANES, np.float32)
    ls = np.empty(_LANES, np.float32)
    li = np.empty(_LANES, np.int32)  # int32 indices: the lanes vectorise as the float32 scores
    for j in range(n2):
        c_best[j] = -1.0
        c_second[j] = -1.0
        c_idx[j] = -1
    for i in range(n1):
        row = S[i]
        ii = np.int32(i)
        for j in range(n2):
            v = row[j]
            cb = c_best[j]
            c_second[j] = max(c_second[j], min(v, cb))
            c_idx[j] = ii if v > cb else c_idx[j]
            c_best[j] = max(cb, v)
        for k in range(nseg):
            lo = offsets[k]
            hi = offsets[k + 1]
            for lane in range(_LANES):
                lb[lane] = -1.0
                ls[lane] = -1.0
                li[lane] = -1
            end = lo + (hi - lo) // _LANES * _LANES
            for j0 in range(lo, end, _LANES):
                for lane in range(_LANES):
                    v = row[j0 + lane]
                    b = lb[lane]
                    ls[lane] = max(ls[lane], min(v, b))
                    li[lane] = np.int32(j0 + lane) if v > b else li[lane]
                    lb[lane] = max(b, v)
            b = np.float32(-1.0)
            s = np.float32(-1.0)
            bi = -1
            for j in range(end, hi):
                v = row[j]
                s = max(s, min(v, b))
                if v > b:
                    bi = j
                b = max(b, v)
            for lane in range(_LANES):  # merge the lanes: the lowest index among equal bests
                v = lb[lane]
                if li[lane] >= 0 and (v > b or (v == b and (bi < 0 or li[lane] < bi))):
                    s = max(s, b)
                    b = v
                    bi = li[lane]
                else:
                    s = max(s, v)
                s = max(s, ls[lane])
            r_best[k, i] = b
            r_second[k, i] = s
            r_idx[k, i] = bi - lo if bi >= 0 else -1


def _angle(dot: NDArray[np.float32]) -> NDArray[np.float64]:
    """COLMAP's descriptor distance: the angle between the unit vectors (a missing second best
    counts as orthogonal)."""
    x = np.clip(dot.astype(np.float64) / DESCRIPTOR_SCALE**2, 0.0, 1.0)
    return np.arccos(x)


def _passes(best: NDArray[np.float32], second: NDArray[np.float32]) -> NDArray[np.bool_]:
    """COLMAP's one-way test: best angle within MAX_DISTANCE and below MAX_RATIO x second."""
    d1, d2 = _angle(best), _angle(second)
    return (best >= 0) & (d1 <= MAX_DISTANCE) & (d1 < MAX_RATIO * d2)


_scratch = threading.local()


def match_block(d1: NDArray[np.float32], partners: list[NDArray[np.float32]]
                ) -> list[NDArray[np.uint32]]:
    """Matches (k, 2) of ``d1`` against each partner: exact nearest neighbours of the uint8
    descriptors (as float32), COLMAP's distance and ratio tests both ways, mutual check."""
    n1 = d1.shape[0]
    sizes = [p.shape[0] for p in partners]
    empty = np.zeros((0, 2), np.uint32)
    if n1 == 0 or sum(sizes) == 0:
        return [empty for _ in partners]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    total = int(offsets[-1])
    # one scratch matrix per thread, reused: a fresh 64 MB array costs its page faults anew
    buf = getattr(_scratch, "buf", None)
    if buf is None or buf.size < n1 * total:
        buf = _scratch.buf = np.empty(max(n1 * total, MAX_BLOCK_CELLS), np.float32)
    S = buf[:n1 * total].reshape(n1, total)
    np.matmul(d1, np.concatenate(partners).T, out=S)  # integer dot products, exact in float32
    nseg = len(partners)
    r_best = np.empty((nseg, n1), np.float32)
    r_second = np.empty((nseg, n1), np.float32)
    r_idx = np.empty((nseg, n1), np.int64)
    c_best = np.empty(S.shape[1], np.float32)
    c_second = np.empty(S.shape[1], np.float32)
    c_idx = np.empty(S.shape[1], np.int32)
    _top2(S, offsets, r_best, r_second, r_idx, c_best, c_second, c_idx)
    col_ok = _passes(c_best, c_second)
    out = []
    for k in range(nseg):
        if sizes[k] == 0:
            out.append(empty)
            continue
        ok = _passes(r_best[k], r_second[k])
        rows = np.nonzero(ok)[0]
        cols = r_idx[k, rows]
        g = cols + offsets[k]
        mutual = col_ok[g] & (c_idx[g] == rows)
        m = np.column_stack([rows[mutual], cols[mutual]]).astype(np.uint32)
        out.append(m[:MAX_NUM_MATCHES])
    return out
