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
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.photos.heic import is_heif
from pipeline.photos.write import heif_stored_pixels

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
                seed: int = 0, up_hint: tuple[float, float, float] = (0.0, -1.0, 0.0)
                ) -> VerticalLines | None:
    """The world's up in camera axes from the vertical lines of ``grey``, or None with fewer
    than ``MIN_INLIERS``.

    ``up_hint`` is roughly where up lies in the camera's axes (an orientation flag's up: the
    default, the image's top, is an upright photo's, whose verticals run along its columns;
    (+-1, 0, 0), a photo stored sideways, whose verticals run along its rows); the answer
    points its way.  ``cam_from_img`` maps (n, 2) pixels to (n, 2) normalised camera
    coordinates (undistorted, e.g. a pycolmap camera's ``cam_from_img`` at the image's size);
    without it a pinhole of ``focal_px`` about the image centre."""
    h, w = grey.shape[:2]
    to_cam = cam_from_img if cam_from_img is not None else \
        (lambda px: (px - [w / 2.0, h / 2.0]) / focal_px)
    if abs(up_hint[0]) > abs(up_hint[1]):  # sideways: find the rows' lines on the transpose
        got = _vertical_up(np.ascontiguousarray(grey.T),
                           lambda px: np.asarray(to_cam(px[:, ::-1]))[:, ::-1], seed)
        if got is not None:
            got.up = got.up[[1, 0, 2]]
    else:
        got = _vertical_up(grey, to_cam, seed)
    if got is not None and got.up @ np.asarray(up_hint) < 0:
        got.up = -got.up
    return got


def _vertical_up(grey: NDArray[np.uint8],
                 cam_from_img: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                 seed: int) -> VerticalLines | None:
    """vertical_up on an image whose verticals run along its columns (unsigned: the caller
    points it up)."""
    import cv2  # heavy: imported where it is used

    w = grey.shape[1]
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
    return VerticalLines(v / np.linalg.norm(v), int(best.sum()), int(len(seg)))


#: a photo's lines make an up prior (pipeline.stages.priors) with at least this many inlier
#: segments ...
PRIOR_MIN_INLIERS = 12
#: ... when they put its optical axis within this of the horizon (beyond it, toward the
#: ground or the sky, image columns are no longer near the verticals' images), degrees ...
PRIOR_MAX_PITCH_DEG = 40.0
#: ... and within this of the orientation flag's up, degrees
PRIOR_MAX_FROM_FLAG_DEG = 60.0
#: the photos are read at most this large (long side, px) for their lines
PRIOR_MAX_SIDE_PX = 1024


def _stored_grey(path: str) -> NDArray[np.uint8] | None:
    """The photo's stored pixel grid (before its orientation flag: SfM's grid) in grey, decoded
    towards ``PRIOR_MAX_SIDE_PX`` where the JPEG decoder can reduce; HEIC/HEIF through
    pillow-heif; None when it cannot be decoded."""
    import cv2  # heavy: imported where it is used
    from PIL import Image  # heavy: as cv2

    if is_heif(path):
        try:
            stored = heif_stored_pixels(path)[0]
        except BadInputError:
            return None
        return np.asarray(cv2.cvtColor(stored, cv2.COLOR_RGB2GRAY) if stored.ndim == 3
                          else stored, dtype=np.uint8)
    try:
        with Image.open(path) as im:  # the header only: how much the decode may reduce
            long_side = max(im.size)
    except (OSError, ValueError):
        return None
    reduce = max((f for f in (1, 2, 4, 8) if long_side / f >= PRIOR_MAX_SIDE_PX), default=1)
    flag = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
            4: cv2.IMREAD_REDUCED_GRAYSCALE_4, 8: cv2.IMREAD_REDUCED_GRAYSCALE_8}[reduce]
    grey = cv2.imread(str(path), flag | cv2.IMREAD_IGNORE_ORIENTATION)
    return None if grey is None else np.asarray(grey, dtype=np.uint8)


def photo_lines_up(path: str, camera: Any, up_hint: tuple[float, float, float]
                   ) -> NDArray[np.float64] | None:
    """The up prior of a photo's vertical lines (:func:`vertical_up` through its SfM camera,
    a pycolmap ``Camera``, at a reduced size), or None when the photo has too few of them, or
    they would put it pitched beyond ``PRIOR_MAX_PITCH_DEG`` or turned beyond
    ``PRIOR_MAX_FROM_FLAG_DEG`` from its orientation flag."""
    import cv2  # heavy: imported where it is used

    grey = _stored_grey(path)
    if grey is None:
        return None
    long_side = max(grey.shape[:2])
    if long_side > PRIOR_MAX_SIDE_PX:
        k = PRIOR_MAX_SIDE_PX / long_side
        grey = np.asarray(cv2.resize(grey, (round(grey.shape[1] * k), round(grey.shape[0] * k)),
                                     interpolation=cv2.INTER_AREA), dtype=np.uint8)
    s = float(camera.width) / grey.shape[1]

    def to_cam(px: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(camera.cam_from_img(np.asarray(px, dtype=float) * s))

    got = vertical_up(grey, float(camera.params[0]) / s, to_cam, up_hint=up_hint)
    if got is None or got.inliers < PRIOR_MIN_INLIERS:
        return None
    if abs(np.degrees(np.arcsin(np.clip(got.up[2], -1.0, 1.0)))) > PRIOR_MAX_PITCH_DEG:
        return None
    if np.degrees(np.arccos(np.clip(got.up @ np.asarray(up_hint), -1.0, 1.0))) > \
            PRIOR_MAX_FROM_FLAG_DEG:
        return None
    return got.up
