"""``fusemap run``'s products: the dense cloud in ENU (:mod:`pipeline.stages.dense`) and the
files in OUT/ (cloud.ply, cloud.las, sparse.ply, cameras.geojson, sparse/, the trajectory),
written through :class:`pipeline.project.Project`'s ``save_*``."""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.cache import StageCache, tree_digest
from pipeline.errors import FusemapError
from pipeline.outputs.las import las_file_name
from pipeline.photos import is_heif
from pipeline.project import Project, atomic_open, remove_stale_temporaries
from pipeline.stages import dense
from pipeline.stages.dense import DenseOptions
from pipeline.stages.georef import Similarity
from pipeline.stages.photo_set import capture_date
from pipeline.stages.sfm import readable_images

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


def photos_as_read(project: Project, names: list[str], work: Path, cache: StageCache) -> Path:
    """The folder that holds the photos ``names`` as pycolmap reads them: HEIC photos as their
    JPEG copies (:func:`pipeline.stages.sfm.readable_images`, cached by the SfM stage), the
    project's own folder when there is none."""
    if not any(is_heif(project.images_dir / n) for n in names):
        return project.images_dir
    return readable_images(
        project.images_dir, names,
        tree_digest([project.images_dir / n for n in names], project.images_dir), work, cache)


def dense_cloud(res: Any, sim3: Similarity, options: DenseOptions, photos: Path,
                cache: StageCache, work: Path, warnings: list[str], timings: dict[str, Any]
                ) -> tuple[Any, Any, dict[str, Any]]:
    """The dense cloud of the SfM model (:mod:`pipeline.stages.dense`), its photos read from
    ``photos`` (:func:`photos_as_read`), in ENU by the similarity, its colours, and
    report.json's ``dense`` part: the point count, the density in points per m^2 of ground
    (:func:`pipeline.stages.dense.density`: over the occupied 0.5 m cells, and over the
    horizontal convex hull), the method and its settings.  (None, None, part) when it is off or
    cannot be made (a warning says why; cloud.ply then holds the sparse points)."""
    if not options.enabled or res.reconstruction is None:
        return None, None, {"enabled": False}
    t0 = time.perf_counter()
    log.info("dense cloud: depth maps of the %d photos and their fusion", len(res.names))
    try:
        d = dense.run(res.reconstruction, photos, work / "dense", options, cache=cache)
    except FusemapError as e:
        warnings.append(f"no dense cloud ({e}): cloud.ply and cloud.las hold the sparse points")
        return None, None, {"enabled": True, "points": 0, "error": str(e)}
    timings["dense"] = round(time.perf_counter() - t0, 3)
    timings["dense_stages"] = d.timings_s
    xyz = sim3.apply(d.points_xyz)
    part = {"enabled": True, **d.summary(), "density": dense.density(xyz)}
    if not len(xyz):
        warnings.append("the dense cloud is empty: cloud.ply and cloud.las hold the sparse "
                        "points")
        return None, None, part
    return xyz, d.points_rgb, part


