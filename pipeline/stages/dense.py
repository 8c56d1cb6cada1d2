"""Dense point clouds on the CPU: depth maps by PatchMatch stereo in numba, fused by COLMAP.

For every registered photo of a pycolmap ``Reconstruction`` (the SfM frame):

1. the model is undistorted into a COLMAP dense workspace (``pycolmap.undistort_images``:
   ``images/``, ``sparse/``, ``stereo/``);
2. its source views are chosen from the sparse model
   (:func:`pipeline.stages.dense_views.select_sources`): photos sharing its 3D points, each
   shared point scored by the triangulation angle (nothing below
   ``MIN_SOURCE_ANGLE_DEG``, full weight from ``GOOD_SOURCE_ANGLE_DEG``) and the ratio of the
   distances to it (a photo seeing the point from twice as far counts a quarter), then taken
   greedily so that a second photo on the same side counts less (a forward walk needs the
   photos behind it for the near ground and those ahead for the far facades).  They are
   written to ``stereo/patch-match.cfg`` as COLMAP reads them;
3. a depth and a normal map at ``max_image_size`` by PatchMatch stereo (Bleyer et al. 2011;
   red-black checkerboard propagation over eight neighbouring regions and random refinement
   as in Gipuma / ACMH): each pixel holds a plane, scored per source view by 1 - NCC of a
   window and its homography image, averaged over the best ``top_k`` views that see the plane
   from the front (incidence below ``MAX_INCIDENCE_DEG``) at a usable triangulation angle
   and scale.  The depth range of a photo comes from the sparse points it sees.  The search
   runs coarse to fine (random planes at half size, then the upsampled planes at full size);
   the ``high`` preset adds a geometric pass as COLMAP's: PatchMatch again with each view's
   forward-backward reprojection error through the source's depth map added to its cost, so
   that the maps agree.
   Pixels whose plane stays poor (cost above ``max_cost``), whose window has no texture, or
   that lie within ``TEXTURELESS_MARGIN`` windows of the sky are left empty.  The maps go to
   ``stereo/depth_maps`` and ``stereo/normal_maps`` as ``NAME.geometric.bin`` (with the
   geometric pass its inputs as ``NAME.photometric.bin``);
4. the maps are fused by ``pycolmap.stereo_fusion`` (``stereo/fusion.cfg``): COLMAP's
   consistency filter merges the pixels of different photos that agree in depth
   (``max_depth_error``), reprojection (``max_reproj_error_px``) and normal
   (``max_normal_error_deg``); points that fewer than ``min_consistent_views`` photos support,
   or whose photos' rays meet at less than ``min_triangulation_deg``, are dropped (from
   ``fused.ply.vis``).  Colours come from the photos;
5. the fused points are checked against every photo's map
   (:func:`pipeline.stages.dense_workspace.occluded_points`): a point that lies more than 10 %
   behind what a photo's map sees there is occluded in that photo, one within 10 % of the map
   is seen; points occluded in more than twice the photos that see them are dropped (wrong far
   depths that two photos agreed on: points under the street, inside walls).  On the rendered
   walks (cached SfM models, seeds 0-3) this drops 38-59 % of the points more than 1 m off
   and 0.2-5.8 % of those within 3x the median error.

One photo is processed at a time (its sources are read again through a small cache of
prepared photos; the geometric pass reads the sources' maps back from the workspace), so the
depth maps' peak memory does not grow with the number of photos (walk: 289 MB for 10 photos,
293 MB for 30); the fusion runs on COLMAP's cached workspace, bounded by ``FUSION_CACHE_GB``,
and grows only with the fused points (about 1 KB each inside pycolmap's fusion).  The
kernels draw their random numbers from a hash of (seed, pass, pixel), so a depth map is the
same whatever the number of threads.  With CUDA
(``pycolmap.has_cuda``, e.g. ``pycolmap-cuda12``) the depth maps come from
``pycolmap.patch_match_stereo`` instead, with the same source views.

Why PatchMatch (measured on the rendered walk, ``benchmarks/bench_dense.py``, BENCHMARKS.md):
OpenCV's StereoSGBM needs rectified pairs, and a walk's photos look along their baselines (the
epipole lies inside the image for every chosen pair of the walk), where planar rectification
does not exist; a fronto-parallel plane sweep (96 planes) with the same cost, views and fusion
took 4.7x PatchMatch's time (both without the geometric pass: 182 s against 39 s) for 44 % of
its points and 36 % of its completeness (the ground, which a walking camera sees at 50-80
degrees incidence, is not fronto-parallel).

Pixel convention: pixel (row, col) of a depth map is the point (x, y) = (col, row) of the
camera scaled to the map's size, which is how COLMAP's fusion reads it; photos are resampled
to that grid before matching.  ``pycolmap.NormalMap.from_array`` is not used: in 4.2.1 it
copies the (H, W, 3) array's interleaved bytes into COLMAP's planar layout
(:func:`pipeline.stages.dense_workspace.write_normal_map`).

The modules: the numba kernels (:mod:`pipeline.stages.dense_kernels`), one photo's maps
(:mod:`pipeline.stages.dense_depth`), the views and their sources
(:mod:`pipeline.stages.dense_views`), the workspace's files and the fusion
(:mod:`pipeline.stages.dense_workspace`); this one is the stage: options, presets, the cache.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull

from pipeline.cache import StageCache, tree_digest
from pipeline.cache import key as cache_key
from pipeline.errors import FusemapError
from pipeline.options import NON_NEGATIVE, POSITIVE, THREADS, Range, option
from pipeline.progress import progress as report_progress
from pipeline.stages.dense_depth import (
    GEOM_MAX_PX,
    GEOM_WEIGHT,
    MAX_INCIDENCE_DEG,
    MAX_SCALE,
    MAX_TRIANGULATION_DEG,
    MIN_TEXTURE,
    MIN_TRIANGULATION_DEG,
    MIN_VALID_VIEWS,
    TEXTURELESS_MARGIN,
    compute_depth_map,
    refine_geometric,
)
from pipeline.stages.dense_views import (
    DEPTH_RANGE_WIDEN,
    GOOD_SOURCE_ANGLE_DEG,
    MIN_SOURCE_ANGLE_DEG,
    ImageCache,
    View,
    depth_range,
    map_size,
    read_views,
    scaled_K,
    select_sources,
)
from pipeline.stages.dense_workspace import (
    FUSION_CHECK_IMAGES,
    OCCLUDED_PER_SEEN,
    VISIBILITY_DEPTH_TOL,
    DenseFailed,
    fuse,
    occluded_points,
    read_mat,
    write_depth_map,
    write_normal_map,
)
from pipeline.stages.sfm import quiet_pycolmap

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: bump when the depth maps or the fused cloud change for the same inputs and options
DENSE_VERSION = 3
#: the undistorted workspace photos' longest side, in depth-map sizes
UNDISTORT_SIZE_FACTOR = 2
#: prepared photos (grey, on the map's grid) kept for the next photos' sources
IMAGE_CACHE = 12


# ----------------------------------------------------------------------------------- options
#: quality presets: the depth maps' longest side (px); source views per photo and how many of
#: them (the best) a pixel's cost averages; PatchMatch iterations at half that size, at full
#: size, and in the geometric pass (0: none; on the walk it adds ~25 % to the time for a 9 %
#: lower median error and 1 point more completeness); the window (radius and step, px on the
#: map); the largest matching cost kept (1 - NCC, plus in the geometric pass the weight of
#: max_geom_error_px)
PRESETS: dict[str, dict[str, Any]] = {
    "fast": {"max_image_size": 320, "source_views": 3, "top_k": 2, "coarse_iterations": 2,
             "fine_iterations": 1, "geom_iterations": 0, "window_radius": 4, "window_step": 2,
             "max_cost": 0.4, "max_geom_error_px": 1.0},
    "default": {"max_image_size": 480, "source_views": 3, "top_k": 2, "coarse_iterations": 2,
                "fine_iterations": 1, "geom_iterations": 0, "window_radius": 4,
                "window_step": 2, "max_cost": 0.4, "max_geom_error_px": 1.0},
    "high": {"max_image_size": 640, "source_views": 5, "top_k": 3, "coarse_iterations": 3,
             "fine_iterations": 2, "geom_iterations": 2, "window_radius": 4, "window_step": 2,
             "max_cost": 0.4, "max_geom_error_px": 1.0},
}
QUALITIES = tuple(PRESETS)


@dataclass
class DenseOptions:
    """``[dense]`` in fusemap.toml."""

    enabled: bool = option(
        True, "compute the dense cloud (cloud.ply/.las); false: the sparse points")
    quality: str = option("default", 'preset: "fast", "default" or "high"', choices=QUALITIES)
    max_image_size: int = option(
        0, "longest side of the depth maps, px; 0: the preset's", range=NON_NEGATIVE)
    source_views: int = option(
        0, "source photos per photo; 0: the preset's", range=Range(0, True, 32))
    min_consistent_views: int = option(
        2, "photos whose pixels must agree on a point", range=Range(2, True, 100))
    max_reproj_error_px: float = option(
        0.7, "fusion: reprojection error between agreeing pixels, px", range=POSITIVE)
    max_depth_error: float = option(
        0.02,
        "fusion: relative depth difference between agreeing pixels",
        range=Range(0.0, False, 1.0))
    max_normal_error_deg: float = option(
        25.0,
        "fusion: normal difference between agreeing pixels, degrees",
        range=Range(0.0, False, 180.0))
    # fused points whose photos' rays meet at less than this are dropped (poorly triangulated)
    min_triangulation_deg: float = option(
        4.0,
        "fused points whose photos' rays meet at less than this (degrees) are dropped",
        range=Range(0.0, True, 90.0, False))
    threads: int = option(2, "numba threads (and COLMAP's)", range=THREADS)
    seed: int = option(0, "PatchMatch random seed", range=NON_NEGATIVE)
    gpu: bool = option(True, "with CUDA: pycolmap's patch_match_stereo instead of the CPU kernels")

    def resolved(self) -> dict[str, Any]:
        """The preset with this object's explicit values over it."""
        if self.quality not in PRESETS:
            raise FusemapError(f"[dense] quality = {self.quality!r}: use one of "
                               f"{', '.join(QUALITIES)}")
        p = dict(PRESETS[self.quality])
        if self.max_image_size > 0:
            p["max_image_size"] = int(self.max_image_size)
        if self.source_views > 0:
            p["source_views"] = int(self.source_views)
        p["top_k"] = min(p["top_k"], p["source_views"])
        return p


