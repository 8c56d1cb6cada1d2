"""``fusemap run PROJECT``: photos (+ a phone log) to a georeferenced, levelled point cloud.

Stages: list and read the photos (EXIF), SfM (pycolmap), fuse the log when there is one
(:mod:`pipeline.stages.fuse`), find the camera clock offset and camera_from_device (SfM rotations vs
the gyro, :mod:`pipeline.stages.timesync`), build each camera's priors (fused pose at the photo's
time, or the EXIF geotag and orientation flag), fit the SfM-to-ENU similarity
(:mod:`pipeline.stages.georef`), and write cloud.ply, cloud.las, cameras.geojson, sparse/,
report.json and a rendered view.
"""

from __future__ import annotations

import datetime
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from fusion_core import AngularRate
from fusion_core.rotation import interpolate_rotations
from pipeline.cache import StageCache
from pipeline.errors import BadInputError, FusemapError
from pipeline.outputs import report_html
from pipeline.project import Project, atomic_open, atomic_write, remove_stale_temporaries
from pipeline.stages.dense import DenseOptions
from pipeline.stages.fuse import (
    HORIZONTAL_ACCURACY_PER_SIGMA,
    FuseOptions,
    write_html_report,
    write_report,
)
from pipeline.stages.sfm import SfmOptions

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: the paper's sigma of an orientation flag's up vector
ORIENTATION_FLAG_SIGMA_RAD = float(np.radians(45.0))
#: a Mapillary accelerometer vector (gravity at the shot, hand-held): one sigma
PHOTO_ACCEL_SIGMA_RAD = float(np.radians(3.0))
#: photo compasses whose residual against the fit is beyond this (RMS) are dropped
COMPASS_DISAGREE_DEG = 45.0
#: a drone gimbal's attitude (DJI XMP): one sigma of the up vector from its pitch and roll
GIMBAL_UP_SIGMA_RAD = float(np.radians(2.0))
#: ... and of its yaw: a photo's own error, and the flight's common one (a drone compass errs
#: and drifts alike for every photo of a flight: spread over the n photos so that together
#: they count once, sqrt(photo^2 + n flight^2) each)
GIMBAL_YAW_PHOTO_SIGMA_DEG = 3.0
GIMBAL_YAW_FLIGHT_SIGMA_DEG = 7.0
#: the orientation-flag prior is for photos taken roughly level: none for a photo whose
#: attitude (gimbal pitch) or accelerometer vector puts its optical axis further than this
#: from the horizon
FLAG_MAX_PITCH_DEG = 45.0
#: the phone's rear camera: camera x = device x, y = -device y, z = -device z
PHONE_CAMERA_FROM_DEVICE = np.diag([1.0, -1.0, -1.0])
#: a phone whose stored pixels are landscape with the device's +x up (the sensor's native
#: orientation on iPhones, EXIF Orientation 1): camera x = -device y, y = -device x, z = -device z
LANDSCAPE_CAMERA_FROM_DEVICE = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: up in COLMAP camera axes for EXIF orientation flags (COLMAP's gravity prior, negated)
FLAG_UP_CAMERA = {1: (0.0, -1.0, 0.0), 3: (0.0, 1.0, 0.0), 6: (-1.0, 0.0, 0.0),
                  8: (1.0, 0.0, 0.0)}


@dataclass
class RunOptions:
    """``[run]`` in fusemap.toml."""

    default_geotag_accuracy_m: float = 10.0  # when a photo reports none (the paper's phone)
    time_offset_search_s: float = 10.0  # camera clock offset search range, +- s
    compass_default_sigma_deg: float = 15.0  # a photo compass without an accuracy (phones)
    render_view: bool = True  # write view.png (headless open3d)
    # the camera clock's zone for photos whose DateTimeOriginal has no offset: an IANA name
    # ("Europe/Berlin") or a UTC offset ("+02:00"); "" infers it from the GPS time stamp
    timezone: str = ""
    # the point cloud's Z: "ellipsoidal" (WGS84 h) or "egm2008" (orthometric, needs PROJ's
    # geoid grid us_nga_egm08_25.tif on this machine); the CRS in the file says which
    las_heights: str = "ellipsoidal"
    las_format: str = "las"  # "las" (cloud.las) or "laz" (cloud.laz, lazrs)
    # the photos' geotags join the log's GNSS fixes as constant nodes on rigid bodies at the
    # photo times (when the camera app and the logger read the same receiver their errors are
    # correlated, which the fusion does not know: turn this off for such phones)
    geotags_in_fusion: bool = True
    # a second fusion with the georeferenced SfM cameras' headings as constant nodes, when they
    # are known better than the heading the log gives by itself
    sfm_headings: bool = True
    sfm_heading_min_sigma_deg: float = 0.5  # floor on the similarity's yaw sigma
    sfm_heading_photo_sigma_deg: float = 1.0  # per photo: SfM rotation noise, hand wobble
    # the trajectory's fusion gets the georeferenced SfM camera centres as position constant
    # nodes (sigma: the similarity's predictive sigma and sfm_position_sigma_m)
    sfm_positions_in_trajectory: bool = True
    sfm_position_sigma_m: float = 0.05  # SfM camera centre noise and the lever arm, one sigma
    sfm: SfmOptions = field(default_factory=SfmOptions)
    fuse: FuseOptions = field(default_factory=FuseOptions)
    dense: DenseOptions = field(default_factory=DenseOptions)  # [dense]


def _photos(project: Project, timezone: str = "") -> tuple[list[Path], list[Any], list[str]]:
    """The photos that read, their metadata, and the warnings: skipped files, unreadable
    photos, and the photos' notes as one line per kind (count and first file,
    :func:`pipeline.photos.exif.summarize_notes`); each photo's own notes are in
    :func:`_photo_notes`.
    ``timezone`` (``--timezone``, ``[run] timezone``) is the camera clock's zone for photos
    whose time has no offset."""
    from pipeline.photos.exif import list_photos, parse_timezone, read_photo_meta, summarize_notes

    if not project.images_dir.is_dir():
        raise BadInputError("no images/ folder", path=str(project.root),
                            fix="put the photos in PROJECT/images/")
    try:
        tz = parse_timezone(timezone) if timezone else None
    except ValueError as e:
        raise BadInputError(f"timezone {timezone!r} {e}", path=str(project.options_path),
                            fix='set --timezone or [run] timezone to e.g. "Europe/Berlin" or '
                                '"+02:00"') from None
    paths, non_images = list_photos(project.images_dir)
    warnings = [f"skipped {line}" for line in non_images]
    metas = []
    keep = []
    for p in paths:
        try:
            m = read_photo_meta(p, tz_offset_h=tz)
        except BadInputError as e:
            warnings.append(str(e))
            continue
        keep.append(p)
        metas.append(m)
    if not keep:
        raise BadInputError("no usable photos", path=str(project.images_dir),
                            fix="add JPEG/PNG/TIFF/HEIC photos of the scene")
    lines = summarize_notes(_photo_notes(keep, metas))
    for line in lines:  # once per kind (each photo's notes are logged at DEBUG)
        log.debug("photos: %s", line)
    warnings += lines
    return keep, metas, warnings


def _photo_notes(paths: list[Path], metas: list[Any]) -> dict[str, list[str]]:
    """Each photo's notes by file name (report.json's photos.notes; photos without notes are
    left out)."""
    # a name that is not UTF-8 is shown escaped (printing it would fail)
    return {os.fsencode(p.name).decode("utf-8", errors="backslashreplace"): list(m.warnings)
            for p, m in zip(paths, metas, strict=True) if m.warnings}


def run(project: Project, options: RunOptions | None = None, *, sfm_result: Any = None,
        use_log: bool = True, force: bool = False, use_cache: bool = True) -> dict[str, Any]:
    """The whole job; returns report.json's content (plus the timings, written to
    timings.json).  ``sfm_result`` reuses an SfM model of the same photos (benchmarks compare
    alignments on one model); ``use_log=False`` ignores ``sensors/`` (the photos-only route).
    Stage results are cached in ``OUT/.cache`` (``use_cache``); ``force`` recomputes them."""
    from pipeline.outputs import export
    from pipeline.stages import sfm
    from pipeline.stages.fuse import (
        fuse_cached,
        load_log,
        log_digest,
        trajectory_csv,
        trajectory_geojson,
    )

    options = options or RunOptions()
    # before any work: an unknown value, a missing geoid grid or LAZ backend fails now
    export.check_las_options(options.las_heights, options.las_format)
    las_name = export.las_file_name(options.las_format)
    t_all = time.perf_counter()
    cache = StageCache(project.cache_dir if use_cache else None, force=force)
    cache.clean_temporaries()
    remove_stale_temporaries(project.out_dir)
    log.info("reading the photos' metadata")
    paths, metas, warnings = _photos(project, options.timezone)
    by_name = {p.name: m for p, m in zip(paths, metas, strict=True)}
    names = [p.name for p in paths]
    timings: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="fusemap-sfm-") as work:
        t0 = time.perf_counter()
        res = sfm_result if sfm_result is not None else sfm.run(
            project.images_dir, names, Path(work), options.sfm, cache=cache,
            geotags=[(m.lat_deg, m.lon_deg) if m.lat_deg is not None and m.lon_deg is not None
                     else None for m in metas])
        # the focal length against the photos' EXIF, held where the images cannot separate
        # it from the distance (pipeline.photos.intrinsics)
        from pipeline.photos.intrinsics import check_focal

        res, sfm_part, focal_warnings = check_focal(res, by_name, options.sfm.refine_focal,
                                                    options.sfm.threads)
        warnings += focal_warnings
        timings["sfm"] = round(time.perf_counter() - t0, 3)
        timings["sfm_stages"] = res.timings_s
        t0 = time.perf_counter()
        # the log, when there is one
        fused = None
        streams = None
        geotags = None
        inputs = None
        log_part: dict[str, Any] = {}
        photo_t = np.array([by_name[n].time_unix_s if by_name[n].time_unix_s is not None
                            else np.nan for n in res.names])
        if use_log and project.sensors_dir.is_dir() and any(project.sensors_dir.iterdir()):
            streams, log_part = load_log(project)
        log.info("matching the photos' rotations to the gyro (clock offset, camera mounting)")
        sync = _sync(res, photo_t, streams, project, options)
        if streams is not None:
            log.info("fusing the phone log (IMU + GNSS)" + (
                " with the photos' geotags" if options.geotags_in_fusion else ""))
            geotags = _geotag_fixes(res.names, by_name, photo_t - (sync["time_offset_s"] or 0.0),
                                    options) if options.geotags_in_fusion else None
            # the log's bytes are hashed once for the cache keys of all the fusions below
            inputs = log_digest(project) if cache.folder is not None else None
            fused = fuse_cached(project, streams, options.fuse, cache, geotags, inputs=inputs)
        origin = _origin(fused, [by_name[n] for n in res.names])
        # the fit and the graph exchange messages until they agree: the fused poses at the
        # photo times are the fit's priors; the georeferenced SfM cameras give the device's
        # heading at every photo, constant nodes of the next fusion (the IMU's horizontal
        # force then counts in ENU) when they are known better than the log's own heading
        log.info("georeferencing and levelling")
        sfm_heading = None
        for exchange in range(1, MAX_EXCHANGE_ROUNDS + 1):
            priors, how = _priors(res, by_name, fused, sync, origin, photo_t, options)
            sim3 = _fit_similarity(res, priors, how, warnings)
            new = _sfm_headings(res, sim3, sync, photo_t, fused, options)
            if new is None or _headings_agree(new, sfm_heading) or \
                    exchange == MAX_EXCHANGE_ROUNDS:
                break
            assert streams is not None  # a heading from SfM needs a fusion, so a log
            sfm_heading = new
            log.info("fusing again with the SfM cameras' headings")
            fused = fuse_cached(project, streams, options.fuse, cache, geotags, sfm_heading,
                                stage="refusion" if exchange == 1 else f"refusion{exchange}",
                                inputs=inputs)
        for w in sim3.warnings:  # the final fit's: an unobservable scale and its rule
            if w not in warnings:
                warnings.append(w)
        track = fused
        if (fused is not None and streams is not None and options.sfm_positions_in_trajectory
                and sim3.cov is not None):
            # the similarity's message back to the photos' rigid bodies: each camera's
            # georeferenced SfM centre with the fit's predictive covariance, as position
            # constant nodes of the trajectory's fusion (the fit itself stays on the fusion
            # without them, so that it is not fed its own answer)
            log.info("fusing the trajectory with the georeferenced SfM cameras")
            track = fuse_cached(project, streams, options.fuse, cache, geotags, sfm_heading,
                                stage="trajectory",
                                positions=_sfm_positions(res, sim3, photo_t, sync, origin,
                                                         options), inputs=inputs)
        pos_sig = float(np.median(priors.pos_sigma_m[np.isfinite(priors.pos_enu_m[:, 0])]))
        if sim3.report["position_residual_rms_m"] > 3.0 * max(pos_sig, 0.1) * np.sqrt(3.0):
            warnings.append(
                f"the SfM cameras fit their position priors to "
                f"{sim3.report['position_residual_rms_m']:.1f} m RMS against a prior sigma of "
                f"{pos_sig:.1f} m: the SfM model may be distorted (try --threads 1, more overlap "
                "between photos, or check the geotags)")
        xyz = sim3.apply(res.points_xyz)
        centres = sim3.apply(res.centres)
        W_enu = sim3.R @ res.world_from_camera
        timings["georeference"] = round(time.perf_counter() - t0, 3)
        # the dense cloud (pipeline.stages.dense), georeferenced by the same similarity; the sparse
        # points when it is off or fails
        cloud_xyz, cloud_rgb, dense_part = _dense_cloud(project, res, sim3, options, cache,
                                                        Path(work), warnings, timings)
        if cloud_xyz is None:
            cloud_xyz, cloud_rgb = xyz, res.points_rgb
        # outputs
        out = project.out_dir
        out.mkdir(parents=True, exist_ok=True)
        log.info("writing cloud.ply, %s, sparse.ply, cameras.geojson, sparse/", las_name)
        export.write_ply(out / "cloud.ply", cloud_xyz, cloud_rgb, origin)
        export.write_ply(out / "sparse.ply", xyz, res.points_rgb, origin)
        las_info = export.write_las(out / las_name, cloud_xyz, cloud_rgb, origin,
                                    _capture_date(photo_t), heights=options.las_heights)
        for other in export.LAS_FORMATS:  # an earlier run's cloud in the other format is stale
            if export.las_file_name(other) != las_name:
                (out / export.las_file_name(other)).unlink(missing_ok=True)
        sig = np.broadcast_to(np.where(np.isfinite(priors.pos_sigma_m), priors.pos_sigma_m,
                                       np.nan), centres.shape)
        t_cam = np.nan_to_num(photo_t - (sync["time_offset_s"] or 0.0), nan=0.0)
        atomic_write(out / "cameras.geojson",
                     export.cameras_geojson(res.names, t_cam, centres, W_enu, sig, origin))
        _write_sparse(res, out / "sparse")
        outputs = ["cloud.ply", las_name, "sparse.ply", "cameras.geojson", "sparse/"]
        if track is not None:
            atomic_write(out / "trajectory.csv", trajectory_csv(track))
            atomic_write(out / "trajectory.geojson", trajectory_geojson(track))
            outputs += ["trajectory.csv", "trajectory.geojson"]
    report: dict[str, Any] = {
        "enu_origin": origin,
        "photos": {"found": len(paths), "registered": len(res.names),
                   "unregistered": res.unregistered, "other_models": res.other_models,
                   "matching": res.matching, "mapping": res.mapping,
                   "heic": sum(m.file_format == "heif" for m in metas),
                   "timezone": options.timezone or None,
                   "notes": _photo_notes(paths, metas)},
        "points": int(len(cloud_xyz)),  # in cloud.ply / cloud.las (dense when made)
        "sparse_points": int(len(xyz)),  # in sparse.ply and sparse/
        "dense": dense_part,
        "sfm": sfm_part,
        "georeference": {**sim3.report, "priors": how},
        "agreement": _agreement(res, by_name, centres, W_enu, origin, sync),
        "time_offset_s": sync["time_offset_s"],
        "time_offset_method": sync["method"],
        "camera_from_device": np.asarray(sync["camera_from_device"]).round(6).tolist(),
        "camera_from_device_method": sync["cfd_method"],
        "las": las_info,
        "warnings": warnings,
        "cache": {"reused": cache.hits},
        "timings_s": timings,
    }
    if track is not None:
        report["log"] = {**log_part, **{k: track.report[k] for k in (
            "rigid_bodies", "sensors", "heading", "converged")}}
        for k in ("status", "gnss_fixes_rejected_3d", "gnss_sigma_scale", "imu_biases",
                  "gnss_fix_residuals", "track_agrees_with_fixes", "warnings"):
            if k in track.report:
                report["log"][k] = track.report[k]
        # the fusion's warnings are the run's (each once)
        for w in track.report.get("warnings", []):
            if f"fusion: {w}" not in warnings:
                warnings.append(f"fusion: {w}")
    if options.render_view:
        try:
            from pipeline.outputs import view

            log.info("rendering view.png")
            with view.quiet_stdout():  # the renderer's C++ start-up lines
                view.render_png(out, out / "view.png", view="panels")
            outputs.append("view.png")
        except Exception as e:  # noqa: BLE001 - a view is a convenience, never fatal
            report["warnings"].append(f"view.png not rendered: {e}")
    report["outputs"] = outputs + ["report.json", "timings.json", "report.html"]
    report["timings_s"]["total"] = round(time.perf_counter() - t_all, 3)
    write_report(project, report)
    log.info("writing report.html")
    write_html_report(
        project, report, views=options.render_view,
        inputs=lambda: report_html.fusion_inputs(track, streams, options.fuse)
        if track is not None and streams is not None else {},
        geotags=report_html.geotags_from_photos(by_name, origin, sync["time_offset_s"]))
    return report


