"""The OpenCV SfM front end: SIFT features and their matches written into a COLMAP database, for
pycolmap's geometric verification and mapper (``[sfm] extractor = "opencv"``).

Extraction, per photo:

* the cameras, images, frames and pose priors (EXIF GPS, gravity from the orientation flag) are
  made by ``pycolmap.import_images``, the same reader ``pycolmap.extract_features`` uses, so the
  intrinsics (EXIF focal length, one camera per model/size) are COLMAP's own (for large photos
  in a second process, beside the features: it decodes every photo whole);
* the JPEG is decoded reduced (``cv2.IMREAD_REDUCED_COLOR_2/4/8``: libjpeg scales the DCT,
  so a 12 MP photo is never decoded whole) by the largest factor that still gives at least the
  size COLMAP would extract at (``max_image_size`` on the long side, ``int(side * scale)`` as
  COLMAP rounds), turned grey as COLMAP turns it (Rec. 709 luma), then area-resized to exactly
  that size;
* the EXIF orientation is ignored (``IMREAD_IGNORE_ORIENTATION``), as COLMAP does: its camera is
  the stored pixel grid (an Orientation 6 photo stored 3024x4032 has a 3024x4032 camera, its
  keypoints in stored pixels) and the flag only sets the pose prior's gravity direction;
* keypoints found as COLMAP's SIFT (VLFeat) finds them (:mod:`pipeline.stages.sfm_detect`,
  :data:`DETECTOR`; OpenCV's ``SIFT.detect`` drops the extrema whose refinement does not settle
  within 0.5 px), capped at ``max_num_features`` as COLMAP caps its own SIFT
  (:func:`colmap_selection`: detections, the coarsest DoG levels first, two orientations each;
  OpenCV's ``nfeatures`` would cap descriptors by response instead),
  descriptors computed unrounded (:mod:`pipeline.stages.sfm_sift`: OpenCV's own descriptor
  at the same keypoints, bit for bit once rounded, but OpenCV rounds it to integers before
  handing it out), then RootSIFT (L1-normalised, square root) quantised as COLMAP quantises its
  own: ``min(round(512 x), 255)`` as uint8, one rounding after the square root;
* the first octave doubled as VLFeat doubles it (:data:`SIFT_PRECISE_UPSCALE`), so that the
  keypoints both detectors find are where COLMAP puts them; positions in COLMAP's convention
  (pixel centres at +0.5), scaled back to the camera's (the original photo's) pixels as COLMAP
  scales its own; ordered canonically (level, then position) so that the bytes do not depend
  on threads.

Matching, in blocks (:mod:`pipeline.stages.sfm_matching`): each photo against its partners at
once (one matrix product per block of up to ``MAX_BLOCK_CELLS`` descriptor pairs), exact
nearest neighbours on the uint8 descriptors with COLMAP's SIFT matching rules (angle
``acos(d1 . d2 / 512^2)`` at most 0.7, Lowe's ratio 0.8 both ways, mutual check).  The integer
dot products are exact in float32 (sums below 2^24), so the matches do not depend on the BLAS,
its threads or the order.  The pairs come from :func:`pipeline.stages.sfm_options.pair_plan`
(for a geotagged walk: spatial neighbours, and the sequential pairs nearest first, a photo's
farther partners only while its nearer ones verify).

Verification: every pair's matches go through pycolmap's ``estimate_two_view_geometry`` with
COLMAP's default ``TwoViewGeometryOptions`` (the routine ``pycolmap.verify_matches`` and the
pycolmap matcher run; the same two-view geometries, tested) with the RANSAC seeded by
``[sfm] seed``, so that a pair's result does not depend on threads or on the other pairs; the
matches and two-view geometries are written to the database for pycolmap's mapper.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.progress import progress as report_progress
from pipeline.stages import sfm_detect, sfm_sift
from pipeline.stages.sfm_matching import (
    DESCRIPTOR_SCALE,
    MAX_DISTANCE,
    MAX_RATIO,
    bounded_map,
    image_table,
)
from pipeline.stages.sfm_matching import match as match
from pipeline.stages.sfm_matching import verification_options as verification_options
from pipeline.stages.sfm_options import SfmOptions

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: COLMAP's SIFT defaults, for OpenCV's SIFT: OpenCV's contrast threshold is COLMAP's peak
#: threshold times the octave resolution (0.02 / 3 * 3); the same edge threshold and layers
SIFT_CONTRAST_THRESHOLD = 0.02
SIFT_EDGE_THRESHOLD = 10.0
SIFT_OCTAVE_LAYERS = 3
#: the keypoints: "colmap" as COLMAP's SIFT (VLFeat) finds them (pipeline.stages.sfm_detect:
#: on the sample walk 0.5-1 % more than COLMAP's where OpenCV's detect finds 14 % fewer, and
#: 93-94 % of COLMAP's within 0.5 px against 80-83 %), or "opencv": OpenCV's SIFT.detect
DETECTOR = "colmap"
#: orientations kept per detection (SiftExtractionOptions.max_num_orientations)
MAX_NUM_ORIENTATIONS = 2
#: OpenCV's "precise upscale" doubles the first octave mapping pixel x to 2x, as VLFeat (COLMAP's
#: SIFT) does; its default bilinear doubling puts x at 2x + 0.5 and so every keypoint 0.25 px
#: high.  With it, the keypoints both find sit where COLMAP's are (median offset 0.000 px, median
#: absolute deviation 0.001-0.005 px below scale 2.4 on the sample walk; 0.25 px and 0.03 px
#: without), and OpenCV's position + 0.5 is COLMAP's (pixel centres at +0.5)
SIFT_PRECISE_UPSCALE = True
KEYPOINT_OFFSET_PX = 0.5
#: "l1_root" (RootSIFT, COLMAP's default normalisation) or "l2", of the unrounded descriptors.
#: (OpenCV's own descriptors come rounded to integers at norm 512, 30 % of the bins 0-2, and
#: RootSIFT's square root magnified those: hence sfm_sift.)  "l2" lets more chance matches
#: through the ratio test (on the walk: inliers 75 % of the raw matches of verified pairs
#: against 84 %, 26 raw matches against 18 in the pairs that fail verification) and the
#: verification's RANSAC runs longer: matching + verification 20 CPU s against 12
DESCRIPTOR_NORMALIZATION = "l1_root"
#: (reduction factor, OpenCV flag name), largest first
_REDUCED = ((8, "IMREAD_REDUCED_COLOR_8"), (4, "IMREAD_REDUCED_COLOR_4"),
            (2, "IMREAD_REDUCED_COLOR_2"), (1, "IMREAD_COLOR"))
#: COLMAP's grey levels from RGB (Bitmap's grey conversion, Rec. 709 luma), as OpenCV's
#: B, G, R weights.  libjpeg's own grey decode is the JPEG's Y (Rec. 601): on the sample walk
#: the keypoints found on it agree with COLMAP's within 0.01 px for 50 % of them, on these
#: grey levels for 93 %
GREY_WEIGHTS_BGR = (0.0722, 0.7152, 0.2126)


@dataclass
class Features:
    """One photo's features in COLMAP's convention."""

    keypoints: NDArray[np.float32]  # (n, 6): x, y, a11, a12, a21, a22 in the camera's pixels
    descriptors: NDArray[np.uint8]  # (n, 128) RootSIFT, round(512 x) clipped to 255
    decoded: tuple[int, int]  # (width, height) SIFT ran at
    factor: int  # the JPEG decode's reduction factor


def extraction_size(width: int, height: int, max_image_size: int) -> tuple[int, int]:
    """The size COLMAP extracts features at: the long side scaled down to ``max_image_size``
    (never up), each side truncated to an integer as COLMAP's extractor does."""
    if max_image_size <= 0 or max(width, height) <= max_image_size:
        return width, height
    s = max_image_size / max(width, height)
    return max(1, int(width * s)), max(1, int(height * s))


