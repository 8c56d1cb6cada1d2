"""Fuse a phone's sensor log into a georeferenced trajectory (``fusemap fuse PROJECT``).

Reads every log in ``sensors/``, applies ``calibration.toml``, converts GNSS fixes to a local ENU
frame about the first valid fix (pymap3d), builds the rigid-body graph from whatever sensors the
log has, runs the NBP engine, resolves the heading from motion when nothing else gives it, and
writes ``trajectory.csv``, ``trajectory.geojson`` and ``report.json``.

Modes: ``paper`` (a rigid body per sample, as in Hollick et al. 2016) and ``default`` (rigid
bodies at the GNSS times and at ``rate_hz``, the IMU samples between them summarised by
:mod:`fusion_core.summarise`).

The stage's parts: :mod:`pipeline.stages.fuse_types` (options, result, the engine and
outcome enums), :mod:`pipeline.stages.fusion_inputs` (the logs read into
:class:`FusionInputs`, GNSS to ENU), :mod:`pipeline.stages.fuse_blocks` and
:mod:`pipeline.stages.fuse_inertial` (the two engine drivers), :mod:`pipeline.stages.fix_check`
(the track against the fixes).  This module fuses, caches and runs the stage; the names of the
parts that callers use are re-exported here.
"""

from __future__ import annotations

import io
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from fusion_core import AngularRate, Headings, PositionFixes, SpecificForce
from fusion_core.graph import MAX_ACCEL_M_S2, VelocityFixes
from pipeline.cache import StageCache, file_digest, tree_digest
from pipeline.cache import key as cache_key
from pipeline.errors import BadInputError
from pipeline.options import load_options
from pipeline.outputs.registry import outputs_of
from pipeline.outputs.report_html import write_html_report
from pipeline.outputs.report_inputs import fusion_inputs
from pipeline.project import Project, remove_stale_temporaries
from pipeline.stages.compass_check import (
    as_one_reading,
    compass_offset,
    corrected,
    unobservable_report,
)
from pipeline.stages.fix_check import FixAgreement, fix_agreement
from pipeline.stages.fuse_blocks import fuse_blocks
from pipeline.stages.fuse_inertial import fuse_inertial
from pipeline.stages.fuse_types import (
    FUSE_MODES,
    FuseOptions,
    FuseResult,
    FusionEngine,
    FusionMode,
    FusionStatus,
    inertial_applies,
)
from pipeline.stages.fusion_inputs import (
    HORIZONTAL_ACCURACY_PER_SIGMA,
    FusionInputs,
    compass_headings,
    gnss_enu,
    gnss_velocities,
    load_log,
    with_geotags,
    with_positions,
)

__all__ = [
    "FUSE_MODES",
    "HORIZONTAL_ACCURACY_PER_SIGMA",
    "FixAgreement",
    "FuseOptions",
    "FuseResult",
    "FusionEngine",
    "FusionInputs",
    "FusionMode",
    "FusionStatus",
    "fix_agreement",
    "fuse_cached",
    "fuse_local",
    "fuse_streams",
    "gnss_enu",
    "load_log",
    "log_digest",
    "run",
    "with_geotags",
]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


