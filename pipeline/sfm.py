"""Structure-from-Motion with pycolmap on the CPU: features, matching, incremental mapping.

The matching is chosen by the set: exhaustive for small sets (every pair), sequential for a
longer time-ordered walk (each photo against its next ``overlap`` neighbours, plus quadratic
overlap).  Intrinsics start from the photos' EXIF focal length (COLMAP reads
``FocalLengthIn35mmFilm`` itself; one camera per model/size).  The largest model is used and the
others are reported.  pycolmap's own logging is silenced; progress goes to fusemap's logger.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import FusemapError

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


class SfmFailed(FusemapError):
    """SfM could not build a model (too few photos, too little overlap)."""


@dataclass
class SfmOptions:
    """``[sfm]`` in fusemap.toml."""

    max_image_size: int = 1024  # longest image side for feature extraction, px
    max_num_features: int = 4096  # SIFT features per image
    exhaustive_max_images: int = 40  # up to this many photos: every pair is matched
    sequential_overlap: int = 10  # longer sets: each photo against its next N
    threads: int = 2  # pycolmap threads
    seed: int = 0  # mapper random seed
    min_model_size: int = 3  # smaller models are dropped
    single_camera: bool = True  # one camera for all photos (one phone); False: one per photo
    # a walk is forward motion: COLMAP's defaults (0.95, 16 deg, 100) find no initial pair in
    # street sequences such as the Lund set; these register all 29 of its photos
    init_max_forward_motion: float = 0.9999  # initial pair may move along the view direction
    init_min_tri_angle_deg: float = 2.0  # initial pair's minimum triangulation angle
    init_min_num_inliers: int = 30  # initial pair's minimum verified matches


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
    reconstruction: Any = None  # the pycolmap.Reconstruction


def _silence() -> None:
    import pycolmap

    try:
        pycolmap.logging.minloglevel = 2
    except AttributeError:  # pragma: no cover - older pycolmap
        pass


def run(images_dir: Path, names: list[str], work_dir: Path, options: SfmOptions,
        progress: Callable[[str], None] | None = None) -> SfmResult:
    """Run SfM on the named photos of ``images_dir``; scratch files (database) go to
    ``work_dir``.  Raises :class:`SfmFailed` when no model of ``min_model_size`` images forms."""
    import pycolmap

    _silence()
    say = progress or (lambda msg: log.info(msg))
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
    timings: dict[str, float] = {}
    pycolmap.set_random_seed(options.seed)
    t0 = time.perf_counter()
    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = options.max_image_size
    ext.num_threads = options.threads
    ext.sift.max_num_features = options.max_num_features
    say(f"SfM: extracting features from {len(names)} photos")
    pycolmap.extract_features(db, images_dir, image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE if options.single_camera
                              else pycolmap.CameraMode.PER_IMAGE,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    timings["extract"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = options.threads
    if len(names) <= options.exhaustive_max_images:
        matching = "exhaustive"
        say(f"SfM: matching every pair ({len(names) * (len(names) - 1) // 2} pairs)")
        pycolmap.match_exhaustive(db, matching_options=mopt, device=pycolmap.Device.cpu)
    else:
        matching = f"sequential (overlap {options.sequential_overlap})"
        say(f"SfM: matching each photo with its next {options.sequential_overlap}")
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.quadratic_overlap = True
        pycolmap.match_sequential(db, matching_options=mopt, pairing_options=pairing,
                                  device=pycolmap.Device.cpu)
    timings["match"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    iopt = pycolmap.IncrementalPipelineOptions()
    iopt.random_seed = options.seed
    iopt.num_threads = options.threads
    iopt.min_model_size = options.min_model_size
    iopt.mapper.init_max_forward_motion = options.init_max_forward_motion
    iopt.mapper.init_min_tri_angle = options.init_min_tri_angle_deg
    iopt.mapper.init_min_num_inliers = options.init_min_num_inliers
    say("SfM: incremental mapping")
    models = pycolmap.incremental_mapping(db, images_dir, maps, options=iopt)
    timings["map"] = time.perf_counter() - t0
    if not models:
        raise SfmFailed("no model: the photos do not overlap enough (take photos closer "
                        "together, with more texture in view)")
    sizes = {k: m.num_reg_images() for k, m in models.items()}
    best = max(sizes, key=lambda k: sizes[k])
    rec = models[best]
    others = sorted((v for k, v in sizes.items() if k != best), reverse=True)
    return _result(rec, names, others, timings, matching)


def _result(rec, names: list[str], others: list[int], timings: dict[str, float],
            matching: str) -> SfmResult:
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
    pts = list(rec.points3D.values())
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
        reconstruction=rec)
