"""The ground under hand-held cameras in an SfM model (the scale rule of
:mod:`pipeline.stages.georef` for an unobservable scale): the RANSAC plane of the sparse points
below the cameras, level within the priors' accuracy."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: a ground plane's normal lies within this of the up the priors give, and within the
#: steepest street's slope plus three sigmas of those priors (a flight of steps in front of
#: hand-held photos with accelerometer vectors is no ground under them)
GROUND_MAX_TILT_DEG = 40.0
GROUND_MAX_SLOPE_DEG = 15.0


def ground_plane(points: NDArray[np.float64], centres: NDArray[np.float64],
                 up: NDArray[np.float64], max_tilt_deg: float = GROUND_MAX_TILT_DEG,
                 seed: int = 0) -> tuple[NDArray[np.float64], NDArray[np.float64], int] | None:
    """The ground under the cameras in the SfM frame: the RANSAC plane with most inliers among
    the sparse points below the cameras' mean centre (along ``up``) whose normal lies within
    ``max_tilt_deg`` of ``up`` (facades, being vertical, do not qualify), refined by least
    squares on its inliers.  Inliers lie within 1 % of the points' median distance from the
    cameras.  Returns (unit normal pointing up, a point on the plane, inlier count), or None
    when fewer than 30 points (or 10 % of those below the cameras) support a plane."""
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    c0 = centres.mean(0)
    below = points[(points - c0) @ up < 0.0]
    if len(below) < 30:
        return None
    tau = 0.01 * float(np.median(np.linalg.norm(below - c0, axis=1)))
    rng = np.random.default_rng(seed)
    cos_max = float(np.cos(np.radians(max_tilt_deg)))
    trip = below[rng.integers(0, len(below), size=(400, 3))]
    n = np.cross(trip[:, 1] - trip[:, 0], trip[:, 2] - trip[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12 * max(float(np.max(norm)), 1e-300)
    n = n[ok] / norm[ok, None]
    n *= np.sign(n @ up)[:, None]
    keep = n @ up >= cos_max
    n, a = n[keep], trip[ok][keep, 0]
    if not len(n):
        return None
    sub = below if len(below) <= 3000 else below[rng.choice(len(below), 3000, replace=False)]
    counts = (np.abs(sub @ n.T - np.einsum("ij,ij->i", a, n)) < tau).sum(0)
    k = int(np.argmax(counts))
    inl = np.abs((below - a[k]) @ n[k]) < tau
    for _ in range(2):  # least squares on the inliers, then their inliers again
        if inl.sum() < 3:
            return None
        m = below[inl].mean(0)
        normal = np.linalg.svd(below[inl] - m, full_matrices=False)[2][2]
        normal *= np.sign(normal @ up) or 1.0
        inl = np.abs((below - m) @ normal) < tau
    count = int(inl.sum())
    if count < max(30, 0.1 * len(below)) or normal @ up < cos_max:
        return None
    return normal, m, count