def _stats(x) -> dict[str, Any]:
    x = np.asarray(x, dtype=float)
    if not x.size:
        return {"n": 0}
    return {"n": int(x.size), "median": round(float(np.median(x)), 4),
            "rms": round(float(np.sqrt(np.mean(x**2))), 4), "max": round(float(x.max()), 4)}


def _camera_from_device_for(m, sync) -> np.ndarray:
    """The camera_from_device that reads a photo's own accelerometer vector: the estimated or
    calibrated one, else the phone default for the pixels' aspect."""
    if sync["cfd_method"] != "phone default":
        return np.asarray(sync["camera_from_device"], dtype=float)
    return LANDSCAPE_CAMERA_FROM_DEVICE if (m.width or 0) > (m.height or 0) \
        else PHONE_CAMERA_FROM_DEVICE


def _agreement(res, by_name, centres, W_enu, origin, sync) -> dict[str, Any]:
    """How the final cameras agree with what each photo said of itself: the angle between a
    camera's levelled up vector and its own accelerometer vector (Mapillary), and the distance
    from its final centre to its EXIF geotag (horizontal, vertical)."""
    up_cam = W_enu[:, 2, :]  # ENU up in each camera's axes
    acc_deg, d_h, d_v = [], [], []
    for i, name in enumerate(res.names):
        m = by_name[name]
        if m.accel_device_g is not None and np.linalg.norm(m.accel_device_g) > 0.5:
            a = _camera_from_device_for(m, sync) @ np.asarray(m.accel_device_g, dtype=float)
            a /= np.linalg.norm(a)
            acc_deg.append(np.degrees(np.arccos(np.clip(a @ up_cam[i], -1.0, 1.0))))
        if m.lat_deg is not None and m.lon_deg is not None:
            e, n, u = pymap3d.geodetic2enu(m.lat_deg, m.lon_deg, m.alt_m or origin["h_m"],
                                           origin["lat_deg"], origin["lon_deg"], origin["h_m"])
            d_h.append(float(np.hypot(centres[i, 0] - e, centres[i, 1] - n)))
            if m.alt_m is not None:
                d_v.append(abs(float(centres[i, 2] - u)))
    return {"up_vs_photo_accelerometer_deg": _stats(acc_deg),
            "centre_vs_geotag_horizontal_m": _stats(d_h),
            "centre_vs_geotag_vertical_m": _stats(d_v)}