def decode_factor(width: int, height: int, target: tuple[int, int]) -> int:
    """The largest JPEG reduction (8, 4, 2 or 1) whose decoded size (ceil(side / f), as libjpeg
    scales) is still at least ``target`` on both sides."""
    for f, _ in _REDUCED:
        if -(-width // f) >= target[0] and -(-height // f) >= target[1]:
            return f
    return 1


def read_gray(path: Path, width: int, height: int, max_image_size: int
              ) -> tuple[NDArray[np.uint8], int] | None:
    """The photo as grey levels at the extraction size, its stored pixel grid (EXIF orientation
    ignored, as COLMAP's camera), and the decode's reduction factor; None if OpenCV cannot
    decode it or its shape is not the camera's."""
    import cv2  # heavy: imported where it is used

    target = extraction_size(width, height, max_image_size)
    f = decode_factor(width, height, target)
    flag = getattr(cv2, dict(_REDUCED)[f]) | cv2.IMREAD_IGNORE_ORIENTATION
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    img = cv2.imdecode(data, flag) if data.size else None
    if img is None:
        return None
    h, w = img.shape[:2]
    if abs(w * height - h * width) > 0.01 * width * height:
        return None  # not the shape of the camera COLMAP made for the photo
    if img.ndim == 3:
        img = cv2.transform(img, np.array([GREY_WEIGHTS_BGR], np.float32))
        img = img.reshape(h, w)
    if (w, h) != target:
        img = cv2.resize(img, target, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img), f


def root_sift_uint8(desc: NDArray[np.float32]) -> NDArray[np.uint8]:
    """RootSIFT (L1-normalise, square root: unit L2 norm) as COLMAP stores descriptors:
    ``min(round(512 x), 255)`` as uint8 (``FeatureDescriptorsToUnsignedByte``)."""
    d = np.asarray(desc, dtype=np.float32)
    l1 = np.sum(np.abs(d), axis=1, keepdims=True)
    d = np.sqrt(d / np.maximum(l1, np.float32(1e-12)))
    return np.minimum(np.round(DESCRIPTOR_SCALE * d), 255).astype(np.uint8)


def colmap_selection(octave: NDArray[np.int64], xy: NDArray[np.float64],
                     angle: NDArray[np.float64], max_num_features: int) -> NDArray[np.int64]:
    """Which of OpenCV's keypoints COLMAP's SIFT would keep, as indices in a canonical order.

    COLMAP caps detections, not descriptors: it keeps whole DoG levels from the coarsest down
    until more than ``max_num_features`` detections are in (the level that crosses the cap kept
    whole), and each detection with at most ``max_num_orientations`` (2) orientations, the first
    ones of its histogram (here: the smallest angles).  OpenCV repeats a detection once per
    orientation (same position and packed octave).  The order: level (coarsest first),
    position, angle."""
    o = (octave & 255).astype(np.int8).astype(np.int64)  # OpenCV's packed octave: -1 upsampled
    layer = (octave >> 8) & 255
    level = o * 16 + layer  # larger = coarser
    # one detection per (level, position); orientations sorted by angle within it
    order = np.lexsort((angle, xy[:, 0], xy[:, 1], -level))
    lv, x, y = level[order], xy[order, 0], xy[order, 1]
    new_det = np.ones(len(order), bool)
    new_det[1:] = (lv[1:] != lv[:-1]) | (x[1:] != x[:-1]) | (y[1:] != y[:-1])
    det = np.cumsum(new_det) - 1  # detection index of each keypoint
    rank = np.arange(len(order)) - np.flatnonzero(new_det)[det]  # orientation rank within it
    keep = rank < MAX_NUM_ORIENTATIONS
    # levels kept: coarsest first until the detections counted exceed the cap
    levels, first = np.unique(-lv[new_det], return_index=True)  # coarsest first
    counts = np.diff(np.append(first, new_det.sum()))
    over = np.flatnonzero(np.cumsum(counts) > max_num_features)
    n_levels = int(over[0]) + 1 if len(over) else len(levels)
    keep &= np.isin(-lv, levels[:n_levels])
    return order[keep]


def sift_features(gray: NDArray[np.uint8], scale_xy: tuple[float, float],
                  max_num_features: int) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
    """OpenCV SIFT on ``gray``, the keypoints COLMAP's SIFT would keep
    (:func:`colmap_selection`); keypoints (n, 6) in COLMAP's convention scaled by ``scale_xy``
    (camera pixels per decoded pixel) and uint8 descriptors (:data:`DESCRIPTOR_NORMALIZATION`)
    of OpenCV's descriptors computed unrounded (:func:`pipeline.stages.sfm_sift.descriptors`;
    OpenCV's compute is not run)."""
    levels: dict[tuple[int, int], Any] = {}
    if DETECTOR == "colmap":
        a, octave = sfm_detect.detect(gray, levels_out=levels)
    else:
        import cv2  # heavy: imported where it is used

        sift = cv2.SIFT_create(  # type: ignore[attr-defined]
            nfeatures=0, nOctaveLayers=SIFT_OCTAVE_LAYERS,
            contrastThreshold=SIFT_CONTRAST_THRESHOLD, edgeThreshold=SIFT_EDGE_THRESHOLD,
            enable_precise_upscale=SIFT_PRECISE_UPSCALE)
        kps = sift.detect(gray, None)
        a = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], np.float64)
        octave = np.array([k.octave for k in kps], np.int64)
    if not len(a):
        return np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
    keep = colmap_selection(octave, a[:, :2], a[:, 3], max_num_features)
    a, octave = a[keep], octave[keep]
    # OpenCV's descriptors of the kept keypoints, unrounded (its compute rounds to integers)
    desc = sfm_sift.descriptors(gray, octave, a[:, :2], a[:, 2], a[:, 3], SIFT_OCTAVE_LAYERS,
                                SIFT_PRECISE_UPSCALE, levels or None)
    sx, sy = scale_xy
    x = (a[:, 0] + KEYPOINT_OFFSET_PX) * sx  # COLMAP's convention, rescaled as COLMAP does
    y = (a[:, 1] + KEYPOINT_OFFSET_PX) * sy
    sigma = a[:, 2] / 2.0  # OpenCV's size is the diameter, 2 sigma
    th = np.radians(a[:, 3])
    c, s = np.cos(th), np.sin(th)
    kp = np.column_stack([x, y, sigma * sx * c, -sigma * sx * s, sigma * sy * s, sigma * sy * c])
    if DESCRIPTOR_NORMALIZATION == "l2":  # the unit-L2 descriptors as COLMAP stores them
        u8 = np.minimum(np.round(DESCRIPTOR_SCALE * desc), 255)
        return kp.astype(np.float32), u8.astype(np.uint8)
    return kp.astype(np.float32), root_sift_uint8(desc)


