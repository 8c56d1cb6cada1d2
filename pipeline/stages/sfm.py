"""Structure-from-Motion with pycolmap on the CPU: features, matching, incremental mapping.

The matching is chosen by the set: exhaustive for small sets (every pair), sequential for a
longer time-ordered walk (each photo against its next ``overlap`` neighbours, plus quadratic
overlap), plus spatial neighbours by geotag when the photos have them.  The features and
matches come from pycolmap (``[sfm] extractor = "colmap"``) or from the OpenCV front end
(:mod:`pipeline.stages.sfm_frontend`, ``"opencv"``, which takes fewer pairs on a geotagged walk);
pycolmap verifies them and maps.  Extraction and matching run a block at a time so that
progress (counts, ETA) can be shown; every stage is cached by a hash of the photos' bytes and
its options (:mod:`pipeline.cache`).
Intrinsics start from the photos' EXIF focal length (COLMAP reads
``FocalLengthIn35mmFilm`` itself; one camera per model/size).  The largest model is used and the
others are reported.  pycolmap's own logging is silenced; progress goes to fusemap's logger.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.cache import StageCache, tree_digest
from pipeline.cache import key as cache_key
from pipeline.errors import BadInputError, FusemapError
from pipeline.photos import HEIF_COPY_VERSION, HEIF_JPEG_QUALITY, check_focal, heif_to_jpeg, is_heif
from pipeline.progress import progress as report_progress
from pipeline.stages import sfm_frontend

# the options and the pairs are shared with the OpenCV front end; callers name them from here
from pipeline.stages.sfm_options import EXTRACTORS, PAIRINGS, SfmOptions, pair_plan
from pipeline.stages.sfm_options import image_pairs as image_pairs

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


#: image pairs matched per pycolmap call (progress is reported between calls)
MATCH_BLOCK = 32


class SfmFailed(FusemapError):
    """SfM could not build a model (too few photos, too little overlap)."""


@dataclass
class SfmResult:
    """The largest model: per registered image (sorted by name) the SfM-frame pose, and the
    sparse points with colours."""

    names: list[str]
    world_from_camera: NDArray[np.float64]  # (n, 3, 3), COLMAP camera axes, SfM world
    centres: NDArray[np.float64]  # (n, 3) camera centres in the SfM world
    points_xyz: NDArray[np.float64]  # (m, 3)
    points_rgb: NDArray[np.uint8]  # (m, 3)
    points_error_px: NDArray[np.float64]  # (m,)
    focal_px: dict[str, float]  # per image: the refined focal length
    unregistered: list[str]
    other_models: list[int]  # image counts of the models not used
    timings_s: dict[str, float] = field(default_factory=dict)
    matching: str = ""
    mapping: str = ""  # which mapper start (seed or initial pair) made the model, of how many
    reconstruction: Any = None  # the pycolmap.Reconstruction


def quiet_pycolmap() -> None:
    """pycolmap's own log lines only for errors (fusemap reports progress itself)."""
    import pycolmap  # heavy: imported where it is used

    try:
        pycolmap.logging.minloglevel = 2
    except AttributeError:  # pragma: no cover - older pycolmap
        pass


@contextmanager
def pycolmap_errors_silenced() -> Iterator[None]:
    """pycolmap logs nothing below FATAL inside the block: for attempts whose failure fusemap
    expects and reports itself (a spread initial pair the mapper cannot start from)."""
    import pycolmap  # heavy: imported where it is used

    try:
        before = pycolmap.logging.minloglevel
    except AttributeError:  # pragma: no cover - older pycolmap
        yield
        return
    pycolmap.logging.minloglevel = 3
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def _pair_counts(db: Path) -> tuple[int, int]:
    """Pairs of photos matched, and those verified (enough inliers for the mapper)."""
    import pycolmap  # heavy: imported where it is used

    d = pycolmap.Database.open(str(db))
    try:
        _, inliers = d.read_two_view_geometry_num_inliers()
        least = pycolmap.TwoViewGeometryOptions().min_num_inliers
        return int(d.num_matched_image_pairs()), int(sum(1 for n in inliers if n >= least))
    finally:
        d.close()