@dataclass
class DenseResult:
    """The fused cloud in the SfM frame, and how it was made."""

    points_xyz: NDArray[np.float64]  # (n, 3) SfM frame
    points_rgb: NDArray[np.uint8]  # (n, 3)
    points_normal: NDArray[np.float32]  # (n, 3) unit normals, SfM frame
    method: str
    photos: int  # photos with a depth map
    depth_map_size: tuple[int, int]  # (width, height) of the first photo's map
    valid_pixels: dict[str, int] = field(default_factory=dict)  # per photo: pixels kept
    sources: dict[str, list[str]] = field(default_factory=dict)  # per photo: its source views
    timings_s: dict[str, float] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    occluded_dropped: int = 0  # fused points that the other photos' maps see through

    def summary(self) -> dict[str, Any]:
        return {"points": int(len(self.points_xyz)), "method": self.method,
                "photos": self.photos, "depth_map_size": list(self.depth_map_size),
                "occluded_dropped": self.occluded_dropped, "settings": self.settings}


# ------------------------------------------------------------------------------ the stage
def _constants() -> list[float]:
    """The module constants that change the cloud (part of the stage's cache key)."""
    return [MIN_SOURCE_ANGLE_DEG, GOOD_SOURCE_ANGLE_DEG, MIN_TRIANGULATION_DEG,
            MAX_TRIANGULATION_DEG, MAX_INCIDENCE_DEG, MIN_TEXTURE, MAX_SCALE, *DEPTH_RANGE_WIDEN,
            TEXTURELESS_MARGIN, MIN_VALID_VIEWS, GEOM_WEIGHT, GEOM_MAX_PX, FUSION_CHECK_IMAGES,
            UNDISTORT_SIZE_FACTOR, VISIBILITY_DEPTH_TOL, OCCLUDED_PER_SEEN]