def fuse_streams(streams: FusionInputs, options: FuseOptions) -> FuseResult:
    """The fusion itself, on streams already read (UTC unix seconds); ``streams.geotags`` (see
    :func:`with_geotags`) join the GNSS fixes; ``streams.headings`` (``t_s`` UTC,
    ``heading_rad``, ``sigma_rad``, ``source``: e.g. the georeferenced SfM cameras) are constant
    nodes on the device heading, used instead of the heading from motion; ``streams.positions``
    (``t_s`` UTC, ``enu_m``, ``sigma_m`` about ``origin``, ``outlier_prob``: e.g. the
    georeferenced SfM camera centres) are more position constant nodes."""
    t_start = time.perf_counter()
    acc, gyr = streams.accel, streams.gyro
    headings, positions = streams.headings, streams.positions
    n_log_fixes = 0 if streams.gnss is None else streams.gnss.t_s.size
    gnss = with_geotags(streams.gnss, streams.geotags)
    if gnss is None or gnss.t_s.size == 0:
        raise BadInputError("the log has no GNSS fixes", fix="record Location / GPS in the "
                            "app: fusemap needs at least a few fixes to georeference")
    if options.mode not in FUSE_MODES:
        raise BadInputError(f"unknown fuse mode {options.mode!r}",
                            fix='use mode = "default", "blocks" or "paper"')
    starts = [gnss.t_s[0]] + [s[0][0] for s in (acc, gyr) if s is not None]
    t0 = float(min(starts))
    origin, enu, sig = gnss_enu(gnss, options)
    fixes = PositionFixes(gnss.t_s - t0, enu, sig, outlier_prob=options.gnss_outlier_prob)
    n_pos = 0
    if positions is not None and len(positions["t_s"]):
        n_before = fixes.t_s.size
        fixes = with_positions(fixes, positions, origin, t0)
        n_pos = fixes.t_s.size - n_before
    n_beyond = 0
    if acc is not None:
        # the paper's limit (1000 g): a sample beyond it is a broken row, never a failed fusion
        fine = np.linalg.norm(acc[1], axis=1) <= MAX_ACCEL_M_S2
        n_beyond = int((~fine).sum())
        if n_beyond:
            log.warning("%d accelerometer samples beyond 1000 g skipped", n_beyond)
            acc = (acc[0][fine], acc[1][fine])
    accel = None if acc is None else SpecificForce(acc[0] - t0, acc[1], options.accel_sigma_m_s2)
    gyro = None if gyr is None else AngularRate(gyr[0] - t0, gyr[1], options.gyro_sigma_rad_s)
    hd = None
    if headings is not None and len(headings["t_s"]):
        hd = Headings(np.asarray(headings["t_s"], dtype=float) - t0,
                      np.asarray(headings["heading_rad"], dtype=float),
                      np.asarray(headings["sigma_rad"], dtype=float),
                      float(headings.get("outlier_prob", 0.05)))
    vel = gnss_velocities(gnss, t0) if options.gnss_velocity else None
    compass, compass_source = (compass_headings(streams, origin, t0) if options.compass
                               else (None, ""))
    own = headings.get("source", "external") if headings else ""
    if compass is None or not compass.t_s.size:
        res = fuse_local(fixes, accel, gyro, options, t0, origin, hd, own, vel)
    elif not (options.compass_check and inertial_applies(fixes, accel, gyro, options)):
        # the per-axis blocks (or the check off) fuse the compass as it reads
        res = fuse_local(fixes, accel, gyro, options, t0, origin, _merged(hd, compass),
                         f"{own} + {compass_source}" if hd is not None else compass_source, vel)
    else:
        res = _fuse_checked_compass(fixes, accel, gyro, options, t0, origin, hd, own, vel,
                                    compass, compass_source)
    res.report["timings_s"]["total"] = round(time.perf_counter() - t_start, 4)
    if n_beyond:
        res.report["accelerometer_rows_beyond_1000g"] = n_beyond
    if gnss.t_s.size != n_log_fixes:
        res.report["sensors"]["gnss_fixes"] = int(n_log_fixes)
        res.report["sensors"]["photo_geotags"] = int(gnss.t_s.size - n_log_fixes)
    if n_pos:
        res.report["sensors"]["gnss_fixes"] = int(n_log_fixes)
        res.report["sensors"]["sfm_camera_positions"] = int(n_pos)
    return res


def _fuse_checked_compass(fixes: PositionFixes, accel: SpecificForce | None,
                          gyro: AngularRate | None, options: FuseOptions, t0: float,
                          origin: dict[str, float], hd: Headings | None, own: str,
                          vel: VelocityFixes | None, compass: Headings,
                          compass_source: str) -> FuseResult:
    """The inertial chain with the compass checked against the motion's own heading
    (:mod:`pipeline.stages.compass_check`): a fusion without it, then one with its nodes
    corrected (offset taken out, widened) or, without a reference, counted as one reading."""
    both = f"{own} + {compass_source}" if hd is not None else compass_source
    motion = fuse_local(fixes, accel, gyro, options, t0, origin, hd, own, vel)
    off = compass_offset(motion, compass, t0)
    if off is None:
        res = fuse_local(fixes, accel, gyro, options, t0, origin,
                         _merged(hd, as_one_reading(compass)), both, vel)
        res.report["heading"]["compass_offset"] = unobservable_report(compass)
        return res
    source = (f"{both}, its {np.degrees(off.offset_rad):+.1f} deg offset taken out"
              if off.significant else both)
    res = fuse_local(fixes, accel, gyro, options, t0, origin, _merged(hd, corrected(compass, off)),
                     source, vel)
    if off.significant:
        res.report["warnings"].append(off.warning(compass_source.split(",")[0]))
    res.report["heading"]["compass_offset"] = off.report()
    return res


def _merged(hd: Headings | None, compass: Headings) -> Headings:
    """External heading nodes and the compass's, in time order."""
    if hd is None:
        return compass
    both = np.concatenate([hd.t_s, compass.t_s])
    o = np.argsort(both, kind="stable")
    return Headings(both[o], np.concatenate([hd.heading_rad, compass.heading_rad])[o],
                    np.concatenate([np.broadcast_to(hd.sigma_rad, hd.t_s.shape),
                                    np.broadcast_to(compass.sigma_rad, compass.t_s.shape)])[o],
                    max(hd.outlier_prob, compass.outlier_prob))


