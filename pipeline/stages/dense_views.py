"""The dense stage's photos: the registered views of the model, their source views chosen by
co-visibility (:func:`select_sources`), the photos in grey levels on a depth map's grid (a
bounded cache of them), and each photo's depth range from the sparse points.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.stages.dense_workspace import DenseFailed

#: source views: shared points seen at less than this triangulation angle do not count
MIN_SOURCE_ANGLE_DEG = 1.0
#: ... and from this angle a shared point counts fully
GOOD_SOURCE_ANGLE_DEG = 5.0
#: the photo's depth range: the sparse points' 1st and 99th depth percentiles, widened by these
DEPTH_RANGE_WIDEN = (0.6, 1.5)


@dataclass
class View:
    """A registered, undistorted photo: intrinsics (full size), pose, sparse depths."""

    name: str
    image_id: int
    K: NDArray[np.float64]
    width: int
    height: int
    R: NDArray[np.float64]  # cam_from_world rotation
    t: NDArray[np.float64]
    centre: NDArray[np.float64]
    point_ids: NDArray[np.int64]


def read_views(rec) -> dict[int, View]:
    """The registered photos of a pycolmap ``Reconstruction`` by image id."""
    out = {}
    for iid, im in rec.images.items():
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        cfw = im.cam_from_world()
        ids = np.array([p.point3D_id for p in im.points2D if p.has_point3D()], dtype=np.int64)
        out[iid] = View(im.name, iid, np.asarray(cam.calibration_matrix(), dtype=float),
                         int(cam.width), int(cam.height),
                         np.asarray(cfw.rotation.matrix(), dtype=float),
                         np.asarray(cfw.translation, dtype=float),
                         np.asarray(im.projection_center(), dtype=float), ids)
    return out


def select_sources(views: dict[int, View], points: dict[int, NDArray], ref: int, n: int
                   ) -> list[int]:
    """Up to ``n`` source views of photo ``ref`` by co-visibility: each shared sparse point
    adds min(angle / GOOD_SOURCE_ANGLE_DEG, 1)^2 x min(ratio, 1 / ratio)^2 (triangulation angle,
    ratio of the two distances to the point; nothing below MIN_SOURCE_ANGLE_DEG), then the
    views are taken greedily, each candidate's score scaled by (3 - cos) / 4 of the smallest
    angle between its baseline and those already taken (a second photo on the same side
    counts half)."""
    v0 = views[ref]
    ids = v0.point_ids
    if not len(ids):
        return []
    ids = np.unique(ids)
    X = np.array([points[i] for i in ids])
    a = X - v0.centre
    la = np.linalg.norm(a, axis=1)
    score: dict[int, float] = {}
    lo = math.radians(MIN_SOURCE_ANGLE_DEG)
    for j, vj in views.items():
        if j == ref:
            continue
        _, m, _ = np.intersect1d(ids, vj.point_ids, assume_unique=False, return_indices=True)
        if not len(m):
            continue
        b = X[m] - vj.centre
        lb = np.linalg.norm(b, axis=1)
        cosang = np.clip(np.sum(a[m] * b, axis=1) / np.maximum(la[m] * lb, 1e-30), -1.0, 1.0)
        ang = np.arccos(cosang)
        w = np.minimum(ang / math.radians(GOOD_SOURCE_ANGLE_DEG), 1.0) ** 2
        ratio = lb / np.maximum(la[m], 1e-30)
        w *= np.minimum(ratio, 1.0 / np.maximum(ratio, 1e-30)) ** 2
        w[ang < lo] = 0.0
        total = float(w.sum())
        if total > 0:
            score[j] = total
    dirs = {}
    for j in score:
        d = views[j].centre - v0.centre
        dirs[j] = d / max(float(np.linalg.norm(d)), 1e-30)
    chosen: list[int] = []
    while len(chosen) < min(n, len(score)):
        best, best_v = -1, -1.0
        for j in sorted(score):
            if j in chosen:
                continue
            sim = max((float(dirs[j] @ dirs[k]) for k in chosen), default=-1.0)
            v = score[j] * (3.0 - sim) / 4.0
            if v > best_v:
                best, best_v = j, v
        chosen.append(best)
    return chosen


def map_size(view: View, max_size: int) -> tuple[int, int]:
    """(width, height) of the photo's depth map: the longest side at most ``max_size`` px."""
    s = min(1.0, max_size / max(view.width, view.height))
    return max(8, int(round(view.width * s))), max(8, int(round(view.height * s)))


def scaled_K(view: View, size: tuple[int, int]) -> NDArray[np.float64]:
    """The photo's intrinsics scaled to a map of ``size`` (width, height)."""
    K = view.K.copy()
    K[0] *= size[0] / view.width
    K[1] *= size[1] / view.height
    return K


def _grey_on_grid(path: Path, view: View, size: tuple[int, int]) -> NDArray[np.float32]:
    """The photo in grey levels 0..1 on the depth map's grid: element (i, j) is the image at
    the point (j, i) of the scaled camera (COLMAP's continuous coordinates, whose pixel centres
    are at +0.5), low-passed before it is shrunk."""
    import cv2  # heavy: imported where it is used

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DenseFailed(f"{path}: cannot read the undistorted photo")
    img = img.astype(np.float32) * np.float32(1.0 / 255.0)
    sx, sy = size[0] / img.shape[1], size[1] / img.shape[0]
    if sx < 1.0 or sy < 1.0:
        sig = 0.5 * math.sqrt(max(1.0 / min(sx, sy) ** 2 - 1.0, 0.0))
        img = cv2.GaussianBlur(img, (0, 0), sig)
    M = np.array([[1.0 / sx, 0.0, -0.5], [0.0, 1.0 / sy, -0.5]])
    return np.asarray(cv2.warpAffine(img, M, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_REPLICATE), dtype=np.float32)


class ImageCache:
    """Prepared photos, the most recent ``size`` kept (bounded memory)."""

    def __init__(self, folder: Path, size: int) -> None:
        self.folder = folder
        self.size = size
        self.items: OrderedDict[tuple[str, tuple[int, int]], NDArray[np.float32]] = \
            OrderedDict()

    def get(self, view: View, size: tuple[int, int]) -> NDArray[np.float32]:
        k = (view.name, size)
        if k in self.items:
            self.items.move_to_end(k)
            return self.items[k]
        img = _grey_on_grid(self.folder / view.name, view, size)
        self.items[k] = img
        while len(self.items) > self.size:
            self.items.popitem(last=False)
        return img


def depth_range(view: View, points: dict[int, NDArray]) -> tuple[float, float] | None:
    """The photo's depth range from the sparse points it sees (None with fewer than 5)."""
    if len(view.point_ids) < 5:
        return None
    X = np.array([points[i] for i in view.point_ids])
    z = X @ view.R[2] + view.t[2]
    z = z[z > 0]
    if len(z) < 5:
        return None
    lo, hi = np.percentile(z, [1.0, 99.0])
    return float(lo * DEPTH_RANGE_WIDEN[0]), float(hi * DEPTH_RANGE_WIDEN[1])
