"""World up from the vertical edges in a photo of buildings: the direction of their vanishing
point, in the camera's axes.

Walls, doors, window frames and lamp posts are vertical, so their image lines meet at the
vertical vanishing point, and the ray to that point is the world's up seen from the camera,
independent of any sensor.  That makes it the oracle of the photos' levelling on real street
photos (tests/pipeline/stages/test_priors.py, benchmarks/bench_levelling.py): an accelerometer
vector or a fused camera whose up disagrees with its own photo's verticals by more than a
couple of degrees is wrong.

Segments come from OpenCV's line segment detector; those longer than ``MIN_SEGMENT_SHARE`` of
the image width and within ``MAX_TILT_DEG`` of the image's vertical are kept; RANSAC on pairs
finds the point most of their length points at (``INLIER_DEG``), and the inliers' least-squares
point (each weighted by its length) is returned.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: segments at least this share of the image width long ...
MIN_SEGMENT_SHARE = 0.04
#: ... and within this of the image's vertical, degrees
MAX_TILT_DEG = 25.0
#: a segment points at a vanishing point when the line from its midpoint to the point is
#: within this of its direction, degrees
INLIER_DEG = 1.0
#: RANSAC draws of segment pairs
RANSAC_DRAWS = 300
#: the fewest inlier segments for an answer
MIN_INLIERS = 8


@dataclass
class VerticalLines:
    """The up of a photo's verticals: ``up`` (unit, camera axes: x right, y down, z forward)
    and how many segments (of how many candidates) meet there."""

    up: NDArray[np.float64]
    inliers: int
    candidates: int


def vertical_up(grey: NDArray[np.uint8], focal_px: float,
                cam_from_img: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
                seed: int = 0) -> VerticalLines | None:
    """The world's up in camera axes from the vertical lines of ``grey`` (an upright photo:
    its verticals run along the image's columns), or None with fewer than ``MIN_INLIERS``.

    ``cam_from_img`` maps (n, 2) pixels to (n, 2) normalised camera coordinates (undistorted,
    e.g. a pycolmap camera's ``cam_from_img`` at the image's size); without it a pinhole of
    ``focal_px`` about the image centre."""
    import cv2  # heavy: imported where it is used

    h, w = grey.shape[:2]
    found = cv2.createLineSegmentDetector().detect(grey)[0]
    if found is None:
        return None
    seg = found.reshape(-1, 4).astype(float)
    d = seg[:, 2:] - seg[:, :2]
    length = np.hypot(d[:, 0], d[:, 1])
    tilt = np.degrees(np.arctan2(np.abs(d[:, 0]), np.abs(d[:, 1])))
    keep = (length > MIN_SEGMENT_SHARE * w) & (tilt < MAX_TILT_DEG)
    seg, length = seg[keep], length[keep]
    if len(seg) < MIN_INLIERS:
        return None
    if cam_from_img is None:
        def cam_from_img(px: NDArray[np.float64]) -> NDArray[np.float64]:
            return (px - [w / 2.0, h / 2.0]) / focal_px
    a = np.column_stack([cam_from_img(seg[:, :2]), np.ones(len(seg))])
    b = np.column_stack([cam_from_img(seg[:, 2:]), np.ones(len(seg))])
    lines = np.cross(a, b)
    lines /= np.linalg.norm(lines, axis=1)[:, None]
    mid, along = (a + b) / 2.0, (b - a)[:, :2]
    along /= np.linalg.norm(along, axis=1)[:, None]
    cos_in = np.cos(np.radians(INLIER_DEG))
    rng = np.random.default_rng(seed)
    best = np.zeros(len(seg), dtype=bool)
    for _ in range(RANSAC_DRAWS):
        i, j = rng.choice(len(seg), 2, replace=False)
        v = np.cross(lines[i], lines[j])
        toward = v[:2] - mid[:, :2] * v[2]  # from each midpoint toward the point
        toward /= np.linalg.norm(toward, axis=1)[:, None] + 1e-30
        inl = np.abs(np.sum(toward * along, axis=1)) > cos_in
        if (inl * length).sum() > (best * length).sum():
            best = inl
    if best.sum() < MIN_INLIERS:
        return None
    v = np.linalg.svd(lines[best] * length[best][:, None])[2][-1]
    v = v / np.linalg.norm(v) * (-1.0 if v[1] > 0 else 1.0)  # toward the image's top
    return VerticalLines(v, int(best.sum()), int(len(seg)))