def _model_digest(folder: Path) -> list[tuple[str, str]]:
    return tree_digest(sorted(p for p in folder.iterdir() if p.is_file()), folder)


def run(reconstruction, images_dir: Path, work_dir: Path, options: DenseOptions,
        cache: StageCache | None = None,
        progress: Callable[[str], None] | None = None) -> DenseResult:
    """Depth maps of every registered photo of ``reconstruction`` (pycolmap, SfM frame) and
    their fusion; scratch files go to ``work_dir``.  With a ``cache``, the result is reused
    when the model, the photos' bytes and the options are unchanged."""
    import pycolmap  # heavy: imported where it is used

    quiet_pycolmap()
    say = progress or (lambda msg: log.info(msg))
    preset = options.resolved()
    cache = cache or StageCache(None)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    model_dir = work_dir / "dense-model"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    model_dir.mkdir()
    reconstruction.write(str(model_dir))
    names = sorted(im.name for im in reconstruction.images.values() if im.has_pose)
    if len(names) < 2 or reconstruction.num_points3D() < 5:
        raise DenseFailed(f"{len(names)} photos and {reconstruction.num_points3D()} sparse "
                          "points: a dense cloud needs at least 2 photos and 5 points")
    gpu = bool(options.gpu and getattr(pycolmap, "has_cuda", False))
    method = "COLMAP PatchMatch stereo (CUDA)" if gpu else "PatchMatch stereo (numba, CPU)"
    settings = {"quality": options.quality, **preset,
                "min_consistent_views": options.min_consistent_views,
                "max_reproj_error_px": options.max_reproj_error_px,
                "max_depth_error": options.max_depth_error,
                "max_normal_error_deg": options.max_normal_error_deg,
                "min_triangulation_deg": options.min_triangulation_deg}
    k = cache_key("dense", DENSE_VERSION, pycolmap.__version__, _model_digest(model_dir),
                  tree_digest([Path(images_dir) / n for n in names], Path(images_dir)),
                  settings, options.seed, gpu, _constants())
    hit = cache.get("dense", k)
    if hit is not None:
        return _load(hit)
    ws = work_dir / "dense"
    if ws.exists():
        shutil.rmtree(ws)
    t0 = time.perf_counter()
    say(f"dense: undistorting {len(names)} photos")
    uopt = pycolmap.UndistortCameraOptions()
    # the workspace's photos at twice the maps' size at most (they are shrunk for matching
    # anyway; the fusion takes its colours from them)
    uopt.max_image_size = UNDISTORT_SIZE_FACTOR * int(preset["max_image_size"])
    pycolmap.undistort_images(str(ws), str(model_dir), str(images_dir), image_names=names,
                              undistort_options=uopt, num_threads=options.threads)
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    views = read_views(rec)
    points = {pid: np.asarray(p.xyz, dtype=float) for pid, p in rec.points3D.items()}
    order = sorted(views, key=lambda i: views[i].name)
    sources = {i: select_sources(views, points, i, preset["source_views"]) for i in order}
    timings["undistort"] = round(time.perf_counter() - t0, 3)
    stereo = ws / "stereo"
    # the source views, in COLMAP's format (patch_match_stereo reads it)
    (stereo / "patch-match.cfg").write_text("".join(
        f"{views[i].name}\n{', '.join(views[j].name for j in sources[i])}\n"
        for i in order if sources[i]))
    t0 = time.perf_counter()
    sizes: dict[str, tuple[int, int]] = {}
    if gpu:
        valid = _gpu_depth_maps(ws, preset, options)
    else:
        _set_threads(options.threads)
        valid, sizes = _cpu_depth_maps(ws, views, points, order, sources, preset, options, say)
    timings["depth_maps"] = round(time.perf_counter() - t0, 3)
    with_maps = [views[i].name for i in order if views[i].name in valid]
    if not with_maps:
        raise DenseFailed("no depth map could be computed (no photo has source views)")
    (stereo / "fusion.cfg").write_text("".join(f"{n}\n" for n in with_maps))
    t0 = time.perf_counter()
    say(f"dense: fusing {len(with_maps)} depth maps")
    report_progress("fuse depth maps", 0, len(with_maps), "photos")
    xyz, rgb, nrm = fuse(ws, options)
    report_progress("fuse depth maps", len(with_maps), len(with_maps), "photos")
    timings["fusion"] = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    drop = _occluded(stereo, xyz, [views[i] for i in order if views[i].name in valid])
    xyz, rgb, nrm = xyz[~drop], rgb[~drop], nrm[~drop]
    timings["visibility"] = round(time.perf_counter() - t0, 3)
    timings["total"] = round(time.perf_counter() - t_all, 3)
    first = sizes.get(with_maps[0], map_size(views[order[0]], preset["max_image_size"]))
    result = DenseResult(xyz, rgb, nrm, method, len(with_maps), first, valid,
                         {views[i].name: [views[j].name for j in sources[i]] for i in order},
                         timings, settings, int(drop.sum()))
    _store(result, work_dir / "dense-entry", cache, k)
    return result


