"""Procedural, non-repeating surface textures for the simulated photos, evaluated where each
ray lands: multi-octave value noise plus stamped discs, rings, bars and text-like glyph rows, all
from an integer hash of the lattice cell and the surface's seed, so SIFT finds distinctive
features and no texture memory is needed.  Octaves and stamps finer than about two pixels at the
hit point fade out (cheap anti-aliasing), so the same patch looks alike from near and far.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: value-noise octaves: wavelength (m) and amplitude
_OCTAVE_WAVELENGTH_M = 6.0 / 2.5 ** np.arange(8)
_OCTAVE_AMPLITUDE = 0.88 ** np.arange(8)
#: stamp layers: cell size (m) and the share of cells that carry a mark
_STAMP_CELL_M = (2.4, 1.1, 0.5, 0.23, 0.105, 0.048)
_STAMP_PRESENCE = 0.85
#: share of each noise octave pushed to sharp-edged patches (a soft threshold at 0.5)
_OCTAVE_SHARPEN = 0.35
#: the 256 directions a bar can take (one hash byte)
_COS_TABLE = np.cos(np.pi * np.arange(256) / 256).astype(np.float32)
_SIN_TABLE = np.sin(np.pi * np.arange(256) / 256).astype(np.float32)

_P1, _P2 = np.uint32(0x9E3779B1), np.uint32(0x85EBCA77)


def _mix32(h: NDArray[np.uint32]) -> NDArray[np.uint32]:
    """A 32-bit integer finaliser (lowbias32), in place."""
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h


def _unit(h: NDArray[np.uint32], byte: int) -> NDArray[np.float32]:
    """One byte of a hash as a number in [0, 1)."""
    return h.view(np.uint8)[byte::4] * np.float32(1 / 256)


def _lattice(v: NDArray[np.float32]) -> tuple[NDArray[np.uint32], NDArray[np.float32]]:
    """Integer cell (as uint32 bits) and position within the cell of coordinates in cells."""
    f = np.floor(v)
    return f.astype(np.int32).view(np.uint32), v - f


def _value_noise(x: NDArray[np.float32], y: NDArray[np.float32],
                 seed: NDArray[np.uint32]) -> NDArray[np.float32]:
    """Value noise in [0, 1) with unit wavelength: hashed lattice values, smoothly interpolated."""
    ix, tx = _lattice(x)
    iy, ty = _lattice(y)
    hx0 = ix * _P1
    hx1 = hx0 + _P1
    hy0 = (iy * _P2) ^ seed
    hy1 = ((iy + np.uint32(1)) * _P2) ^ seed
    v00 = _mix32(hx0 ^ hy0).astype(np.float32)
    v10 = _mix32(hx1 ^ hy0).astype(np.float32)
    v01 = _mix32(hx0 ^ hy1).astype(np.float32)
    v11 = _mix32(hx1 ^ hy1).astype(np.float32)
    u = tx * tx * (3 - 2 * tx)  # u = 3t^2 - 2t^3
    w = ty * ty * (3 - 2 * ty)
    a = v00 + u * (v10 - v00)
    b = v01 + u * (v11 - v01)
    return (a + w * (b - a)) * np.float32(1 / 2**32)


def _fade(ratio: NDArray[np.float32], lo: float, hi: float) -> NDArray[np.float32]:
    """0 below lo, 1 above hi, smooth in between (ratio = feature size / pixel footprint)."""
    x = np.clip((ratio - np.float32(lo)) * np.float32(1 / (hi - lo)), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _stamp_layer(x: NDArray[np.float32], y: NDArray[np.float32], seed: NDArray[np.uint32],
                 cell_m: float, pixels_per_cell: NDArray[np.float32], n_glyph: int
                 ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """One layer of marks, at most one per cell of size cell_m: a disc, a ring, a bar (all as a
    capsule's signed distance, in cell units) or a row of glyphs (drawn on the first n_glyph
    points only: the others are too far for them).  Returns the coverage alpha in [0, 1] and
    the mark's intensity."""
    ix, lx = _lattice(x * np.float32(1.0 / cell_m))
    iy, ly = _lattice(y * np.float32(1.0 / cell_m))
    h1 = _mix32((ix * _P1) ^ (iy * _P2) ^ seed)
    h2 = _mix32(h1 ^ np.uint32(0x68E31DA4))
    present = _unit(h1, 0) < _STAMP_PRESENCE
    kind = h1.view(np.uint8)[1::4] & np.uint8(3)  # 0 disc, 1 ring, 2 bar, 3 glyphs
    is_bar = kind == 2
    cy = 0.32 + 0.36 * _unit(h1, 3)
    dx, dy = lx - (0.32 + 0.36 * _unit(h1, 2)), ly - cy
    size = _unit(h2, 0)
    direction = h2.view(np.uint8)[1::4]
    c, s = _COS_TABLE[direction], _SIN_TABLE[direction]
    along = np.abs(dx * c + dy * s)
    across = dy * c - dx * s
    half_length = np.where(is_bar, 0.1 + 0.2 * size, np.float32(0.0))
    radius = np.where(is_bar, 0.02 + 0.05 * size, 0.08 + 0.22 * size)
    along = np.maximum(along - half_length, 0.0)
    sdf = np.sqrt(along * along + across * across) - radius  # capsule
    sdf = np.where(kind == 1, np.abs(sdf + 0.3 * radius) - 0.3 * radius, sdf)  # ring
    alpha = np.clip(0.5 - sdf * pixels_per_cell, 0.0, 1.0)
    # glyph rows: 6 characters of 3x5 bits (one hash each) on a band across the cell
    glyph = kind == 3
    g = slice(0, n_glyph)
    if n_glyph > 0:
        col = np.floor((lx[g] - np.float32(0.08)) * np.float32(24 / 0.84)).astype(np.int32)
        row = np.floor((dy[g] + np.float32(0.09)) * np.float32(5 / 0.18)).astype(np.int32)
        inside = (col >= 0) & (col < 24) & (row >= 0) & (row < 5) & (col % 4 != 3)
        slot = np.clip(col // 4, 0, 5).astype(np.uint32)
        hg = _mix32(h2[g] ^ (slot * np.uint32(0x27D4EB2F)))
        bit_index = (np.clip(col % 4, 0, 2) * 5 + np.clip(row, 0, 4)).astype(np.uint32)
        on = inside & (((hg >> bit_index) & np.uint32(1)) == 1)
        text_alpha = on * _fade(pixels_per_cell[g], 60.0, 120.0)
        alpha[g] = np.where(glyph[g], text_alpha, alpha[g])
    alpha[n_glyph:] *= ~glyph[n_glyph:]
    alpha *= present * _fade(pixels_per_cell, 6.0, 12.0)
    value = np.where(_unit(h2, 2) < 0.5, 0.04 + 0.2 * _unit(h2, 3), 0.75 + 0.22 * _unit(h2, 3))
    return alpha, value


def _texture_sorted(x: NDArray[np.float32], y: NDArray[np.float32], seed: NDArray[np.uint32],
                    footprint_m: NDArray[np.float32]) -> NDArray[np.float32]:
    """:func:`texture_grey` of points sorted by footprint: each finer layer needs only a prefix."""
    total = np.zeros(x.shape, dtype=np.float32)
    for k, (lam, amp) in enumerate(zip(_OCTAVE_WAVELENGTH_M, _OCTAVE_AMPLITUDE, strict=True)):
        n = int(np.searchsorted(footprint_m, lam / 2.0))  # fade(lam / footprint) > 0
        if n == 0:
            break
        sl = slice(0, n)
        w = _fade(np.float32(lam) / footprint_m[sl], 2.0, 4.0) * np.float32(amp)
        v = _value_noise(x[sl] * np.float32(1.0 / lam), y[sl] * np.float32(1.0 / lam),
                         seed[sl] ^ np.uint32((0x1F123BB5 * (k + 1)) & 0xFFFFFFFF))
        # sharpen each octave on its own (a nonlinearity of the sum would make the pattern
        # depend on which octaves the distance lets through, and features would drift)
        v += np.float32(_OCTAVE_SHARPEN) * (_fade(v, 0.4, 0.6) - v)
        total[sl] += w * (v - np.float32(0.5))
    grey = np.float32(0.5) + np.float32(1.5 / np.sqrt(np.sum(_OCTAVE_AMPLITUDE**2))) * total
    for k, cell in enumerate(_STAMP_CELL_M):
        n = int(np.searchsorted(footprint_m, cell / 6.0))  # fade(cell / footprint) > 0
        if n == 0:
            break
        sl = slice(0, n)
        n_glyph = int(np.searchsorted(footprint_m, cell / 60.0))
        alpha, value = _stamp_layer(x[sl], y[sl],
                                    seed[sl] ^ np.uint32((0x2545F491 * (k + 7)) & 0xFFFFFFFF),
                                    cell, np.float32(cell) / footprint_m[sl], n_glyph)
        grey[sl] += alpha * (value - grey[sl])
    return np.clip(grey, 0.0, 1.0)


def texture_grey(x: ArrayLike, y: ArrayLike, seed: ArrayLike, footprint_m: ArrayLike,
                 chunk: int = 32768) -> NDArray[np.float32]:
    """Grey level in [0, 1] at surface coordinates (x, y), metres, of the surfaces with the given
    seeds; footprint_m is the size of a pixel there, m (features below ~2 px fade out).  Works
    on chunks that stay in the cache (numpy temporaries of a whole image are ~3x slower)."""
    footprint_m = np.asarray(footprint_m, dtype=np.float32)
    order = np.argsort(footprint_m, kind="stable")
    xs = np.asarray(x, dtype=np.float32)[order]
    ys = np.asarray(y, dtype=np.float32)[order]
    seeds = np.asarray(seed, dtype=np.uint32)[order]
    fs = footprint_m[order]
    grey = np.empty(fs.shape, dtype=np.float32)
    for i in range(0, fs.size, chunk):
        sl = slice(i, i + chunk)
        grey[sl] = _texture_sorted(xs[sl], ys[sl], seeds[sl], fs[sl])
    out = np.empty_like(grey)
    out[order] = grey
    return out