def photo_features(path: Path, width: int, height: int, options: SfmOptions) -> Features | None:
    """One photo's features at the extraction size, in the camera's pixels (None if unreadable)."""
    got = read_gray(path, width, height, options.max_image_size)
    if got is None:
        return None
    gray, f = got
    h, w = gray.shape
    kp, desc = sift_features(gray, (width / w, height / h), options.max_num_features)
    return Features(kp, desc, (w, h), f)


#: photos of this many pixels in all have their cameras made in a second process while the
#: features are computed (``pycolmap.import_images`` decodes every photo whole on one thread,
#: holding the GIL: 3.3 s of the 12 MP walk's 12 s of extraction); smaller sets in line
CONCURRENT_IMPORT_MIN_PIXELS = 60_000_000
#: features computed ahead of the cameras' import are held for at most this many photos
IMPORT_AHEAD = 64


def import_cameras(db_path: str, images_dir: str, names: list[str], single_camera: bool
                   ) -> None:
    """Cameras, images, frames and pose priors into a new database, as
    ``pycolmap.extract_features`` makes them (``pycolmap.import_images``)."""
    import pycolmap  # heavy: imported where it is used

    try:
        pycolmap.logging.minloglevel = 2
    except AttributeError:  # pragma: no cover - older pycolmap
        pass
    pycolmap.Database.open(db_path).close()  # import_images needs the file to exist
    pycolmap.import_images(db_path, images_dir,
                           camera_mode=pycolmap.CameraMode.SINGLE if single_camera
                           else pycolmap.CameraMode.PER_IMAGE,
                           image_names=list(names), options=pycolmap.ImageReaderOptions())