def _cpu_depth_maps(ws: Path, views: dict[int, View], points: dict[int, NDArray],
                    order: list[int], sources: dict[int, list[int]], preset: dict[str, Any],
                    options: DenseOptions, say: Callable[[str], None]
                    ) -> tuple[dict[str, int], dict[str, tuple[int, int]]]:
    """Both passes over the photos, one photo at a time: the photometric maps
    (``NAME.photometric.bin``), then, when the preset has ``geom_iterations``, the geometric
    ones from them (``NAME.geometric.bin``; else the photometric maps are written under that
    name).  Returns each photo's kept pixels and map size."""
    stereo = ws / "stereo"
    images = ImageCache(ws / "images", IMAGE_CACHE)
    geometric = preset.get("geom_iterations", 0) > 0
    todo = [i for i in order if sources[i] and depth_range(views[i], points) is not None]
    n = len(order)
    say(f"dense: depth maps of {n} photos ({options.quality}: {preset['max_image_size']} px, "
        f"{preset['source_views']} source views{', geometric pass' if geometric else ''})")
    task = "dense depth maps" + (" (photometric)" if geometric else "")
    report_progress(task, 0, n, "photos")
    valid: dict[str, int] = {}
    sizes: dict[str, tuple[int, int]] = {}
    kind = "photometric" if geometric else "geometric"
    for done, i in enumerate(order, start=1):
        drange = depth_range(views[i], points)
        if i in todo and drange is not None:
            v = views[i]
            depth, nrm, _, _ = compute_depth_map(v, [views[j] for j in sources[i]], images,
                                                 drange, preset, options.seed)
            write_depth_map(stereo / "depth_maps" / f"{v.name}.{kind}.bin", depth)
            write_normal_map(stereo / "normal_maps" / f"{v.name}.{kind}.bin", nrm)
            valid[v.name] = int((depth > 0).sum())
            sizes[v.name] = (depth.shape[1], depth.shape[0])
            del depth, nrm
        report_progress(task, done, n, "photos")
    if not geometric:
        return valid, sizes
    task = "dense depth maps (geometric)"
    report_progress(task, 0, n, "photos")
    maps = stereo / "depth_maps"
    for done, i in enumerate(order, start=1):
        v = views[i]
        if v.name in valid:
            srcs = [views[j] for j in sources[i] if views[j].name in valid]
            drange = depth_range(v, points)
            if drange is not None and len(srcs) >= min(MIN_VALID_VIEWS, len(sources[i])):
                depth = read_mat(maps / f"{v.name}.photometric.bin")
                nrm = read_mat(stereo / "normal_maps" / f"{v.name}.photometric.bin")
                src_depths = [read_mat(maps / f"{s.name}.photometric.bin") for s in srcs]
                depth, nrm, _ = refine_geometric(v, srcs, images, drange,
                                                 preset, options.seed, depth, nrm, src_depths)
                del src_depths
            else:
                depth = read_mat(maps / f"{v.name}.photometric.bin")
                nrm = read_mat(stereo / "normal_maps" / f"{v.name}.photometric.bin")
            write_depth_map(maps / f"{v.name}.geometric.bin", depth)
            write_normal_map(stereo / "normal_maps" / f"{v.name}.geometric.bin", nrm)
            valid[v.name] = int((depth > 0).sum())
            del depth, nrm
        report_progress(task, done, n, "photos")
    return valid, sizes