def _match(db: Path, pairs: list[tuple[str, str]], options: SfmOptions, work: Path) -> None:
    """Match and verify the pairs, a block at a time (progress between blocks)."""
    import pycolmap  # heavy: imported where it is used

    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = options.threads
    listing = work / "pairs.txt"
    report_progress("match photos", 0, len(pairs), "pairs")
    for k in range(0, len(pairs), MATCH_BLOCK):
        block = pairs[k:k + MATCH_BLOCK]
        listing.write_text("".join(f"{a} {b}\n" for a, b in block))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(listing)
        pycolmap.match_image_pairs(db, matching_options=mopt, pairing_options=po,
                                   device=pycolmap.Device.cpu)
        report_progress("match photos", k + len(block), len(pairs), "pairs")


def extract_colmap(db: Path, images_dir: Path, names: list[str], options: SfmOptions) -> None:
    """pycolmap's own SIFT features, a few photos at a time (progress between blocks; one shared
    camera)."""
    import pycolmap  # heavy: imported where it is used

    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = options.max_image_size
    ext.num_threads = options.threads
    ext.sift.max_num_features = options.max_num_features
    report_progress("extract features", 0, len(names), "photos")
    block = max(1, options.threads)
    for k in range(0, len(names), block):
        ro = pycolmap.ImageReaderOptions()
        if k and options.single_camera:
            ro.existing_camera_id = 1  # the camera the first block made
        pycolmap.extract_features(
            db, images_dir, image_names=names[k:k + block],
            camera_mode=pycolmap.CameraMode.SINGLE if options.single_camera
            else pycolmap.CameraMode.PER_IMAGE,
            reader_options=ro, extraction_options=ext, device=pycolmap.Device.cpu)
        report_progress("extract features", min(k + block, len(names)), len(names), "photos")


def readable_images(images_dir: Path, names: list[str], digests: list[tuple[str, str]],
                     work_dir: Path, cache: StageCache) -> Path:
    """The folder pycolmap reads the photos from: ``images_dir`` itself when no photo is a
    HEIC/HEIF; else a folder in ``work_dir`` that links every photo under its own name, each
    HEIC/HEIF to a JPEG copy (:func:`pipeline.photos.write.heif_to_jpeg`: its pixel grid, EXIF
    and orientation).  ``digests`` are the photos' (name, digest) pairs
    (:func:`pipeline.cache.tree_digest`).  The copies are cached (``heic`` stage, keyed by the
    HEIC files' bytes); a photo that cannot be converted is left out, with a warning, and
    comes out unregistered.  The SfM stage and the dense stage (``pipeline.run``) read the
    photos through it."""
    heif = [n for n in names if is_heif(images_dir / n)]
    if not heif:
        return images_dir
    digest_of = dict(digests)
    k = cache_key("heic-jpeg", HEIF_COPY_VERSION, HEIF_JPEG_QUALITY,
                  [(n, digest_of.get(n, "")) for n in heif])
    copies = cache.get("heic", k)
    if copies is None:
        copies = work_dir / "heic-jpeg"
        if copies.exists():
            shutil.rmtree(copies)
        copies.mkdir(parents=True)
        log.info("SfM: converting %d HEIC photos to JPEG for pycolmap", len(heif))
        report_progress("convert HEIC photos", 0, len(heif), "photos")
        failed = 0
        for i, n in enumerate(heif):
            try:
                meta = heif_to_jpeg(images_dir / n, copies / n)
                for w in meta.warnings:
                    if w.startswith("EXIF not carried"):
                        log.warning("%s: %s", n, w)
            except BadInputError as e:
                failed += 1
                log.warning("%s: left out of SfM", e)
            report_progress("convert HEIC photos", i + 1, len(heif), "photos")
        if not failed:  # a failed photo is tried (and reported) again next run
            copies = cache.put("heic", k, copies) or copies
    staged = work_dir / "images"
    if staged.exists():
        shutil.rmtree(staged)
    staged.mkdir(parents=True)
    heif_set = set(heif)
    for n in names:
        src = (copies / n) if n in heif_set else (images_dir / n).resolve()
        if not src.exists():
            continue  # not converted: pycolmap skips a missing image
        try:
            (staged / n).symlink_to(src.resolve())
        except OSError:  # no symlinks here (some file systems): a copy
            shutil.copyfile(src, staged / n)
    return staged