def fuse_local(fixes: PositionFixes, accel: SpecificForce | None, gyro: AngularRate | None,
               options: FuseOptions, t0: float = 0.0,
               origin: dict[str, float] | None = None, headings: Headings | None = None,
               headings_source: str = "external headings",
               velocities: VelocityFixes | None = None) -> FuseResult:
    """Fuse streams already in the local frame (times in s from t0, positions ENU m)."""
    origin = origin or {"lat_deg": 0.0, "lon_deg": 0.0, "h_m": 0.0}
    if accel is not None and gyro is not None and inertial_applies(fixes, accel, gyro, options):
        return fuse_inertial(fixes, accel, gyro, options, t0, origin, headings,
                             headings_source, velocities)
    return fuse_blocks(fixes, accel, gyro, options, t0, origin, headings, headings_source)


#: the arrays of a cached FuseResult (its npz entry)
RESULT_ARRAYS = ("t_unix_s", "enu_m", "sigma_enu_m", "velocity_m_s", "world_from_device",
                 "heading_sigma_rad", "fix_t_unix_s", "fix_rejected", "fix_enu_m", "fix_sigma_m",
                 "fix_residual_m")
#: the cache entry's format (part of its key): 2 holds the fixes' ENU, sigmas and residuals
RESULT_FORMAT = 2


def log_digest(project: Project) -> list:
    """What a fusion reads from the project: the bytes of every file in sensors/ and of
    calibration.toml (their SHA-256)."""
    files = sorted(p for p in project.sensors_dir.rglob("*") if p.is_file())
    cal = project.calibration_path
    return [tree_digest(files, project.sensors_dir), file_digest(cal) if cal.exists() else None]


def fuse_cached(project: Project, streams: FusionInputs, options: FuseOptions,
                cache: StageCache | None, *, stage: str = "fusion",
                digest: list | None = None) -> FuseResult:
    """:func:`fuse_streams`, reused from ``cache`` (as ``stage``) when the project's logs, its
    calibration.toml (``digest``: their :func:`log_digest`, computed here when not given), the
    streams' geotags, headings and positions and the options are unchanged."""
    cache = cache or StageCache(None)
    k = ""
    if cache.folder is not None:
        k = cache_key(f"fusion/{RESULT_FORMAT}",
                      *(digest if digest is not None else log_digest(project)),
                      options, streams.geotags, streams.headings, streams.positions)
    hit = cache.get(stage, k)
    if hit is not None:
        with np.load(hit, allow_pickle=False) as z:
            arrays = {a: z[a] for a in RESULT_ARRAYS}
            meta = json.loads(str(z["meta"]))
        return FuseResult(**arrays, origin=meta["origin"], report=meta["report"],
                          engine=FusionEngine(meta["engine"]),
                          status=FusionStatus(meta["status"]))
    res = fuse_streams(streams, options)
    if cache.folder is not None:
        buf = io.BytesIO()
        meta = {"origin": res.origin, "report": res.report, "engine": res.engine.value,
                "status": res.status.value}
        np.savez(buf, **{a: getattr(res, a) for a in RESULT_ARRAYS},
                 meta=np.array(json.dumps(meta)))
        with tempfile.TemporaryDirectory(prefix="fusemap-fuse-") as tmp:
            f = Path(tmp) / "fusion.npz"
            f.write_bytes(buf.getvalue())
            cache.put(stage, k, f)
    return res


def run(project: Project, options: FuseOptions | None = None, *,
        force: bool = False) -> dict[str, Any]:
    """``fusemap fuse``: read, fuse, write; returns report.json's content (with the
    timings, which are written to timings.json)."""
    if options is None:
        options = load_options(FuseOptions(), project.options_path, "fuse")
    cache = StageCache(project.cache_dir, force=force)
    cache.clean_temporaries()
    remove_stale_temporaries(project.out_dir)
    t0 = time.perf_counter()
    streams, part = load_log(project)
    t_read = time.perf_counter() - t0
    res = fuse_cached(project, streams, options, cache)
    n_beyond = res.report.get("accelerometer_rows_beyond_1000g")
    if n_beyond:
        part["rows_rejected"] = {**part["rows_rejected"], "accelerometer beyond 1000 g": n_beyond}
    report = {**part, **res.report, "cache": {"reused": cache.hits},
              "outputs": outputs_of("fuse")}
    times = {"fusion": "cached"} if "fusion" in cache.hits else report.get("timings_s", {})
    report["timings_s"] = {**times, "read_log": round(t_read, 4),
                           "total": round(time.perf_counter() - t0, 4)}
    project.save_trajectory(res)
    project.save_report(report)
    write_html_report(project, report, views=False,
                      inputs=lambda: fusion_inputs(res, streams, options))
    return report