def _occluded(stereo: Path, xyz: NDArray, views: list[View]) -> NDArray[np.bool_]:
    """The fused points that the photos' geometric depth maps see behind a surface
    (:func:`pipeline.stages.dense_workspace.occluded_points`), the maps read one at a time."""
    def maps() -> Iterator[tuple[NDArray, NDArray, NDArray, NDArray]]:
        for v in views:
            path = stereo / "depth_maps" / f"{v.name}.geometric.bin"
            if path.exists():
                D = read_mat(path)
                yield D, scaled_K(v, (D.shape[1], D.shape[0])), v.R, v.t

    return occluded_points(xyz, maps())[0]


def _set_threads(n: int) -> None:
    numba.set_num_threads(max(1, min(int(n), int(getattr(numba.config, "NUMBA_NUM_THREADS",
                                                             1)))))


def _gpu_depth_maps(ws: Path, preset: dict[str, Any], options: DenseOptions) -> dict[str, int]:
    """COLMAP's CUDA PatchMatch on the workspace (photometric then geometric consistency),
    with this module's source views (patch-match.cfg)."""
    import pycolmap  # heavy: imported where it is used

    popt = pycolmap.PatchMatchOptions()
    popt.max_image_size = int(preset["max_image_size"])
    popt.geom_consistency = True  # COLMAP runs the photometric pass, then the geometric one
    popt.filter = True
    popt.num_threads = int(options.threads)
    pycolmap.patch_match_stereo(str(ws), options=popt)
    out = {}
    for f in sorted((ws / "stereo" / "depth_maps").glob("*.geometric.bin")):
        out[f.name[:-len(".geometric.bin")]] = int((read_mat(f) > 0).sum())
    return out