def run(images_dir: Path, names: list[str], work_dir: Path, options: SfmOptions,
        progress: Callable[[str], None] | None = None,
        cache: StageCache | None = None,
        geotags: list[tuple[float, float] | None] | None = None) -> SfmResult:
    """Run SfM on the named photos of ``images_dir``; scratch files (database) go to
    ``work_dir``.  With a ``cache``, each stage (features, matches, model) is reused when the
    photos' bytes and the stage's options are unchanged.  ``geotags`` ((lat, lon) or None per
    photo) add spatial neighbours to the pairs of a longer set.  Raises :class:`SfmFailed` when no
    model of ``min_model_size`` images forms."""
    import pycolmap  # heavy: imported where it is used

    quiet_pycolmap()
    say = progress or (lambda msg: log.info(msg))
    cache = cache or StageCache(None)
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / "database.db"
    if db.exists():
        db.unlink()
    maps = work_dir / "models"
    if maps.exists():
        shutil.rmtree(maps)
    maps.mkdir()
    if len(names) < options.min_model_size:
        raise SfmFailed(f"{len(names)} photos: SfM needs at least {options.min_model_size}")
    if options.extractor not in EXTRACTORS or options.pairing not in PAIRINGS:
        raise ValueError(f"[sfm] extractor {options.extractor!r} / pairing "
                         f"{options.pairing!r}: expected one of {EXTRACTORS} / {PAIRINGS}")
    plan = pair_plan(names, options, geotags)
    matching = plan.how
    digests = tree_digest([images_dir / n for n in names], images_dir)
    k_feat = cache_key("features", pycolmap.__version__, list(names), digests,
                       options.max_image_size, options.max_num_features, options.single_camera,
                       sfm_frontend.cache_tag(options.extractor))
    k_match = cache_key(k_feat, plan.key(), options.seed)  # the seed: RANSAC of the verification
    k_map = cache_key(k_match, options.seed, options.threads, options.min_model_size,
                      options.init_max_forward_motion, options.init_min_tri_angle_deg,
                      options.init_min_num_inliers, options.mapping_attempts,
                      options.init_pair_attempts,
                      *(() if options.refine_focal else ("focal held",)),
                      *(() if options.refine_radial else ("radial held",)))
    hit = cache.get("sfm", k_map)
    if hit is not None:
        meta = json.loads((hit / "meta.json").read_text())
        rec = pycolmap.Reconstruction(str(hit / "model"))
        return result_from_reconstruction(rec, names, meta["other_models"], meta["timings_s"],
                                          meta.get("matching", matching), meta["mapping"])
    timings: dict[str, float] = {}
    # pycolmap cannot read HEIC: from here on the photos are read from a folder where each
    # HEIC is a JPEG copy under its own name (so the model's image names are the photos')
    images_dir = readable_images(images_dir, names, digests, work_dir, cache)
    pycolmap.set_random_seed(options.seed)
    have_matches = cache.get("matches", k_match)
    have_features = None if have_matches is not None else cache.get("features", k_feat)
    if have_matches is not None or have_features is not None:
        shutil.copyfile(have_matches or have_features, db)  # type: ignore[arg-type]
    if have_matches is None and have_features is None:
        t0 = time.perf_counter()
        say(f"SfM: extracting features from {len(names)} photos ({options.extractor})")
        if options.extractor == "opencv":
            sfm_frontend.extract(db, images_dir, names, options)
        else:
            extract_colmap(db, images_dir, names, options)
        timings["extract"] = time.perf_counter() - t0
        cache.put("features", k_feat, db)
    if have_matches is None:
        t0 = time.perf_counter()
        to_match = plan.all_pairs()
        staged = " up to" if plan.overlap else ""
        say(f"SfM: matching{staged} {len(to_match)} pairs of photos ({matching})")
        if options.extractor == "opencv":
            sfm_frontend.match(db, plan, options, work_dir)
        else:
            _match(db, to_match, options, work_dir)
        timings["match"] = time.perf_counter() - t0
        cache.put("matches", k_match, db)
    matched, verified = _pair_counts(db)
    matching = f"{plan.how}; {matched} pairs matched, {verified} verified"
    say(f"SfM: {matched} pairs matched, {verified} verified")
    t0 = time.perf_counter()
    say("SfM: incremental mapping")
    # the mapper's choices are random, and an unlucky start can fold a model (seed 2 of the
    # simulated walk: the first photos 25 m off, RMSE 8 m against 0.08 m for other seeds) or
    # split it; mapping is cheap next to matching, so a few seeds are tried and the model that
    # registers most photos kept, ties going to the lowest mean reprojection error (a folded
    # model fits its own observations worse: 0.72 px against 0.44 px there)
    # ... and the mapper's own choice of initial pair can start the model on a wrong branch
    # whatever the seed, so a few more starts are spread over the capture order
    starts: list[tuple[int, tuple[int, int] | None, str]] = [
        (options.seed + a, None, f"seed {options.seed + a}")
        for a in range(max(1, options.mapping_attempts))]
    for id1, id2, label in spread_initial_pairs(db, names, options.init_pair_attempts,
                                                options.init_min_num_inliers):
        starts.append((options.seed, (id1, id2), f"initial pair {label}"))
    candidates = []
    for attempt, (seed, init_pair, what) in enumerate(starts):
        models = _map(db, images_dir, maps / str(attempt), options, seed, len(names),
                      init_pair)
        if not models:
            log.info("SfM: mapping from %s: no model", what)
            continue
        sz = {k: m.num_reg_images() for k, m in models.items()}
        k_best = max(sz, key=lambda k: sz[k])
        err = float(np.mean([p.error for p in models[k_best].points3D.values()]) or 0.0)
        candidates.append((-sz[k_best], round(err, 4), attempt, models[k_best], sz, k_best))
        log.info("SfM: mapping from %s registered %d of %d photos (%d models), mean "
                 "reprojection error %.3f px", what, sz[k_best], len(names), len(sz), err)
    attempts = len(starts)
    if not candidates:
        raise SfmFailed("no model: the photos do not overlap enough (take photos closer "
                        "together, with more texture in view)")
    _, best_err, best_attempt, rec, sizes, best = min(candidates, key=lambda c: c[:3])
    best_start = starts[best_attempt][2]
    timings["map"] = time.perf_counter() - t0
    report_progress("register photos", sizes[best], sizes[best], "photos")
    others = sorted((v for k, v in sizes.items() if k != best), reverse=True)
    timings = {k: round(v, 3) for k, v in timings.items()}
    # written and read back, so that a fresh model and a cached one are the same object
    # (COLMAP writes images in registration order, and a model read in in id order)
    entry = work_dir / "sfm-entry"
    (entry / "model").mkdir(parents=True)
    rec.write(str(entry / "model"))
    rec = pycolmap.Reconstruction(str(entry / "model"))
    mapping = (f"mapper {best_start}, the best of {attempts} starts (most photos, then the "
               f"lowest mean reprojection error: {best_err:.3f} px)")
    (entry / "meta.json").write_text(json.dumps({"other_models": others, "mapping": mapping,
                                                 "timings_s": timings, "matching": matching}))
    cache.put("sfm", k_map, entry)
    return result_from_reconstruction(rec, names, others, timings, matching, mapping)