def write_sparse(reconstruction: Any, folder: Path) -> None:
    """The COLMAP model (local SfM frame): written to a scratch folder, then each file
    renamed into ``folder`` (a killed run leaves each file old or new, never the folder
    missing or a file half-written); files the new model does not have are removed."""
    with tempfile.TemporaryDirectory(dir=folder.parent, prefix=f".{folder.name}.",
                                     suffix=".tmp") as tmp:
        reconstruction.write(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(folder)
        new = sorted(Path(tmp).iterdir())
        for f in new:
            with atomic_open(folder / f.name) as dst:
                dst.write(f.read_bytes())
        for f in folder.iterdir():
            if f.is_file() and f.name not in {n.name for n in new}:
                f.unlink()


def camera_sigma(sim3: Similarity, centres_sfm: NDArray[np.float64],
                 pos_sigma_m: NDArray[np.float64], from_track: bool = False
                 ) -> NDArray[np.float64]:
    """Each georeferenced camera centre's one sigma (east, north, up): the similarity fit's
    predictive covariance at the SfM centre (the scale's, rotation's and translation's
    uncertainty), times the positions' variance factor where the fit is observable and has
    no control points (which weigh it in already), plus the error the position priors share
    (``position_shared_error_m``: geotags that agree far better than their stated accuracy).
    The position priors' sigma is not the camera's: photos-only, the geotags' 3 m said so of
    cameras placed to 0.65-0.76 m RMS on the rendered walk (the predictive sigma there:
    0.90-1.47 m, every camera within 2 sigma).  Where the fit has no covariance, the priors'
    sigma.  Positions read off one fused track (``from_track``) share its error, above all
    the mean of its GNSS fixes' errors, which no count of cameras averages away: the fit's
    translation variance (its predictive variance at the cameras' centroid) is replaced by
    the track's own there, and the scale's and rotation's part (the rest) is kept
    (bench_georef seed 2: the predictive 0.39 m north alone covered 47 % of the cameras
    within 2 sigma)."""
    n = len(centres_sfm)
    prior = np.broadcast_to(np.where(np.isfinite(pos_sigma_m), pos_sigma_m, np.nan),
                            (n, 3)).astype(float)
    if sim3.cov is None or n == 0:
        return prior
    rep = sim3.report
    c = np.asarray(centres_sfm, dtype=float)
    var = np.clip(np.diagonal(sim3.predicted_cov(c), axis1=1, axis2=2), 0.0, None)
    vf = float(rep.get("position_variance_factor", 1.0)) \
        if rep.get("scale_observable", True) and "control" not in rep else 1.0
    var = var * vf
    var = var + np.square(np.asarray(rep.get("position_shared_error_m", [0.0] * 3)))[None, :]
    if from_track:
        v0 = np.clip(np.diagonal(sim3.predicted_cov(c.mean(axis=0, keepdims=True)),
                                 axis1=1, axis2=2), 0.0, None)
        var = np.clip(var - vf * v0, 0.0, None) + np.square(prior)
    sig = np.sqrt(var)
    return np.where(np.isfinite(sig), sig, prior)


def write_products(project: Project, res: Any, sim3: Similarity, cloud: tuple[Any, Any],
                   origin: dict[str, float], *, photo_t: NDArray[np.float64],
                   t_log: NDArray[np.float64], pos_sigma_m: NDArray[np.float64],
                   las_format: str, las_heights: str, track: Any, from_track: bool = False
                   ) -> tuple[dict[str, Any], list[str]]:
    """cloud.ply, cloud.las (or .laz), sparse.ply, cameras.geojson (the cameras at their
    log-clock times ``t_log`` with their own sigma, :func:`camera_sigma`), sparse/ and, with a
    fused ``track``, trajectory.csv and .geojson; the LAS header's summary and the files'
    names."""
    las_name = las_file_name(las_format)
    project.out_dir.mkdir(parents=True, exist_ok=True)
    log.info("writing cloud.ply, %s, sparse.ply, cameras.geojson, sparse/", las_name)
    las_info = project.save_cloud(cloud[0], cloud[1], origin, capture_date(photo_t),
                                  heights=las_heights, las_format=las_format)
    project.save_sparse_ply(sim3.apply(res.points_xyz), res.points_rgb, origin)
    centres = sim3.apply(res.centres)
    sig = camera_sigma(sim3, res.centres, pos_sigma_m, from_track)
    project.save_cameras(res.names, np.nan_to_num(t_log, nan=0.0), centres,
                         sim3.R @ res.world_from_camera, sig, origin)
    write_sparse(res.reconstruction, project.out_dir / "sparse")
    outputs = ["cloud.ply", las_name, "sparse.ply", "cameras.geojson", "sparse/"]
    if track is not None:
        outputs += project.save_trajectory(track)
    return las_info, outputs
