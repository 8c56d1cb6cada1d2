"""``fusemap run PROJECT``: photos (+ a phone log) to a georeferenced, levelled point cloud.

The stages, in order (each a module of :mod:`pipeline.stages` with typed hand-offs):

1. the photos and their EXIF (:mod:`~pipeline.stages.photo_set`: a :class:`PhotoSet`);
2. SfM (:mod:`~pipeline.stages.sfm`), its focal length checked against the EXIF;
3. the clock offset and camera_from_device (:mod:`~pipeline.stages.timesync`: a
   :class:`TimeSync`);
4. the fusion of the log, with the photos' geotags (:mod:`~pipeline.stages.fuse`);
5. the exchange: each camera's priors (:mod:`~pipeline.stages.priors`), the SfM-to-ENU fit
   (:mod:`~pipeline.stages.alignment`: a :class:`Georeference`) and a fusion with the SfM
   cameras' headings (:mod:`~pipeline.stages.exchange`), until they agree;
6. the trajectory's fusion with the georeferenced cameras as position constant nodes;
7. the dense cloud and the outputs (:mod:`~pipeline.stages.products`), report.json,
   report.html and view.png.
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fusion_core import AngularRate
from pipeline.cache import StageCache
from pipeline.options import NON_NEGATIVE, POSITIVE, load_options, option
from pipeline.outputs import view
from pipeline.outputs.las import LAS_FORMATS, LAS_HEIGHTS, check_las_options
from pipeline.outputs.registry import REPORTS
from pipeline.outputs.report_html import write_html_report
from pipeline.outputs.report_inputs import fusion_inputs, geotags_from_photos
from pipeline.photos.vertical import photo_lines_up
from pipeline.project import Project, remove_stale_temporaries
from pipeline.stages import alignment, control, exchange, priors, products, sfm
from pipeline.stages.dense import DenseOptions
from pipeline.stages.fuse import FuseOptions, FuseResult, load_log
from pipeline.stages.photo_set import read_photos, timezone_problem
from pipeline.stages.sfm import SfmOptions
from pipeline.stages.timesync import flag_up, synchronise

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

_TZ_EXAMPLE = 'e.g. timezone = "Europe/Berlin" or "+02:00"'


@dataclass
class RunOptions:
    """``[run]`` in fusemap.toml (each field's help and range in its metadata)."""

    default_geotag_accuracy_m: float = option(
        10.0, "a photo geotag's accuracy when it reports none, m (the paper's phone)",
        range=POSITIVE)
    time_offset_search_s: float = option(
        10.0, "camera clock offset search range, +- s", range=NON_NEGATIVE)
    compass_default_sigma_deg: float = option(
        15.0, "one sigma of a photo compass without an accuracy (phones), degrees",
        range=POSITIVE)
    render_view: bool = option(True, "write view.png (headless open3d)")
    timezone: str = option(
        "", "the camera clock's zone for photos whose DateTimeOriginal has no offset: an IANA "
            'name ("Europe/Berlin") or a UTC offset ("+02:00"); "" infers it from the GPS '
            "time stamp", check=(timezone_problem, _TZ_EXAMPLE))
    las_heights: str = option(
        "ellipsoidal", 'the point cloud\'s Z: "ellipsoidal" (WGS84 h) or "egm2008" '
                       "(orthometric, needs PROJ's geoid grid us_nga_egm08_25.tif); the CRS in "
                       "the file says which", choices=LAS_HEIGHTS)
    las_format: str = option("las", '"las" (cloud.las) or "laz" (cloud.laz, lazrs)',
                             choices=LAS_FORMATS)
    geotags_in_fusion: bool = option(
        True, "the photos' geotags join the log's GNSS fixes as constant nodes at the photo "
              "times (turn off for phones whose camera app and logger read the same receiver: "
              "their errors are correlated; geotags that repeat the log's own fixes within a "
              "fifth of their accuracy are left out by themselves)")
    sfm_headings: bool = option(
        True, "fuse again with the georeferenced SfM cameras' headings as constant nodes, when "
              "they are known better than the log's own heading")
    sfm_heading_min_sigma_deg: float = option(
        0.5, "floor on the similarity's yaw sigma, degrees", range=POSITIVE)
    sfm_heading_photo_sigma_deg: float = option(
        1.0, "per photo SfM heading noise (rotation noise, hand wobble), degrees",
        range=POSITIVE)
    sfm_positions_in_trajectory: bool = option(
        True, "the trajectory's fusion gets the georeferenced SfM camera centres as position "
              "constant nodes")
    sfm_position_sigma_m: float = option(
        0.05, "SfM camera centre noise and the lever arm, one sigma, m", range=POSITIVE)
    control_points: str = option(
        "", "ground control points: an OpenDroneMap gcp_list.txt or an OpenSfM "
            "ground_control_points.json, relative to the project folder; \"\" uses "
            "PROJECT/gcp_list.txt or PROJECT/ground_control_points.json when there is one")
    control_sigma_h_m: float = option(
        0.02, "a control point's surveyed position, horizontal one sigma, m", range=POSITIVE)
    control_sigma_v_m: float = option(
        0.05, "a control point's surveyed height, one sigma, m", range=POSITIVE)
    control_mark_px: float = option(
        1.0, "a control point's mark in a photo, one sigma, px", range=POSITIVE)
    sfm: SfmOptions = field(default_factory=SfmOptions, metadata={"help": "[sfm]"})
    fuse: FuseOptions = field(default_factory=FuseOptions, metadata={"help": "[fuse]"})
    dense: DenseOptions = field(default_factory=DenseOptions, metadata={"help": "[dense]"})


def run(project: Project, options: RunOptions | None = None, *, sfm_result: Any = None,
        use_log: bool = True, force: bool = False, use_cache: bool = True) -> dict[str, Any]:
    """The whole job; returns report.json's content (plus the timings, written to
    timings.json).  ``options`` default to fusemap.toml's (:func:`load_options`).
    ``sfm_result`` reuses an SfM model of the same photos (benchmarks compare alignments on one
    model); ``use_log=False`` ignores ``sensors/`` (the photos-only route).  Stage results are
    cached in ``OUT/.cache`` (``use_cache``); ``force`` recomputes them."""
    options = options or load_options(RunOptions(), project.options_path, "run")
    # before any work: an unknown value, a missing geoid grid or LAZ backend fails now
    check_las_options(options.las_heights, options.las_format)
    t_all = time.perf_counter()
    cache = StageCache(project.cache_dir if use_cache else None, force=force)
    cache.clean_temporaries()
    remove_stale_temporaries(project.out_dir)
    log.info("reading the photos' metadata")
    has_log = use_log and project.sensors_dir.is_dir() and any(project.sensors_dir.iterdir())
    photos = read_photos(project, options.timezone, with_log=has_log)
    warnings = list(photos.warnings)
    gcps = control.read_project(project.root, options.control_points)  # a bad file fails now
    timings: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="fusemap-sfm-") as work:
        t0 = time.perf_counter()
        res = sfm_result if sfm_result is not None else sfm.run(
            project.images_dir, photos.names, Path(work), options.sfm, cache=cache,
            geotags=[(m.lat_deg, m.lon_deg) if m.lat_deg is not None and m.lon_deg is not None
                     else None for m in photos.metas])
        # the focal length against the photos' EXIF, held where the images cannot separate
        # it from the distance (pipeline.photos.intrinsics)
        res, sfm_part, focal_warnings = sfm.with_focal_rule(res, photos.by_name, options.sfm)
        warnings += focal_warnings
        timings.update(sfm=round(time.perf_counter() - t0, 3), sfm_stages=res.timings_s)
        t0 = time.perf_counter()
        photo_t = photos.times(res.names)
        streams, log_part = load_log(project) if has_log else (None, {})
        log.info("matching the photos' rotations to the gyro (clock offset, camera mounting)")
        gyro = streams.gyro if streams is not None else None
        sync = synchronise(photo_t, res.world_from_camera,
                           AngularRate(gyro[0], gyro[1]) if gyro is not None else None,
                           has_log=streams is not None,
                           calibration_path=project.calibration_path,
                           search_s=options.time_offset_search_s)
        geotags = None
        if streams is not None:
            log.info("fusing the phone log (IMU + GNSS)" + (
                " with the photos' geotags" if options.geotags_in_fusion else ""))
            geotags = priors.geotag_fixes(
                res.names, photos.by_name, sync.log_times(photo_t),
                options.default_geotag_accuracy_m) if options.geotags_in_fusion else None
            same = priors.geotags_repeat_fixes(geotags, streams.gnss) if geotags else None
            if same is not None:  # one receiver's error, fused once
                why = (f"the photos' geotags repeat the log's GNSS fixes (median "
                       f"{same['median_distance_m']:.2f} m apart at {same['photos']} photos, "
                       f"stated accuracy {same['median_accuracy_m']:.1f} m): the camera app "
                       "read the logger's receiver, so they add no new information and are "
                       "left out of the fusion")
                log.info(why)
                log_part["photo_geotags"] = {"fused": False, **same, "why": why}
                geotags = None
        fuse = exchange.Fusions(project, streams, options.fuse, cache, geotags)
        fused = fuse(None, None, "fusion")
        origin = priors.enu_origin(fused, [photos.by_name[n] for n in res.names], gcps)
        cset = control.triangulate(gcps, res, origin, sigma_h_m=options.control_sigma_h_m,
                                   sigma_v_m=options.control_sigma_v_m,
                                   mark_px=options.control_mark_px) if gcps else None
        if cset is not None:
            log.info(f"control points: {cset.used} of {cset.listed} in the model")
            warnings += cset.warnings()
        # without a log, photos with no up of their own (no gimbal, no accelerometer) are
        # levelled by their vertical lines
        lined = [n for n in res.names if priors.needs_lines(photos.by_name[n], sync)] \
            if streams is None else []
        # the lines and the dense stage read the photos as SfM read them (a HEIC photo's cached
        # JPEG copy decodes reduced, where the HEIC itself decodes at full size)
        as_read = products.photos_as_read(project, res.names, Path(work) / "photos-as-read",
                                          cache) if res.reconstruction is not None else None
        lines_up = photo_lines(res, as_read, photos.by_name, lined, "without their own up")
        lines_read = set(lined)
        log.info("georeferencing and levelling")
        geo, headings, fused = exchange.converge(
            res, photos.by_name, fused, fuse, sync, origin, photo_t, warnings,
            default_geotag_accuracy_m=options.default_geotag_accuracy_m,
            compass_default_sigma_deg=options.compass_default_sigma_deg,
            use_sfm_headings=options.sfm_headings,
            min_sigma_deg=options.sfm_heading_min_sigma_deg,
            photo_sigma_deg=options.sfm_heading_photo_sigma_deg,
            control=cset.targets if cset is not None else None, lines_up=lines_up)
        track = fused
        if fused is not None and options.sfm_positions_in_trajectory and \
                geo.similarity.cov is not None:
            # the similarity's message back to the photos' rigid bodies: each camera's
            # georeferenced SfM centre with the fit's predictive covariance, as position
            # constant nodes of the trajectory's fusion (the fit itself stays on the fusion
            # without them, so that it is not fed its own answer)
            log.info("fusing the trajectory with the georeferenced SfM cameras")
            track = fuse(headings, exchange.sfm_positions(
                res.centres, geo.similarity, photo_t, sync, origin,
                options.sfm_position_sigma_m), "trajectory")
            if track is not None:  # the centres add shape, not absolute accuracy
                track = exchange.with_log_sigma(track, fused)
        distorted = alignment.distortion_warning(geo)
        if distorted:
            warnings.append(distorted)
        # the levelling against the verticals of up to LINES_CHECK_PHOTOS photos, evenly
        # spread over those whose lines were not read for their prior
        W_enu = geo.similarity.R @ res.world_from_camera
        rest = [n for n in res.names if n not in lines_read]
        checked = photo_lines(res, as_read, photos.by_name,
                              rest[::max(1, -(-len(rest) // LINES_CHECK_PHOTOS))], "checked")
        lines_check, lines_warning = alignment.lines_agreement(res.names, checked, W_enu,
                                                               set(lines_up))
        if lines_warning:
            warnings.append(lines_warning)
        timings["georeference"] = round(time.perf_counter() - t0, 3)
        # the dense cloud (pipeline.stages.dense), georeferenced by the same similarity; the
        # sparse points when it is off or fails
        cloud_xyz, cloud_rgb, dense_part = products.dense_cloud(
            res, geo.similarity, options.dense, as_read or project.images_dir, cache,
            Path(work), warnings, timings)
        if cloud_xyz is None:
            cloud_xyz, cloud_rgb = geo.similarity.apply(res.points_xyz), res.points_rgb
        las_info, outputs = products.write_products(
            project, res, geo.similarity, (cloud_xyz, cloud_rgb), origin, photo_t=photo_t,
            t_log=sync.log_times(photo_t), pos_sigma_m=geo.priors.pos_sigma_m,
            las_format=options.las_format, las_heights=options.las_heights, track=track,
            from_track=geo.priors.pos_info_share is not None)
    geo_report = geo.report()
    # the control points' counts (file, listed, skipped) and their residuals (the fit's)
    control_part = cset.report(geo_report.pop("control", None)) if cset is not None else None
    report: dict[str, Any] = {
        "enu_origin": origin,
        "photos": {"found": len(photos.paths), "registered": len(res.names),
                   "unregistered": res.unregistered, "other_models": res.other_models,
                   "matching": res.matching, "mapping": res.mapping,
                   "heic": sum(m.file_format == "heif" for m in photos.metas),
                   "timezone": options.timezone or None, "notes": photos.notes()},
        "points": int(len(cloud_xyz)),  # in cloud.ply / cloud.las (dense when made)
        "sparse_points": int(len(res.points_xyz)),  # in sparse.ply and sparse/
        "dense": dense_part,
        "sfm": sfm_part,
        "georeference": geo_report,
        "control_points": control_part,
        "agreement": {**alignment.agreement(res.names, photos.by_name,
                                            geo.similarity.apply(res.centres), W_enu, origin,
                                            sync),
                      "up_vs_vertical_lines_deg": lines_check},
        "time_offset_s": sync.time_offset_s,
        "time_offset_method": sync.method,
        "camera_from_device": np.asarray(sync.camera_from_device).round(6).tolist(),
        "camera_from_device_method": sync.cfd_method,
        "las": las_info,
        "warnings": warnings,
        "cache": {"reused": cache.hits},
        "timings_s": timings,
    }
    if track is not None:
        report["log"] = _log_part(log_part, track, warnings)
    if options.render_view:
        try:
            log.info("rendering view.png")
            with view.quiet_stdout():  # the renderer's C++ start-up lines
                view.render_png(project.out_dir, project.out_dir / "view.png", view="panels")
            outputs.append("view.png")
        except Exception as e:  # noqa: BLE001 - a view is a convenience, never fatal
            report["warnings"].append(f"view.png not rendered: {e}")
    report["outputs"] = outputs + list(REPORTS)
    report["timings_s"]["total"] = round(time.perf_counter() - t_all, 3)
    project.save_report(report)
    log.info("writing report.html")
    write_html_report(
        project, report, views=options.render_view,
        inputs=lambda: fusion_inputs(track, streams, options.fuse)
        if track is not None and streams is not None else {},
        geotags=geotags_from_photos(photos.by_name, origin, sync.time_offset_s))
    return report


#: the levelling's check against the photos' vertical lines reads at most this many photos
#: (evenly spread over the registered ones)
LINES_CHECK_PHOTOS = 30


def photo_lines(res: Any, folder: Path | None, by_name: dict[str, Any], names: list[str],
                what: str) -> dict[str, Any]:
    """The up of the vertical lines (pipeline.photos.vertical) of the registered photos
    ``names``, read from ``folder`` (:func:`pipeline.stages.products.photos_as_read`), by name,
    for those where they were found (``what``: for the log line)."""
    if not names or res.reconstruction is None or folder is None:
        return {}
    camera_of = {im.name: res.reconstruction.cameras[im.camera_id]
                 for im in res.reconstruction.images.values()}
    out = {}
    for n in names:
        up = photo_lines_up(str(folder / n), camera_of[n], flag_up(by_name[n]))
        if up is not None:
            out[n] = up
    log.info("levelling: vertical lines in %d of the %d photos %s", len(out), len(names), what)
    return out


def _log_part(log_part: dict[str, Any], track: FuseResult, warnings: list[str]
              ) -> dict[str, Any]:
    """report.json's ``log``: the log's reading and the trajectory fusion's report; the
    fusion's warnings become the run's (each once)."""
    out = {**log_part, **{k: track.report[k] for k in (
        "rigid_bodies", "sensors", "heading", "converged")}}
    for k in ("status", "gnss_fixes_rejected_3d", "gnss_sigma_scale", "imu_biases",
              "gnss_fix_residuals", "track_agrees_with_fixes", "sigma_median_m", "sigma_from",
              "warnings"):
        if k in track.report:
            out[k] = track.report[k]
    for w in track.report.get("warnings", []):
        if f"fusion: {w}" not in warnings:
            warnings.append(f"fusion: {w}")
    return out