def _store(result: DenseResult, entry: Path, cache: StageCache, k: str) -> None:
    if cache.folder is None:
        return
    if entry.exists():
        shutil.rmtree(entry)
    entry.mkdir(parents=True)
    np.savez(entry / "cloud.npz", xyz=result.points_xyz, rgb=result.points_rgb,
             normal=result.points_normal)
    meta = asdict(result)
    for f in ("points_xyz", "points_rgb", "points_normal"):
        meta.pop(f)
    (entry / "meta.json").write_text(json.dumps(meta))
    cache.put("dense", k, entry)


def _load(entry: Path) -> DenseResult:
    with np.load(entry / "cloud.npz") as z:
        xyz, rgb, nrm = z["xyz"], z["rgb"], z["normal"]
    meta = json.loads((entry / "meta.json").read_text())
    meta["depth_map_size"] = tuple(meta["depth_map_size"])
    return DenseResult(points_xyz=xyz, points_rgb=rgb, points_normal=nrm, **meta)


# ------------------------------------------------------------------------------ density
def density(xyz: NDArray, cell_m: float = 0.5) -> dict[str, float]:
    """Points per square metre of ground (horizontal x, y of an ENU cloud): over the occupied
    ``cell_m`` grid cells (``per_m2_occupied``, the area the cloud covers), and over its
    horizontal convex hull (``per_m2_hull``, which counts the gaps inside it too)."""
    xyz = np.asarray(xyz, dtype=float)
    out = {"points": int(len(xyz)), "cell_m": cell_m}
    if len(xyz) < 3:
        return {**out, "occupied_m2": 0.0, "per_m2_occupied": 0.0, "hull_m2": 0.0,
                "per_m2_hull": 0.0}
    cells = np.unique(np.floor(xyz[:, :2] / cell_m).astype(np.int64), axis=0)
    occ = float(len(cells) * cell_m * cell_m)
    try:
        hull = float(ConvexHull(xyz[:, :2]).volume)  # a 2-D hull's volume is its area
    except Exception:  # noqa: BLE001 - collinear points: no area
        hull = 0.0
    return {**out, "occupied_m2": round(occ, 3),
            "per_m2_occupied": round(len(xyz) / occ, 3) if occ > 0 else 0.0,
            "hull_m2": round(hull, 3),
            "per_m2_hull": round(len(xyz) / hull, 3) if hull > 0 else 0.0}
