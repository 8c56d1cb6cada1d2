"""The OpenCV SfM front end: SIFT features and their matches written into a COLMAP database, for
pycolmap's geometric verification and mapper (``[sfm] extractor = "opencv"``).

Extraction, per photo:

* the cameras, images, frames and pose priors (EXIF GPS, gravity from the orientation flag) are
  made by ``pycolmap.import_images``, the same reader ``pycolmap.extract_features`` uses, so the
  intrinsics (EXIF focal length, one camera per model/size) are COLMAP's own;
* the JPEG is decoded reduced (``cv2.IMREAD_REDUCED_GRAYSCALE_2/4/8``: libjpeg scales the DCT,
  so a 12 MP photo is never decoded whole) by the largest factor that still gives at least the
  size COLMAP would extract at (``max_image_size`` on the long side, ``int(side * scale)`` as
  COLMAP rounds), then area-resized to exactly that size;
* the EXIF orientation is ignored (``IMREAD_IGNORE_ORIENTATION``), as COLMAP does: its camera is
  the stored pixel grid (an Orientation 6 photo stored 3024x4032 has a 3024x4032 camera, its
  keypoints in stored pixels) and the flag only sets the pose prior's gravity direction;
* ``cv2.SIFT_create`` with COLMAP's thresholds (peak 0.02/3, edge 10), capped at
  ``max_num_features`` as COLMAP caps its own SIFT (:func:`colmap_selection`: detections, the
  coarsest DoG levels first, two orientations each; OpenCV's ``nfeatures`` would cap
  descriptors by response instead, 4,096 where COLMAP keeps ~6,300 on the Lund photos),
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

import logging
from collections import OrderedDict, deque
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from pipeline.progress import progress as report_progress
from pipeline.stages import sfm_detect, sfm_options, sfm_sift
from pipeline.stages.sfm_matching import (
    DESCRIPTOR_SCALE,
    MAX_BLOCK_CELLS,
    MAX_DISTANCE,
    MAX_RATIO,
    match_block,
)
from pipeline.stages.sfm_options import PairPlan, SfmOptions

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
#: pairs matched and verified between progress reports
VERIFY_BLOCK = 64
#: descriptors of this many photos are kept in memory while matching
DESCRIPTOR_CACHE = 64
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


def _bounded_map(pool: ThreadPoolExecutor, fn: Any, items: Iterable[Any], ahead: int
                 ) -> Iterator[Any]:
    """``pool.map(fn, items)`` in order, taking the next item only when at most ``ahead``
    results wait (memory stays bounded when the consumer is slower than the workers)."""
    pending: deque[Any] = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) > ahead:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def _image_table(db_path: Path) -> list[tuple[int, str, int, int]]:
    """(image id, name, camera width, camera height) of every image in the database."""
    import pycolmap  # heavy: imported where it is used

    db = pycolmap.Database.open(str(db_path))
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        rows = [(int(im.image_id), im.name, int(cams[im.camera_id].width),
                 int(cams[im.camera_id].height)) for im in db.read_all_images()]
    finally:
        db.close()
    return sorted(rows)


def extract(db_path: Path, images_dir: Path, names: list[str], options: SfmOptions) -> dict:
    """Cameras, images and pose priors as ``pycolmap.extract_features`` makes them, and OpenCV
    SIFT features (keypoints, descriptors) for each photo, written into a new database.
    Returns counts: photos, features, the decode factors used, photos OpenCV could not read."""
    import cv2  # heavy: imported where they are used
    import pycolmap

    report_progress("extract features", 0, len(names), "photos")
    pycolmap.Database.open(str(db_path)).close()  # import_images needs the file to exist
    reader = pycolmap.ImageReaderOptions()
    pycolmap.import_images(str(db_path), str(images_dir),
                           camera_mode=pycolmap.CameraMode.SINGLE if options.single_camera
                           else pycolmap.CameraMode.PER_IMAGE,
                           image_names=list(names), options=reader)
    table = _image_table(db_path)
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one photo per thread: OpenCV's own threads only add overhead
    stats: dict[str, Any] = {"photos": len(table), "features": 0, "decode_factors": {},
                             "unreadable": []}
    db = pycolmap.Database.open(str(db_path))
    try:
        with ThreadPoolExecutor(max_workers=max(1, options.threads)) as pool:
            jobs = _bounded_map(pool, lambda r: photo_features(images_dir / r[1], r[2], r[3],
                                                                options), table,
                                2 * options.threads + 2)
            for done, (row, feats) in enumerate(zip(table, jobs, strict=True), start=1):
                image_id = row[0]
                if feats is None:
                    log.warning("SfM: OpenCV cannot decode %s: no features", row[1])
                    stats["unreadable"].append(row[1])
                    kp, desc = np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
                else:
                    kp, desc = feats.keypoints, feats.descriptors
                    key = str(feats.factor)
                    stats["decode_factors"][key] = stats["decode_factors"].get(key, 0) + 1
                db.write_keypoints(image_id, kp)
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT, desc))
                stats["features"] += int(len(kp))
                report_progress("extract features", done, len(names), "photos")
    finally:
        db.close()
        cv2.setNumThreads(threads_before)
    return stats


class _PerImage:
    """Per image arrays read from the database as needed, the most recent ``capacity`` kept:
    descriptors as float32 (n, 128), keypoint positions as float64 (n, 2)."""

    def __init__(self, db: Any, what: str, capacity: int = DESCRIPTOR_CACHE) -> None:
        self.db = db
        self.what = what
        self.capacity = capacity
        self.items: OrderedDict[int, NDArray[Any]] = OrderedDict()

    def get(self, image_id: int) -> NDArray[Any]:
        if image_id in self.items:
            self.items.move_to_end(image_id)
            return self.items[image_id]
        if self.what == "descriptors":
            d = np.ascontiguousarray(self.db.read_descriptors(image_id).data, dtype=np.float32)
            if d.ndim != 2 or d.shape[0] == 0 or d.shape[1] != 128:
                d = np.zeros((0, 128), np.float32)
        else:
            k = np.asarray(self.db.read_keypoints(image_id))
            d = (np.ascontiguousarray(k[:, :2], dtype=np.float64) if k.ndim == 2 and len(k)
                 else np.zeros((0, 2), np.float64))
        self.items[image_id] = d
        while len(self.items) > self.capacity:
            self.items.popitem(last=False)
        return d


def _tasks(pairs: list[tuple[int, int]], sizes: dict[int, int]
           ) -> Iterator[tuple[int, list[int]]]:
    """The pairs grouped by their first photo, in order, each group cut so that one matrix
    product stays within MAX_BLOCK_CELLS."""
    i = 0
    while i < len(pairs):
        a = pairs[i][0]
        group: list[int] = []
        cells = 0
        while i < len(pairs) and pairs[i][0] == a:
            b = pairs[i][1]
            c = sizes[a] * sizes[b]
            if group and cells + c > MAX_BLOCK_CELLS:
                break
            group.append(b)
            cells += c
            i += 1
        yield a, group


def verification_options(seed: int) -> Any:
    """COLMAP's two-view geometry options (its defaults), RANSAC seeded: the verification of a
    pair does not depend on threads or on the other pairs."""
    import pycolmap  # heavy: imported where it is used

    opt = pycolmap.TwoViewGeometryOptions()
    opt.ransac.random_seed = int(seed)
    return opt


@contextmanager
def _blas_single_threaded() -> Iterator[None]:
    """Every BLAS loaded in the process (numpy's and scipy's OpenBLAS are two libraries) on one
    thread while the matcher's own workers run, each a product at a time: two BLAS threads per
    worker only spin against each other (on the walk, 2 workers: matching 6.5 s wall for 12.7
    CPU s with numpy's BLAS left at 2 threads)."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def match(db_path: Path, plan: PairPlan | list[tuple[str, str]], options: SfmOptions,
          work: Path) -> dict:
    """Match the pairs and verify them, on ``options.threads`` workers (inline on one): a task
    is one photo against its partners (:func:`match_block`), then each pair through pycolmap's
    ``estimate_two_view_geometry`` (the routine ``pycolmap.verify_matches`` runs, with its
    default options and a seeded RANSAC).  This thread reads the inputs and writes the matches
    and two-view geometries, in pair order.  Progress every :data:`VERIFY_BLOCK` pairs.

    ``plan``: the pairs, or a :class:`~pipeline.stages.sfm_options.PairPlan` whose sequential
    pairs are matched in rounds, one step of offsets each, a photo's next step only while the
    farthest pair of its last step was verified (a pair's result depends only on the pair, so
    which pairs are matched does not depend on threads either).  ``work`` is unused (the
    pycolmap matcher's pair lists go there).  Returns counts."""
    import pycolmap  # heavy: imported where it is used

    del work
    if not isinstance(plan, PairPlan):
        plan = PairPlan("given", list(plan))
    ids = {name: image_id for image_id, name, _, _ in _image_table(db_path)}

    def by_id(name_pairs: list[tuple[str, str]]) -> list[tuple[int, int]]:
        return [(min(ids[a], ids[b]), max(ids[a], ids[b]))
                for a, b in name_pairs if a in ids and b in ids and a != b]

    upper = len(set(by_id(plan.all_pairs())))
    report_progress("match photos", 0, upper, "pairs")
    vopt = verification_options(options.seed)
    stats = {"pairs": 0, "raw_matches": 0, "verified_pairs": 0, "inlier_matches": 0,
             "pairs_skipped": 0}
    inliers: dict[tuple[int, int], int] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        camera_of = {im.image_id: cameras[im.camera_id] for im in db.read_all_images()}
        sizes = {i: db.num_keypoints_for_image(i) for i in camera_of}
        descriptors = _PerImage(db, "descriptors")
        keypoints = _PerImage(db, "keypoints")
        workers = max(1, options.threads)

        def task(a: int, bs: list[int]) -> tuple[Any, ...]:
            """A task's inputs, read here (one thread uses the database)."""
            return (a, bs, descriptors.get(a), [descriptors.get(b) for b in bs],
                    keypoints.get(a), [keypoints.get(b) for b in bs],
                    camera_of[a], [camera_of[b] for b in bs])

        def solve(t: tuple[Any, ...]) -> tuple[int, list[int], list[Any], list[Any]]:
            """Match one photo against its partners, then verify each pair (pycolmap releases
            the GIL while it estimates, so the workers verify in parallel)."""
            a, bs, d_a, d_bs, k_a, k_bs, c_a, c_bs = t
            found = match_block(d_a, d_bs)
            tvgs = [pycolmap.estimate_two_view_geometry(c_a, k_a, c_b, k_b, m, vopt)
                    for m, k_b, c_b in zip(found, k_bs, c_bs, strict=True)]
            return a, bs, found, tvgs

        def results(tasks: list[tuple[int, list[int]]]
                    ) -> Iterator[tuple[int, list[int], list[Any], list[Any]]]:
            if workers == 1:
                for a, bs in tasks:
                    yield solve(task(a, bs))
                return
            with ThreadPoolExecutor(max_workers=workers) as pool:
                yield from _bounded_map(pool, solve, (task(a, bs) for a, bs in tasks),
                                        2 * workers + 2)

        def run_round(pairs: list[tuple[int, int]]) -> None:
            pairs = sorted(set(pairs) - inliers.keys())
            for a, bs, found, tvgs in results(list(_tasks(pairs, sizes))):
                with pycolmap.DatabaseTransaction(db):
                    for b, m, tvg in zip(bs, found, tvgs, strict=True):
                        db.write_matches(a, b, m)
                        db.write_two_view_geometry(a, b, tvg)
                        n_in = len(tvg.inlier_matches)
                        inliers[(a, b)] = n_in
                        stats["raw_matches"] += int(len(m))
                        stats["inlier_matches"] += n_in
                        stats["verified_pairs"] += int(n_in >= vopt.min_num_inliers)
                before = stats["pairs"]
                stats["pairs"] += len(bs)
                if stats["pairs"] // VERIFY_BLOCK > before // VERIFY_BLOCK:
                    report_progress("match photos", stats["pairs"], upper, "pairs")

        def verified(i: int, d: int) -> bool:
            if i + d >= len(plan.sequence):
                return False
            a, b = plan.sequence[i], plan.sequence[i + d]
            if a not in ids or b not in ids:
                return False
            key = (min(ids[a], ids[b]), max(ids[a], ids[b]))
            return inliers.get(key, 0) >= max(vopt.min_num_inliers,
                                              sfm_options.SEQUENTIAL_GO_ON_INLIERS)

        with _blas_single_threaded():
            active = list(range(len(plan.sequence)))
            first = True
            for lo, hi in plan.steps():
                step = [pr for i in active for pr in plan.sequential(i, lo, hi)]
                run_round(by_id((plan.pairs if first else []) + step))
                first = False
                active = [i for i in active if verified(i, hi)]
            if first:
                run_round(by_id(plan.pairs))
        stats["pairs_skipped"] = upper - stats["pairs"]
        report_progress("match photos", stats["pairs"], stats["pairs"], "pairs")
    finally:
        db.close()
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