def spread_initial_pairs(db: Path, names: list[str], count: int, min_inliers: int
                         ) -> list[tuple[int, int, str]]:
    """``count`` initial pairs spread over the photos' capture order (the names' order): the
    photo at k / (count + 1) of the set with the partner 2-4 photos later that has the most
    verified inliers (at least ``min_inliers``); (image id, image id, "A + B") each."""
    import pycolmap  # heavy: imported where it is used

    n = len(names)
    if count <= 0 or n < 6:
        return []
    d = pycolmap.Database.open(str(db))
    try:
        ids = {im.name: im.image_id for im in d.read_all_images()}
        pair_ids, n_inliers = d.read_two_view_geometry_num_inliers()
    finally:
        d.close()
    inliers: dict[tuple[int, int], int] = {}
    for pid, k in zip(pair_ids, n_inliers, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        inliers[(min(a, b), max(a, b))] = int(k)
    out = []
    for k in range(1, count + 1):
        i = int(round(k * (n - 1) / (count + 1)))
        if names[i] not in ids:
            continue
        a = ids[names[i]]
        best = max(((inliers.get((min(a, ids[names[j]]), max(a, ids[names[j]])), 0), j)
                    for j in range(i + 2, min(i + 5, n)) if names[j] in ids), default=None)
        if best is not None and best[0] >= min_inliers:
            out.append((a, ids[names[best[1]]], f"{names[i]} + {names[best[1]]}"))
    return out


def _map(db: Path, images_dir: Path, out: Path, options: SfmOptions, seed: int,
         n: int, init_pair: tuple[int, int] | None = None) -> dict:
    """One incremental mapping run with the mapper seeded by ``seed``, from the mapper's own
    initial pair or ``init_pair`` (two image ids)."""
    import pycolmap  # heavy: imported where it is used

    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(seed)
    iopt = pycolmap.IncrementalPipelineOptions()
    iopt.random_seed = seed
    if init_pair is not None:
        iopt.init_image_id1, iopt.init_image_id2 = int(init_pair[0]), int(init_pair[1])
    iopt.num_threads = options.threads
    iopt.min_model_size = options.min_model_size
    iopt.mapper.init_max_forward_motion = options.init_max_forward_motion
    iopt.mapper.init_min_tri_angle = options.init_min_tri_angle_deg
    iopt.mapper.init_min_num_inliers = options.init_min_num_inliers
    # intrinsics: the focal and the radial term as asked, the principal point held (COLMAP's
    # default); the radial term starts at 0
    iopt.ba_refine_focal_length = options.refine_focal
    iopt.ba_refine_principal_point = False
    iopt.ba_refine_extra_params = options.refine_radial
    registered = [0]

    def next_image() -> None:
        registered[0] += 1
        report_progress("register photos", min(registered[0], n), n, "photos")

    report_progress("register photos", 0, n, "photos")
    try:
        # from a given pair, "Failed to create any sparse model" is one start fewer, which
        # the caller reports: COLMAP's own error line would read as a failure of the run
        with pycolmap_errors_silenced() if init_pair is not None else nullcontext():
            return pycolmap.incremental_mapping(db, images_dir, out, options=iopt,
                                                next_image_callback=next_image)
    except (RuntimeError, ValueError) as e:
        if init_pair is None:
            raise
        # a given initial pair the mapper cannot start from is one start fewer
        log.info("SfM: no model from initial pair %s: %s", init_pair, e)
        return {}


def with_focal_rule(res: SfmResult, metas_by_name: dict[str, Any], options: SfmOptions
                    ) -> tuple[SfmResult, dict[str, Any], list[str]]:
    """The focal length against the photos' EXIF (:func:`pipeline.photos.check_focal`), held
    where the images cannot separate it from the distance: the result of the held copy of the
    model when a focal is held (else ``res``), report.json's ``sfm`` part and the warnings."""
    held, part, warnings = check_focal(res.reconstruction, metas_by_name, options.refine_focal,
                                       options.threads, options.refine_radial)
    if held is not None:
        res = result_from_reconstruction(held, list(res.names) + list(res.unregistered),
                                         res.other_models, res.timings_s, res.matching,
                                         res.mapping)
    return res, part, warnings


def result_from_reconstruction(rec, names: list[str], others: list[int],
                               timings: dict[str, float], matching: str, mapping: str
                               ) -> SfmResult:
    """The :class:`SfmResult` of a pycolmap ``Reconstruction`` ``rec`` made from the photos
    ``names``: the registered images' poses (sorted by name), the focal lengths, the sparse
    points in id order; ``others`` (image counts of the models not used), ``timings`` (s),
    ``matching`` and ``mapping`` are carried into it.  The stage builds its result so, and
    :func:`pipeline.run` does after :func:`pipeline.photos.intrinsics.check_focal` held a
    focal length."""
    by_name = {}
    focal: dict[str, float] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        cfw = img.cam_from_world()
        R_cw = np.asarray(cfw.rotation.matrix())
        by_name[img.name] = (R_cw.T, np.asarray(img.projection_center()))
        cam = rec.cameras[img.camera_id]
        focal[img.name] = float(np.mean(cam.focal_length_x if hasattr(cam, "focal_length_x")
                                        else cam.params[0]))
    reg = sorted(by_name)
    pts = [rec.points3D[i] for i in sorted(rec.points3D.keys())]  # by id: a stable order
    xyz = np.array([p.xyz for p in pts], dtype=float).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    err = np.array([p.error for p in pts], dtype=float)
    return SfmResult(
        names=reg,
        world_from_camera=np.array([by_name[n][0] for n in reg]).reshape(-1, 3, 3),
        centres=np.array([by_name[n][1] for n in reg]).reshape(-1, 3),
        points_xyz=xyz, points_rgb=rgb, points_error_px=err, focal_px=focal,
        unregistered=sorted(set(names) - set(reg)), other_models=others,
        timings_s={k: round(v, 3) for k, v in timings.items()}, matching=matching,
        mapping=mapping, reconstruction=rec)