def _capture_date(photo_t) -> datetime.date | None:
    """The UTC day of the first photo (the LAS header's creation day)."""
    ok = np.isfinite(photo_t)
    if not ok.any():
        return None
    return datetime.datetime.fromtimestamp(float(np.min(photo_t[ok])), datetime.UTC).date()


def _dense_cloud(project: Project, res, sim3, options: RunOptions, cache: StageCache,
                 work: Path, warnings: list[str], timings: dict[str, Any]
                 ) -> tuple[Any, Any, dict[str, Any]]:
    """The dense cloud of the SfM model (:mod:`pipeline.stages.dense`) in ENU by the similarity,
    its colours, and report.json's ``dense`` part: the point count, the density in points per
    m^2 of ground (:func:`pipeline.stages.dense.density`: over the occupied 0.5 m cells, and over
    the
    horizontal convex hull), the method and its settings.  (None, None, part) when it is off
    or cannot be made (a warning says why; cloud.ply then holds the sparse points)."""
    from pipeline.cache import tree_digest
    from pipeline.stages import dense
    from pipeline.stages.sfm import _readable_images

    if not options.dense.enabled or res.reconstruction is None:
        return None, None, {"enabled": False}
    t0 = time.perf_counter()
    log.info("dense cloud: depth maps of the %d photos and their fusion", len(res.names))
    try:
        # the photos as pycolmap reads them (HEIC photos as their JPEG copies, cached)
        photos = _readable_images(project.images_dir, res.names,
                                  tree_digest([project.images_dir / n for n in res.names],
                                              project.images_dir),
                                  work / "dense-photos", cache)
        d = dense.run(res.reconstruction, photos, work / "dense", options.dense, cache=cache)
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


