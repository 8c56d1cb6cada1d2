"""Ground control points for simulated projects: surveyed points on the ground, marked in the
photos that see them as a person marks them (the true projection plus pixel noise), written
as OpenDroneMap's ``gcp_list.txt`` (:func:`pipeline.io.control_points.write_odm`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pymap3d
from numpy.typing import NDArray

from pipeline.io.control_points import ControlMark, ControlPoint
from pipeline.simulate.render import Plane, distort_normalized

#: a mark lies at least this far inside the image, px
MARGIN_PX = 8.0


def _occluded(c: NDArray[np.float64], x: NDArray[np.float64], planes: Sequence[Plane]) -> bool:
    """Whether a plane other than the point's own (the ground) cuts the segment c -> x."""
    d = x - c
    for pl in planes:
        if pl.kind == "ground":
            continue
        n = pl.normal
        den = float(d @ n)
        if abs(den) < 1e-12:
            continue
        lam = float((pl.origin_enu_m - c) @ n) / den
        if not 1e-6 < lam < 1.0 - 1e-6:
            continue
        r = c + lam * d - pl.origin_enu_m
        if 0 <= r @ pl.axis_a <= pl.size_a_m and 0 <= r @ pl.axis_b <= pl.size_b_m:
            return True
    return False


def mark_points(candidates_enu_m: NDArray[np.float64], names: Sequence[str],
                world_from_camera: NDArray[np.float64], centres_enu_m: NDArray[np.float64],
                K: NDArray[np.float64], size_px: tuple[int, int], planes: Sequence[Plane],
                origin: tuple[float, float, float], *, count: int, mark_px: float,
                rng: np.random.Generator, min_photos: int = 2, survey_sigma_m: float = 0.0,
                radial_k1: float = 0.0) -> list[ControlPoint]:
    """Up to ``count`` of the candidate points (ENU about ``origin`` = lat, lon, h) that at
    least ``min_photos`` photos see (in front, inside the image, not behind a facade), spread
    over the candidates in their order, each with its true geodetic position and its marks:
    the projection (``K``, COLMAP pixels, through the radial distortion ``radial_k1`` of
    COLMAP's SIMPLE_RADIAL model) plus ``mark_px`` Gaussian noise; the
    surveyed position is the truth plus ``survey_sigma_m`` Gaussian noise per axis."""
    w, h = size_px
    seen = []
    for k, x in enumerate(np.asarray(candidates_enu_m, dtype=float)):
        marks = []
        for name, R, c in zip(names, world_from_camera, centres_enu_m, strict=True):
            xc = R.T @ (x - c)
            if xc[2] <= 0.1:
                continue
            xd, yd = distort_normalized(xc[0] / xc[2], xc[1] / xc[2], radial_k1)
            u, v = (K @ [float(xd), float(yd), 1.0])[:2]
            if not (MARGIN_PX <= u <= w - MARGIN_PX and MARGIN_PX <= v <= h - MARGIN_PX):
                continue
            if _occluded(c, x, planes):
                continue
            marks.append((name, float(u), float(v)))
        if len(marks) >= min_photos:
            seen.append((k, x, marks))
    if not seen:
        return []
    pick = np.unique(np.linspace(0, len(seen) - 1, min(count, len(seen))).round().astype(int))
    out = []
    for j in pick:
        k, x, marks = seen[int(j)]
        lat, lon, hh = pymap3d.enu2geodetic(*(x + survey_sigma_m * rng.normal(size=3)),
                                            *origin)
        noisy = [ControlMark(n, u + mark_px * float(rng.normal()),
                             v + mark_px * float(rng.normal())) for n, u, v in marks]
        out.append(ControlPoint(f"gcp{k}", float(lat), float(lon), float(hh), noisy))
    return out