class _CameraImport:
    """:func:`import_cameras` in a fresh Python process (its own GIL), started at once."""

    def __init__(self, db_path: str, images_dir: str, names: list[str], single_camera: bool
                 ) -> None:
        root = str(Path(__file__).resolve().parents[2])  # the package's checkout
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [root, *filter(None, [os.environ.get("PYTHONPATH")])]))
        code = ("import json, sys; from pipeline.stages.sfm_frontend import import_cameras; "
                "import_cameras(*json.load(sys.stdin))")
        self.db_path = db_path
        self.err = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, stderr=self.err, text=True,
                                     env=env)
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps([db_path, images_dir, names, single_camera]))
        self.proc.stdin.close()

    def done(self) -> bool:
        return self.proc.poll() is not None

    def wait(self) -> None:
        """Until the cameras are in; raises if the import failed."""
        if self.proc.wait() != 0:
            self.err.seek(0)
            last = (self.err.read().strip().splitlines() or ["no message"])[-1]
            raise RuntimeError(f"importing the photos into {self.db_path} failed: {last}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.err.close()


def _stored_size(path: Path) -> tuple[int, int] | None:
    """A photo's stored pixel grid (width, height) from its header (EXIF orientation not
    applied, as COLMAP's camera); None if unreadable."""
    from PIL import Image  # heavy: imported where it is used

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (OSError, ValueError):
        return None


def extract(db_path: Path, images_dir: Path, names: list[str], options: SfmOptions) -> dict:
    """Cameras, images and pose priors as ``pycolmap.extract_features`` makes them, and OpenCV
    SIFT features (keypoints, descriptors) for each photo, written into a new database.
    Returns counts: photos, features, the decode factors used, photos OpenCV could not read.

    For large photos (:data:`CONCURRENT_IMPORT_MIN_PIXELS` in all) the cameras are made in a
    second process while this one computes the features at the photos' header sizes; a photo
    whose camera comes out another size has its features computed again."""
    import cv2  # heavy: imported where they are used
    import pycolmap

    report_progress("extract features", 0, len(names), "photos")
    sizes = {n: _stored_size(images_dir / n) for n in names}
    total_px = sum(w * h for w, h in (v for v in sizes.values() if v is not None))
    concurrent = total_px >= CONCURRENT_IMPORT_MIN_PIXELS and None not in sizes.values()
    args = (str(db_path), str(images_dir), list(names), options.single_camera)
    imported = _CameraImport(*args) if concurrent else None
    if imported is None:
        import_cameras(*args)
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one photo per thread: OpenCV's own threads only add overhead
    stats: dict[str, Any] = {"photos": 0, "features": 0, "decode_factors": {},
                             "unreadable": [], "concurrent_import": concurrent}
    db: Any = None
    table: dict[str, tuple[int, int, int]] = {}

    def open_db() -> Any:
        """The database once the cameras are in: its image table by name."""
        if imported is not None:
            imported.wait()
        rows = image_table(db_path)
        table.update({name: (image_id, w, h) for image_id, name, w, h in rows})
        stats["photos"] = len(rows)
        return pycolmap.Database.open(str(db_path))

    try:
        if not concurrent:
            db = open_db()
        work = [(n, table[n][1], table[n][2]) for n in names if n in table] if not concurrent \
            else [(n, *size) for n in names if (size := sizes[n]) is not None]
        held: list[tuple[tuple[str, int, int], Features | None]] = []
        done = 0

        def flush() -> None:
            """Write the features held, once the cameras are in."""
            nonlocal db, done
            if db is None:
                db = open_db()
            for (name, w, h), got in held:
                if name not in table:
                    continue  # pycolmap could not read it: no image to give features to
                image_id, cw, ch = table[name]
                if (cw, ch) != (w, h):  # the camera is not the header's size
                    got = photo_features(images_dir / name, cw, ch, options)
                if got is None:
                    log.warning("SfM: OpenCV cannot decode %s: no features", name)
                    stats["unreadable"].append(name)
                    kp = np.zeros((0, 6), np.float32)
                    desc = np.zeros((0, 128), np.uint8)
                else:
                    kp, desc = got.keypoints, got.descriptors
                    key = str(got.factor)
                    stats["decode_factors"][key] = stats["decode_factors"].get(key, 0) + 1
                db.write_keypoints(image_id, kp)
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT, desc))
                stats["features"] += int(len(kp))
                done += 1
                report_progress("extract features", done, len(names), "photos")
            held.clear()

        with ThreadPoolExecutor(max_workers=max(1, options.threads)) as pool:
            jobs = bounded_map(pool, lambda r: photo_features(images_dir / r[0], r[1], r[2],
                                                                options), work,
                                2 * options.threads + 2)
            for row, feats in zip(work, jobs, strict=True):
                held.append((row, feats))
                if db is None and (len(held) < IMPORT_AHEAD and imported is not None
                                   and not imported.done()):
                    continue  # the cameras are not in yet: hold the features
                flush()
        flush()  # what is still held (and the database opened even with no photo)
    finally:
        if db is not None:
            db.close()
        if imported is not None:
            imported.stop()
        cv2.setNumThreads(threads_before)
    return stats


#: bump when the OpenCV front end's features or matches change for the same inputs
FRONTEND_VERSION = 6


def cache_tag(extractor: str) -> list[Any]:
    """What the features and matches depend on beyond the photos and the [sfm] options."""
    if extractor != "opencv":
        return [extractor]
    import cv2  # heavy: imported where it is used

    return [extractor, FRONTEND_VERSION, cv2.__version__, SIFT_CONTRAST_THRESHOLD,
            SIFT_EDGE_THRESHOLD, SIFT_PRECISE_UPSCALE, MAX_NUM_ORIENTATIONS,
            DESCRIPTOR_NORMALIZATION, MAX_DISTANCE, MAX_RATIO, DETECTOR]