def _write_sparse(res, folder: Path) -> None:
    """The COLMAP model (local SfM frame): written to a scratch folder, then each file
    renamed into ``folder`` (a killed run leaves each file old or new, never the folder
    missing or a file half-written); files the new model does not have are removed."""
    with tempfile.TemporaryDirectory(dir=folder.parent, prefix=f".{folder.name}.",
                                     suffix=".tmp") as tmp:
        res.reconstruction.write(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(folder)
        new = sorted(Path(tmp).iterdir())
        for f in new:
            with atomic_open(folder / f.name) as dst:
                dst.write(f.read_bytes())
        for f in folder.iterdir():
            if f.is_file() and f.name not in {n.name for n in new}:
                f.unlink()


#: rounds of the exchange between the similarity fit and the fusion (each round after the
#: first is one more fusion with the SfM cameras' headings)
MAX_EXCHANGE_ROUNDS = 3


def _headings_agree(new: dict[str, Any], old: dict[str, Any] | None,
                    share_of_sigma: float = 0.25) -> bool:
    """Whether a round of the exchange changed the SfM cameras' headings by less than
    ``share_of_sigma`` of their sigma (on average): the fit and the fusion agree."""
    if old is None or len(new["t_s"]) != len(old["t_s"]):
        return False
    d = np.angle(np.exp(1j * (np.asarray(new["heading_rad"]) - np.asarray(old["heading_rad"]))))
    n = len(new["t_s"])
    return bool(abs(float(np.mean(d))) < share_of_sigma * float(np.median(new["sigma_rad"]))
                / np.sqrt(n))


def _sfm_headings(res, sim3, sync, photo_t, fused, options: RunOptions
                  ) -> dict[str, Any] | None:
    """The device heading at each photo from the georeferenced SfM camera and
    camera_from_device, when it is better known than the fusion's own heading (None
    otherwise).  The similarity's yaw uncertainty is common to all photos, so each heading's
    sigma is sqrt(n) times it (with the per-photo SfM noise): together they carry the fit's
    information once."""
    from fusion_core.rotation import heading_of

    if (fused is None or not options.sfm_headings or sync["time_offset_s"] is None
            or sync["cfd_method"] == "phone default"):
        return None
    ok = np.isfinite(photo_t)
    n = int(ok.sum())
    if n < 3:
        return None
    yaw_sig = float(np.radians(max(sim3.report["rotation_sigma_deg"][2],
                                   options.sfm_heading_min_sigma_deg)))
    own = fused.report.get("heading", {})
    if own.get("sigma_deg") and np.radians(own["sigma_deg"]) <= yaw_sig:
        return None  # the fusion's heading (from motion) is already better
    C = np.asarray(sync["camera_from_device"], dtype=float)
    Rwd = sim3.R @ res.world_from_camera[ok] @ C
    per_photo = np.radians(options.sfm_heading_photo_sigma_deg)
    sig = np.sqrt(n * yaw_sig**2 + per_photo**2)
    return {"t_s": (photo_t[ok] - sync["time_offset_s"]).round(6).tolist(),
            "heading_rad": heading_of(Rwd).round(9).tolist(),
            "sigma_rad": [round(float(sig), 9)] * n, "outlier_prob": 0.05,
            "source": f"georeferenced SfM cameras ({n} photos)"}


def _fit_similarity(res, priors, how: dict[str, str], warnings: list[str]):
    """The SfM-to-ENU similarity; photo compasses that disagree with everything else as a
    whole (a phone writing the heading of another device axis) are dropped with a warning."""
    from pipeline.stages.georef import estimate_similarity

    sim3 = estimate_similarity(res.centres, res.world_from_camera, priors,
                                points=res.points_xyz)
    rms = sim3.report.get("compass_residual_rms_deg")
    if rms is not None and rms > COMPASS_DISAGREE_DEG:
        msg = (f"the photos' compass headings disagree with the cameras' fitted viewing "
               f"directions by {rms:.0f} deg RMS: not used (the camera app may write the "
               "heading of another device axis)")
        if msg not in warnings:
            warnings.append(msg)
        priors.compass_rad = None
        priors.compass_sigma_rad = None
        _drop_heading_source(how, "photo compass")
        sim3 = estimate_similarity(res.centres, res.world_from_camera, priors,
                                points=res.points_xyz)
    rms = sim3.report.get("heading_residual_rms_deg")
    if rms is not None and rms > COMPASS_DISAGREE_DEG:
        msg = (f"the drone gimbal yaws (XMP) disagree with the cameras' fitted headings by "
               f"{rms:.0f} deg RMS: not used")
        if msg not in warnings:
            warnings.append(msg)
        priors.heading_rad = None
        priors.heading_sigma_rad = None
        _drop_heading_source(how, "drone gimbal yaw")
        sim3 = estimate_similarity(res.centres, res.world_from_camera, priors,
                                points=res.points_xyz)
    return sim3


def _drop_heading_source(how: dict[str, str], prefix: str) -> None:
    """Remove one source from the report's "heading" line (the key goes when none is left)."""
    rest = [x for x in how.get("heading", "").split("; ") if x and not x.startswith(prefix)]
    if rest:
        how["heading"] = "; ".join(rest)
    else:
        how.pop("heading", None)


def _sfm_positions(res, sim3, photo_t, sync, origin, options: RunOptions) -> dict[str, Any]:
    """The georeferenced SfM camera centres at the photo times (log clock), one sigma per axis
    from the similarity's predictive covariance and the SfM centres' own noise."""
    ok = np.isfinite(photo_t)
    c = res.centres[ok]
    cov = sim3.predicted_cov(c)
    var = np.einsum("nii->ni", cov) + options.sfm_position_sigma_m**2
    return {"t_s": (photo_t[ok] - (sync["time_offset_s"] or 0.0)).round(6).tolist(),
            "enu_m": sim3.apply(c).round(6).tolist(),
            "sigma_m": np.sqrt(np.clip(var, 0.0, None)).round(6).tolist(),
            "origin": origin, "outlier_prob": 0.05}


def _geotag_fixes(names: list[str], by_name, t_log, options: RunOptions
                  ) -> dict[str, list[float]]:
    """The registered photos' geotags as fixes at their capture times on the log's clock."""
    out: dict[str, list[float]] = {k: [] for k in ("t_s", "lat_deg", "lon_deg", "h_m",
                                                   "accuracy_m")}
    for name, t in zip(names, t_log, strict=True):
        m = by_name[name]
        if m.lat_deg is None or m.lon_deg is None or not np.isfinite(t):
            continue
        out["t_s"].append(float(t))
        out["lat_deg"].append(float(m.lat_deg))
        out["lon_deg"].append(float(m.lon_deg))
        out["h_m"].append(float(m.alt_m) if m.alt_m is not None else float("nan"))
        out["accuracy_m"].append(float(m.gps_accuracy_m or options.default_geotag_accuracy_m))
    return out


def _origin(fused, metas: list) -> dict[str, float]:
    if fused is not None:
        return dict(fused.origin)
    for m in metas:
        if m.lat_deg is not None and m.lon_deg is not None:
            return {"lat_deg": float(m.lat_deg), "lon_deg": float(m.lon_deg),
                    "h_m": float(m.alt_m or 0.0)}
    raise BadInputError("no geotagged photo and no sensor log: nothing to georeference with",
                        fix="turn on location for the camera app, or record a log in sensors/")


def _sync(res, photo_t, streams, project: Project, options: RunOptions) -> dict[str, Any]:
    """time_offset_s and camera_from_device: estimated from SfM + gyro, else calibration.toml,
    else the phone default."""
    from pipeline.stages.calibrate import read_calibration
    from pipeline.stages.timesync import estimate

    cal = read_calibration(project.calibration_path) if project.calibration_path.exists() \
        else None
    out: dict[str, Any] = {"time_offset_s": None, "method": "no log: not needed",
                           "camera_from_device": PHONE_CAMERA_FROM_DEVICE,
                           "cfd_method": "phone default"}
    if cal is not None and cal.camera_from_device is not None:
        out["camera_from_device"] = cal.camera_from_device
        out["cfd_method"] = "calibration.toml"
    if streams is None:
        return out
    out["time_offset_s"] = cal.time_offset_s if cal and cal.time_offset_s is not None else 0.0
    out["method"] = "calibration.toml" if cal and cal.time_offset_s is not None else \
        "assumed 0 (no estimate)"
    gyr = streams.get("gyro")
    ok = np.isfinite(photo_t)
    if gyr is not None and ok.sum() >= 4:
        est = estimate(photo_t[ok], res.world_from_camera[ok],
                       AngularRate(gyr[0], gyr[1]), search_s=options.time_offset_search_s)
        if est is not None and est.residual_deg < 2.0:
            out.update(time_offset_s=est.time_offset_s, method=est.method,
                       camera_from_device=est.camera_from_device,
                       cfd_method=f"hand-eye with the gyro ({est.pairs} photo pairs, "
                                  f"residual {est.residual_deg:.3f} deg)")
    return out


def _priors(res, by_name, fused, sync, origin, photo_t, options: RunOptions):
    from pipeline.stages.georef import CameraPriors

    n = len(res.names)
    pos = np.full((n, 3), np.nan)
    sig = np.full((n, 3), np.nan)
    up = np.full((n, 3), np.nan)
    up_sig = np.full(n, np.nan)
    how = {"positions": "", "up": ""}
    C = np.asarray(sync["camera_from_device"], dtype=float)
    if fused is not None and sync["time_offset_s"] is not None:
        t_log = photo_t - sync["time_offset_s"]
        inside = np.isfinite(t_log) & (t_log >= fused.t_unix_s[0]) & (
            t_log <= fused.t_unix_s[-1])
        if inside.sum() >= 2:
            tl = t_log[inside]
            for ax in range(3):
                pos[inside, ax] = np.interp(tl, fused.t_unix_s, fused.enu_m[:, ax])
                sig[inside, ax] = np.interp(tl, fused.t_unix_s, fused.sigma_enu_m[:, ax])
            sig = np.maximum(sig, 0.05)  # lever arm phone centre -> camera, unmodelled
            Rwd = interpolate_rotations(fused.t_unix_s, fused.world_from_device, tl)
            up_dev = Rwd[:, 2, :]  # R^T e_z
            up[inside] = up_dev @ C.T
            up_sig[inside] = np.radians(0.1)
            how = {"positions": "fused trajectory at the photo times",
                   "up": "fused device orientation x camera_from_device"}
    missing = ~np.all(np.isfinite(pos), axis=1)
    if missing.any():
        for i in np.nonzero(missing)[0]:
            m = by_name[res.names[i]]
            if m.lat_deg is None or m.lon_deg is None:
                continue
            e, nn, u = pymap3d.geodetic2enu(m.lat_deg, m.lon_deg, m.alt_m or origin["h_m"],
                                            origin["lat_deg"], origin["lon_deg"], origin["h_m"])
            acc = m.gps_accuracy_m or options.default_geotag_accuracy_m
            pos[i] = (e, nn, u)
            sh = acc / HORIZONTAL_ACCURACY_PER_SIGMA
            sig[i] = (sh, sh, 1.5 * acc if m.alt_m is not None else 1e3)
        how["positions"] = (how["positions"] + "; " if how["positions"] else "") + \
            "EXIF geotags"
    missing = ~np.all(np.isfinite(up), axis=1)
    if missing.any():
        used = set()
        pitched = 0
        for i in np.nonzero(missing)[0]:
            m = by_name[res.names[i]]
            gimbal = _gimbal_up(m)
            if gimbal is not None:
                up[i] = gimbal
                up_sig[i] = GIMBAL_UP_SIGMA_RAD
                used.add("drone gimbal attitude (XMP)")
                continue
            if m.accel_device_g is not None:
                a = np.asarray(m.accel_device_g, dtype=float)
                if np.linalg.norm(a) > 0.5:
                    # the vector points up in the device frame (a level landscape iPhone shot,
                    # Orientation 1, reads (+1, 0, 0)); which way the pixels lie follows from
                    # their aspect unless the log gave camera_from_device
                    up[i] = _camera_from_device_for(m, sync) @ (a / np.linalg.norm(a))
                    up_sig[i] = PHOTO_ACCEL_SIGMA_RAD
                    used.add("photo accelerometer vector (Mapillary)")
                    continue
            pitch = _photo_pitch_deg(m, sync)
            if pitch is not None and abs(pitch) > FLAG_MAX_PITCH_DEG:
                pitched += 1  # not taken level: the flag says nothing of its up
                continue
            flag = m.orientation if m.orientation in FLAG_UP_CAMERA else 1
            up[i] = FLAG_UP_CAMERA[flag]
            up_sig[i] = ORIENTATION_FLAG_SIGMA_RAD
            used.add("EXIF orientation flag (45 degrees)")
        if pitched:
            used.add(f"none for {pitched} photos pitched beyond {FLAG_MAX_PITCH_DEG:.0f} "
                     "degrees (no orientation-flag prior)")
        how["up"] = "; ".join(x for x in [how["up"], ", ".join(sorted(used))] if x)
    if np.all(~np.isfinite(pos[:, 0])):
        raise FusemapError("no camera has a position prior (no geotags, no log at the photo "
                           "times): cannot georeference")
    compass = np.full(n, np.nan)
    compass_sig = np.full(n, np.nan)
    for k, name in enumerate(res.names):
        m = by_name[name]
        if m.compass_deg is not None:
            compass[k] = np.radians(m.compass_deg)
            acc = m.compass_accuracy_deg or options.compass_default_sigma_deg
            if "magnetic" in m.compass_source.lower():
                acc = max(acc, options.compass_default_sigma_deg)  # no declination applied
            compass_sig[k] = np.radians(max(acc, 1.0))
    heading, heading_sig, heading_axis = _gimbal_headings([by_name[k] for k in res.names])
    heads = []
    if np.isfinite(compass).any():
        heads.append(f"photo compass ({int(np.isfinite(compass).sum())} photos)")
    if np.isfinite(heading).any():
        heads.append(f"drone gimbal yaw (XMP, {int(np.isfinite(heading).sum())} photos)")
    if heads:
        how["heading"] = "; ".join(heads)
    return CameraPriors(pos, np.where(np.isfinite(sig), sig, 1e3), up,
                        np.where(np.isfinite(up_sig), up_sig, np.pi), compass,
                        compass_sig, heading_rad=heading, heading_sigma_rad=heading_sig,
                        heading_axis_cam=heading_axis), how


def _dji_attitude(m) -> bool:
    """Whether a photo's gimbal angles are DJI's (pitch 0 level, -90 nadir; the convention of
    :mod:`pipeline.simulate.drone`).  Other writers' XMP angles (Camera:Pitch ...) use their
    own conventions and are not read as priors."""
    return "dji" in (m.attitude_source or "").lower()


def _gimbal_up(m) -> np.ndarray | None:
    """World up in the camera frame from a DJI photo's gimbal pitch and roll, or None."""
    from pipeline.simulate.drone import dji_up_camera

    if not _dji_attitude(m) or m.gimbal_pitch_deg is None or m.gimbal_roll_deg is None:
        return None
    return dji_up_camera(float(m.gimbal_pitch_deg), float(m.gimbal_roll_deg))


def _photo_pitch_deg(m, sync) -> float | None:
    """Elevation of a photo's optical axis above the horizon, degrees, from its own attitude:
    the gimbal pitch (DJI XMP) or the accelerometer vector (Mapillary); None when unknown.
    Drone XMP angles in another convention count as pitched (drone photos are seldom level)."""
    if m.gimbal_pitch_deg is not None:
        return float(m.gimbal_pitch_deg) if _dji_attitude(m) else -90.0
    if m.accel_device_g is not None and np.linalg.norm(m.accel_device_g) > 0.5:
        a = _camera_from_device_for(m, sync) @ np.asarray(m.accel_device_g, dtype=float)
        return float(np.degrees(np.arcsin(np.clip(a[2] / np.linalg.norm(a), -1.0, 1.0))))
    return None


def _gimbal_headings(metas: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading priors from DJI gimbal yaws: azimuth (rad) of the camera-frame axis
    (0, sin pitch, cos pitch), that axis, and the sigma (the flight's common error spread
    over the photos)."""
    from pipeline.simulate.drone import dji_heading_axis_camera

    n = len(metas)
    az = np.full(n, np.nan)
    axis = np.full((n, 3), np.nan)
    for k, m in enumerate(metas):
        if _dji_attitude(m) and m.gimbal_yaw_deg is not None and m.gimbal_pitch_deg is not None:
            az[k] = np.radians(float(m.gimbal_yaw_deg))
            axis[k] = dji_heading_axis_camera(float(m.gimbal_pitch_deg))
    have = int(np.isfinite(az).sum())
    sig = np.sqrt(GIMBAL_YAW_PHOTO_SIGMA_DEG**2 + have * GIMBAL_YAW_FLIGHT_SIGMA_DEG**2)
    return az, np.where(np.isfinite(az), np.radians(sig), np.nan), axis

