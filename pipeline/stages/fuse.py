"""Fuse a phone's sensor log into a georeferenced trajectory (``fusemap fuse PROJECT``).

Reads every log in ``sensors/``, applies ``calibration.toml``, converts GNSS fixes to a local ENU
frame about the first valid fix (pymap3d), builds the rigid-body graph from whatever sensors the
log has, runs the NBP engine, resolves the heading from motion when nothing else gives it, and
writes ``trajectory.csv``, ``trajectory.geojson`` and ``report.json``.

Modes: ``paper`` (a rigid body per sample, as in Hollick et al. 2016) and ``default`` (rigid
bodies at the GNSS times and at ``rate_hz``, the IMU samples between them summarised by
:mod:`fusion_core.summarise`).
"""

from __future__ import annotations

import io
import json
import logging
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray

from fusion_core import (
    AngularRate,
    Engine,
    GraphOptions,
    Headings,
    PositionFixes,
    RigidBodyGraph,
    SolveOptions,
    SpecificForce,
)
from fusion_core.graph import MAX_ACCEL_M_S2, VelocityFixes
from fusion_core.inertial import (
    ImuSamples,
    InertialEngine,
    InertialMeasurements,
    InertialOptions,
    InertialStatus,
)
from fusion_core.motion import MotionHeadingOptions, motion_headings
from fusion_core.rotation import heading_of, quat_from_matrix, wrap_angle
from fusion_core.summarise import (
    covered,
    jerk_psd_from_data,
    node_times,
    preintegrate,
    summarise_accel,
    summarise_gyro,
    zero_velocity,
)
from pipeline.cache import StageCache, file_digest, tree_digest
from pipeline.cache import key as cache_key
from pipeline.errors import BadInputError
from pipeline.outputs import report_html
from pipeline.progress import progress
from pipeline.project import Project, atomic_write, remove_stale_temporaries

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: the fusion modes (FuseOptions.mode)
FUSE_MODES = ("default", "blocks", "paper")
#: GNSS speed and bearing count as a velocity measurement from this speed on (below it the
#: bearing of a phone is noise), with these one-sigmas (the logs give no usable accuracy)
GNSS_VELOCITY_MIN_SPEED_M_S = 2.0
GNSS_SPEED_SIGMA_M_S = 0.5
GNSS_BEARING_SIGMA_DEG = 10.0

#: 68 % radius of a 2-D Gaussian (what phones report as horizontal accuracy) per axis sigma
HORIZONTAL_ACCURACY_PER_SIGMA = float(np.sqrt(-2.0 * np.log(0.32)))


@dataclass
class FuseOptions:
    """``[fuse]`` in fusemap.toml."""

    mode: str = "default"  # "default" (joint inertial chain: motion, IMU biases, heading
    #                        mixture), "blocks" (per-axis mixture blocks, IMU summarised) or
    #                        "paper" (per-axis blocks, a rigid body per sample)
    rate_hz: float = 10.0  # default / blocks mode: rigid bodies per second (plus every fix)
    jerk_psd: float = 0.0  # white jerk PSD of the motion model, (m/s^3)^2/Hz; 0 = from data
    accel_sigma_m_s2: float = 0.03  # accelerometer white noise, one sigma (paper Table 1)
    gyro_sigma_rad_s: float = float(np.deg2rad(0.055))  # gyroscope white noise (Table 1)
    gnss_outlier_prob: float = 0.05  # prior share of wrong GNSS fixes (the uniform part)
    reject_fix_chi2: float = 16.27  # a fix whose 3-D residual exceeds this (chi2, 3 dof,
    #                                 p = 0.999) after the first solve is dropped whole; 0: keep
    default_gnss_accuracy_m: float = 10.0  # when a fix reports no accuracy
    preintegrate: bool = True  # default mode: IMU-driven motion model (else point summaries)
    max_imu_gap_s: float = 0.5  # IMU gaps longer than this are not bridged by preintegration
    zero_velocity: bool = True  # default mode: v = 0 where the IMU shows the phone at rest
    heading_from_motion: bool = True  # resolve the heading from accelerometer + GNSS
    refine_heading: bool = True  # default mode: profile the heading over the whole log
    refine_rate_hz: float = 5.0  # rigid bodies per second of the profiling graph
    motion_window_s: float = 30.0  # window of the heading-from-motion fit
    max_iterations: int = 20  # engine sweeps
    threads: int = 2  # engine threads
    kernels: int = 5  # Gaussian kernels per message (K)
    accel_bias_sigma_m_s2: float = 0.1  # default mode: prior one-sigma of the residual
    #                                     accelerometer bias (calibration.toml is its mean)
    gyro_bias_sigma_deg_s: float = 0.1  # default mode: prior one-sigma, gyroscope bias
    accel_bias_rw: float = 0.002  # default mode: accelerometer bias drift, m/s^2 per sqrt(s)
    gyro_bias_rw_deg_s: float = 0.001  # default mode: gyro bias drift, deg/s per sqrt(s)
    heading_kernels: int = 12  # default mode: kernels of the initial heading mixture
    gnss_velocity: bool = True  # default mode: the fixes' speed and bearing as velocity
    compass: bool = True  # default mode: headings from the phone's orientation stream or
    #                       magnetometer (WMM declination) as constant nodes


@dataclass
class FuseResult:
    """What the fusion produced (times are UTC unix seconds)."""

    t_unix_s: NDArray[np.float64]
    enu_m: NDArray[np.float64]
    sigma_enu_m: NDArray[np.float64]
    velocity_m_s: NDArray[np.float64]
    world_from_device: NDArray[np.float64]
    heading_sigma_rad: NDArray[np.float64]
    origin: dict[str, float]
    report: dict[str, Any] = field(default_factory=dict)
    #: every position fix the fusion saw (log fixes, geotags, SfM centres; UTC) and whether
    #: it was rejected: the one source of the rejected-fix counts and marks
    fix_t_unix_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    fix_rejected: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))


def _pick(logs: list, attr: str):
    """The stream of that kind with the most samples among the logs."""
    best = None
    for lg in logs:
        s = getattr(lg, attr, None)
        if s is None:
            continue
        if best is None or s.t_s.size > best.t_s.size:
            best = s
    return best


def load_log(project: Project) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read and calibrate the project's logs: the streams (UTC seconds) and a report part."""
    from pipeline.io.sensorlog import read_logs
    from pipeline.stages.calibrate import Calibration, read_calibration

    if not project.sensors_dir.is_dir():
        raise BadInputError("no sensors/ folder", path=str(project.root),
                            fix="put the phone's sensor log (Sensor Logger, phyphox, GnssLogger, "
                                "GPX or NMEA) in PROJECT/sensors/")
    errors: list[BadInputError] = []
    logs = read_logs(project.sensors_dir, errors=errors)
    if not logs and errors:
        raise errors[0]
    if not logs:
        raise BadInputError("no sensor log found", path=str(project.sensors_dir),
                            fix="export the log from the phone app into this folder")
    for e in errors:
        log.warning("skipped %s", e)
    cal = (read_calibration(project.calibration_path) if project.calibration_path.exists()
           else Calibration())
    acc, gyr, gnss = _pick(logs, "accelerometer"), _pick(logs, "gyroscope"), _pick(logs, "gnss")
    rejected: dict[str, int] = {}
    for lg in logs:
        for k, v in lg.rejected.items():
            rejected[k] = rejected.get(k, 0) + int(v)
    mag = _pick(logs, "magnetometer")
    with_ori = [lg for lg in logs
                if lg.orientation_t_s is not None and lg.orientation_wxyz is not None]
    ori = max(with_ori, key=_orientation_count, default=None)
    streams = {
        "accel": None if acc is None else (acc.t_s, cal.apply_accel(acc.xyz)),
        "gyro": None if gyr is None else (gyr.t_s, cal.apply_gyro(gyr.xyz)),
        "gnss": gnss,
        "magnetometer": None if mag is None else (mag.t_s, mag.xyz),
        "orientation": None if ori is None else (ori.orientation_t_s, ori.orientation_wxyz),
    }
    part = {
        "logs": [{"format": lg.format, "source": str(lg.source),
                  "time_is_utc": bool(lg.time_is_utc)} for lg in logs],
        "rows_rejected": rejected,
        "files_skipped": [str(e) for e in errors],
        "calibration": "calibration.toml" if project.calibration_path.exists() else "none",
    }
    return streams, part


def _orientation_count(lg: Any) -> int:
    return 0 if lg.orientation_t_s is None else int(lg.orientation_t_s.size)


def _gnss_enu(gnss, options: FuseOptions) -> tuple[dict[str, float], NDArray[np.float64],
                                                   NDArray[np.float64]]:
    h = np.where(np.isfinite(gnss.h_m), gnss.h_m, 0.0)
    origin = {"lat_deg": float(gnss.lat_deg[0]), "lon_deg": float(gnss.lon_deg[0]),
              "h_m": float(h[0])}
    e, n, u = pymap3d.geodetic2enu(gnss.lat_deg, gnss.lon_deg, h, origin["lat_deg"],
                                   origin["lon_deg"], origin["h_m"])
    enu = np.column_stack([e, n, u])
    hacc = np.where(np.isfinite(gnss.horizontal_accuracy_m) & (gnss.horizontal_accuracy_m > 0),
                    gnss.horizontal_accuracy_m, options.default_gnss_accuracy_m)
    sig_h = hacc / HORIZONTAL_ACCURACY_PER_SIGMA
    vacc = gnss.vertical_accuracy_m
    sig_v = np.where(np.isfinite(vacc) & (vacc > 0), vacc, 1.5 * hacc)
    sig_v = np.where(np.isfinite(gnss.h_m), sig_v, 1e4)
    return origin, enu, np.column_stack([sig_h, sig_h, sig_v])


def with_geotags(gnss, geotags: dict[str, Any] | None):
    """The log's GNSS fixes with the photos' geotags added as more fixes at the photos'
    capture times (log clock): each photo then has a rigid body of its own, and its geotag is a
    constant node on it.  ``geotags``: ``t_s, lat_deg, lon_deg, h_m, accuracy_m`` arrays."""
    from pipeline.io.sensorlog import GnssFixes

    if not geotags or not len(geotags["t_s"]) or gnss is None:
        return gnss
    t = np.asarray(geotags["t_s"], dtype=float)
    keep = np.isfinite(t) & ~np.isin(t, gnss.t_s)
    if not keep.any():
        return gnss
    n = int(keep.sum())
    nan = np.full(n, np.nan)
    cols = {
        "t_s": (gnss.t_s, t[keep]),
        "lat_deg": (gnss.lat_deg, np.asarray(geotags["lat_deg"], dtype=float)[keep]),
        "lon_deg": (gnss.lon_deg, np.asarray(geotags["lon_deg"], dtype=float)[keep]),
        "h_m": (gnss.h_m, np.asarray(geotags["h_m"], dtype=float)[keep]),
        "horizontal_accuracy_m": (gnss.horizontal_accuracy_m,
                                  np.asarray(geotags["accuracy_m"], dtype=float)[keep]),
        "vertical_accuracy_m": (gnss.vertical_accuracy_m, nan),
        "speed_m_s": (gnss.speed_m_s, nan),
        "bearing_deg": (gnss.bearing_deg, nan),
    }
    merged = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.argsort(merged["t_s"], kind="stable")
    return GnssFixes(**{k: v[order] for k, v in merged.items()},
                     source=f"{gnss.source} + {n} photo geotags")


def fuse_streams(streams: dict[str, Any], options: FuseOptions,
                 geotags: dict[str, Any] | None = None,
                 headings: dict[str, Any] | None = None,
                 positions: dict[str, Any] | None = None) -> FuseResult:
    """The fusion itself, on streams already read (UTC unix seconds); ``geotags`` (see
    :func:`with_geotags`) join the GNSS fixes; ``headings`` (``t_s`` UTC, ``heading_rad``,
    ``sigma_rad``, ``source``: e.g. the georeferenced SfM cameras) are constant nodes on the
    device heading, used instead of the heading from motion; ``positions`` (``t_s`` UTC,
    ``enu_m``, ``sigma_m`` about ``origin``, ``outlier_prob``: e.g. the georeferenced SfM camera
    centres) are more position constant nodes."""
    t_start = time.perf_counter()
    acc, gyr = streams.get("accel"), streams.get("gyro")
    n_log_fixes = 0 if streams.get("gnss") is None else streams["gnss"].t_s.size
    gnss = with_geotags(streams.get("gnss"), geotags)
    if gnss is None or gnss.t_s.size == 0:
        raise BadInputError("the log has no GNSS fixes", fix="record Location / GPS in the "
                            "app: fusemap needs at least a few fixes to georeference")
    if options.mode not in FUSE_MODES:
        raise BadInputError(f"unknown fuse mode {options.mode!r}",
                            fix='use mode = "default", "blocks" or "paper"')
    starts = [gnss.t_s[0]] + [s[0][0] for s in (acc, gyr) if s is not None]
    t0 = float(min(starts))
    origin, enu, sig = _gnss_enu(gnss, options)
    fixes = PositionFixes(gnss.t_s - t0, enu, sig, outlier_prob=options.gnss_outlier_prob)
    n_pos = 0
    if positions is not None and len(positions["t_s"]):
        n_before = fixes.t_s.size
        fixes = _with_positions(fixes, positions, origin, t0)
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
    vel = _gnss_velocities(gnss, t0) if options.gnss_velocity else None
    compass, compass_source = (_compass_headings(streams, origin, t0) if options.compass
                               else (None, ""))
    if compass is not None and compass.t_s.size:
        if hd is None:
            hd, headings = compass, {"source": compass_source}
        else:
            both = np.concatenate([hd.t_s, compass.t_s])
            o = np.argsort(both, kind="stable")
            hd = Headings(both[o], np.concatenate([hd.heading_rad, compass.heading_rad])[o],
                          np.concatenate([np.broadcast_to(hd.sigma_rad, hd.t_s.shape),
                                          np.broadcast_to(compass.sigma_rad,
                                                          compass.t_s.shape)])[o],
                          max(hd.outlier_prob, compass.outlier_prob))
            headings = {**(headings or {}), "source": f"{(headings or {}).get('source', '')} "
                        f"+ {compass_source}"}
    res = fuse_local(fixes, accel, gyro, options, t0, origin, hd,
                     headings.get("source", "external") if headings else "", vel)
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


def _with_positions(fixes: PositionFixes, positions: dict[str, Any], origin: dict[str, float],
                    t0: float) -> PositionFixes:
    """The fixes with more position constant nodes (ENU about ``positions["origin"]``, moved
    into this fusion's frame when the origins differ).  One stream has one outlier
    probability: the larger of the two is kept."""
    enu = np.asarray(positions["enu_m"], dtype=float)
    o = positions.get("origin", origin)
    if o != origin:
        lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], o["lat_deg"],
                                           o["lon_deg"], o["h_m"])
        enu = np.column_stack(pymap3d.geodetic2enu(lat, lon, h, origin["lat_deg"],
                                                   origin["lon_deg"], origin["h_m"]))
    t = np.asarray(positions["t_s"], dtype=float) - t0
    keep = np.isfinite(t) & ~np.isin(t, fixes.t_s)
    t_all = np.concatenate([fixes.t_s, t[keep]])
    order = np.argsort(t_all, kind="stable")
    return PositionFixes(
        t_all[order], np.vstack([fixes.enu_m, enu[keep]])[order],
        np.vstack([fixes.sigma_m, np.asarray(positions["sigma_m"], dtype=float)[keep]])[order],
        outlier_prob=max(fixes.outlier_prob, float(positions.get("outlier_prob", 0.05))))


#: the inertial chain needs both IMU streams at this rate at least, over this share of the
#: fixes' time span (else the per-axis blocks fuse what there is)
MIN_IMU_RATE_HZ = 5.0
MIN_IMU_COVER = 0.5


#: fixes worse than this (median horizontal sigma, e.g. indoors) cannot bound an inertial
#: chain's drift (a phone's bias integrates to hundreds of metres in a minute): such logs are
#: fused by the per-axis blocks, whose motion prior keeps the track smooth
MAX_INERTIAL_GNSS_SIGMA_M = 10.0


def _imu_covers(accel: SpecificForce, gyro: AngularRate, fixes: PositionFixes) -> bool:
    """Whether the log has an IMU the inertial chain can run on."""
    if min(accel.t_s.size, gyro.t_s.size) < 10:
        return False
    lo, hi = max(accel.t_s[0], gyro.t_s[0]), min(accel.t_s[-1], gyro.t_s[-1])
    rate = min(accel.t_s.size, gyro.t_s.size) / max(hi - lo, 1e-9)
    span = max(float(np.ptp(fixes.t_s)), 1e-9)
    cover = (min(hi, fixes.t_s[-1]) - max(lo, fixes.t_s[0])) / span
    return bool(rate >= MIN_IMU_RATE_HZ and cover >= MIN_IMU_COVER)


def fuse_local(fixes: PositionFixes, accel: SpecificForce | None, gyro: AngularRate | None,
               options: FuseOptions, t0: float = 0.0,
               origin: dict[str, float] | None = None, headings: Headings | None = None,
               headings_source: str = "external headings",
               velocities: VelocityFixes | None = None) -> FuseResult:
    """Fuse streams already in the local frame (times in s from t0, positions ENU m)."""
    origin = origin or {"lat_deg": 0.0, "lon_deg": 0.0, "h_m": 0.0}
    if (options.mode == "default" and accel is not None and gyro is not None
            and _imu_covers(accel, gyro, fixes)
            and float(np.median(fixes.sigma_m[:, :2])) <= MAX_INERTIAL_GNSS_SIGMA_M):
        return fuse_inertial(fixes, accel, gyro, options, t0, origin, headings,
                             headings_source, velocities)
    return _fuse_blocks(fixes, accel, gyro, options, t0, origin, headings, headings_source)


def _fuse_blocks(fixes: PositionFixes, accel: SpecificForce | None, gyro: AngularRate | None,
                 options: FuseOptions, t0: float, origin: dict[str, float],
                 headings: Headings | None, headings_source: str) -> FuseResult:
    """The per-axis mixture blocks (``blocks`` and ``paper`` modes, and logs without both
    IMU streams)."""
    t_start = time.perf_counter()
    stop = max(fixes.t_s[-1], *(s.t_s[-1] for s in (accel, gyro) if s is not None))
    jerk_psd = options.jerk_psd
    if not jerk_psd > 0 and accel is not None:
        grid = node_times(0.0, float(stop), 20.0)
        jerk_psd = jerk_psd_from_data(accel, grid, gyro)
    elif not jerk_psd > 0:
        jerk_psd = 1.0
    heading_accel: SpecificForce | None = None

    imu_span = [(s.t_s[0], s.t_s[-1]) for s in (accel, gyro) if s is not None and s.t_s.size]

    def summarised(rate_hz: float) -> tuple[list, SpecificForce | None]:
        # the regular grid only where the IMU has data; elsewhere a node per GNSS fix
        if imu_span:
            lo = max(0.0, min(a for a, _ in imu_span))
            hi = min(float(stop), max(b for _, b in imu_span))
            grid = node_times(lo, hi, rate_hz, fixes.t_s)
            ref = accel if accel is not None else gyro
            assert ref is not None
            grid = grid[covered(grid, ref.t_s, options.max_imu_gap_s)]
            nodes = np.unique(np.concatenate([grid, fixes.t_s]))
        else:
            nodes = np.unique(fixes.t_s)
        out: list = []
        if gyro is not None:
            out.append(summarise_gyro(gyro, nodes))
        if accel is None:
            return out, None
        s_acc = summarise_accel(accel, nodes, gyro, jerk_psd)
        if options.preintegrate:
            pre = preintegrate(accel, nodes, gyro, options.max_imu_gap_s)
            if pre.t0_s.size:
                out.append(pre)
            if options.zero_velocity:
                zv = zero_velocity(accel, gyro, nodes, fixes=fixes)
                if zv.t_s.size:
                    out.append(zv)
        elif s_acc.t_s.size:
            out.append(s_acc)
        return out, s_acc

    if options.mode == "paper":
        imu: list = [s for s in (accel, gyro) if s is not None]
    else:
        imu, heading_accel = summarised(options.rate_hz)
    t_prep = time.perf_counter() - t_start

    used = {"fixes": fixes}
    refine = (headings is None and options.heading_from_motion and options.mode != "paper"
              and options.preintegrate and options.refine_heading and accel is not None)
    # progress in sweeps: each solve has max_iterations of them (one that converges early
    # jumps to its share); the plan is the first solve, the heading profile's three and the
    # final one, plus one when outlier screening drops fixes
    it_max = options.max_iterations
    plan = {"solves": 5 if refine else 2 if options.heading_from_motion and accel is not None
            else 1, "done": 0}

    def solve(extra: list, streams: list | None = None) -> tuple[RigidBodyGraph, Engine, Any]:
        g = RigidBodyGraph(GraphOptions(jerk_psd=jerk_psd, K=options.kernels))
        g.add(used["fixes"], *(imu if streams is None else streams), *extra)
        e = Engine(g, SolveOptions(max_iterations=it_max, threads=options.threads))
        base = plan["done"] * it_max
        plan["solves"] = max(plan["solves"], plan["done"] + 1)

        def on_sweep(i: int) -> None:
            progress("fusion sweeps", base + i, plan["solves"] * it_max, "sweeps")

        rep = e.solve(on_sweep)
        plan["done"] += 1
        progress("fusion sweeps", plan["done"] * it_max, plan["solves"] * it_max, "sweeps")
        return g, e, rep

    coarse: list | None = None
    coarse_acc: SpecificForce | None = None
    if refine:
        # the heading is found on a coarser graph (the first solve only serves the tilt and
        # the motion fit, the profile only compares misfits); the final solve is full rate
        coarse, coarse_acc = summarised(options.refine_rate_hz)
    log.info("fusion: first solve (heading unknown)")
    graph, engine, rep = solve([], coarse)
    solves = [rep]
    n_rejected_3d = 0
    if options.reject_fix_chi2 > 0:
        used["fixes"], n_rejected_3d = _screen_fixes(fixes, graph, engine,
                                                     options.reject_fix_chi2)
        fixes_h = used["fixes"]
        if n_rejected_3d:
            plan["solves"] += 1
            graph, engine, rep = solve([], coarse)
            solves.append(rep)
    else:
        fixes_h = fixes
    heading_part: dict[str, Any] = {"source": "none: heading unknown (uniform)"}
    full_rate = not refine  # whether the current solve is on the full-rate graph
    acc_stream = coarse_acc if refine else (
        heading_accel or next((s for s in imu if isinstance(s, SpecificForce)), None))
    if headings is not None:
        log.info("fusion: final solve with the heading from %s", headings_source)
        plan["solves"] = plan["done"] + 1
        graph, engine, rep = solve([headings])
        solves.append(rep)
        full_rate = True
        heading_part = {"source": headings_source, "constant_nodes": int(headings.t_s.size),
                        "sigma_deg": float(np.degrees(np.median(headings.sigma_rad))
                                           / np.sqrt(headings.t_s.size))}
    elif options.heading_from_motion and acc_stream is not None:
        mo = MotionHeadingOptions(window_s=options.motion_window_s)
        for _ in range(1 if refine else 2):
            ai = np.clip(np.searchsorted(graph.t_s, acc_stream.t_s), 0, graph.n_nodes - 1)
            R = engine.world_from_device()[ai]
            hd, summ = motion_headings(acc_stream.t_s, acc_stream.f_m_s2, R, fixes_h.t_s,
                                       fixes_h.enu_m[:, :2], fixes_h.sigma_m[:, :2], mo)
            heading_part = {"source": "motion (accelerometer + GNSS)", **summ}
            if hd.t_s.size == 0:
                heading_part["source"] = "none: too little motion to resolve the heading"
                break
            if refine:
                log.info("fusion: profiling the heading from motion")
                hd, prof = _refine_heading(hd, float(np.radians(summ["sigma_deg"])),
                                           coarse or [], solve, solves)
                heading_part.update(prof)
            log.info("fusion: final solve with the heading")
            graph, engine, rep = solve([hd])
            solves.append(rep)
            full_rate = True
    if refine and not full_rate:
        # no heading found: the answer is the full-rate graph without one (the solves so far
        # ran on the coarser profiling graph)
        graph, engine, rep = solve([])
        solves.append(rep)
    progress("fusion sweeps", plan["solves"] * it_max, plan["solves"] * it_max, "sweeps")
    x, sx = engine.position()
    v, _ = engine.velocity()
    Rwd = engine.world_from_device()
    total = time.perf_counter() - t_start
    why = ("" if options.mode != "default" else
           ": the log lacks an IMU the inertial chain can use" if accel is None or gyro is None
           or not _imu_covers(accel, gyro, fixes) else
           f": the fixes (median sigma {float(np.median(fixes.sigma_m[:, :2])):.0f} m) are too "
           "poor to bound an inertial chain")
    report = {
        "enu_origin": origin,
        "mode": options.mode,
        "engine": f"per-axis mixture blocks{why}",
        "jerk_psd": round(float(jerk_psd), 6),
        "rigid_bodies": graph.n_nodes,
        "sensors": {k: int(v) for k, v in {
            "gnss_fixes": fixes.t_s.size,
            "accelerometer_samples": 0 if accel is None else accel.t_s.size,
            "gyroscope_samples": 0 if gyro is None else gyro.t_s.size}.items()},
        "constant_nodes": graph.sensors(),
        "gnss_fixes_rejected_3d": int(n_rejected_3d),
        "sigma_median_m": np.median(sx, axis=0).round(4).tolist(),
        "iterations": [r.iterations for r in solves],
        "converged": bool(all(r.converged for r in solves)),
        "heading": heading_part,
        "timings_s": {"prepare": round(t_prep, 4),
                      "solves": [round(r.seconds, 4) for r in solves],
                      "total": round(total, 4)},
        "options": asdict(options),
    }
    rejected = np.zeros(fixes.t_s.size, dtype=bool)
    if n_rejected_3d:
        rejected = ~np.isin(fixes.t_s, used["fixes"].t_s)
    check = fix_agreement(fixes, graph.t_s, x, sx, rejected)
    report["gnss_fix_residuals"] = check.summary
    report["warnings"] = check.warnings
    report["track_agrees_with_fixes"] = check.agrees
    return FuseResult(graph.t_s + t0, x, sx, v, Rwd, engine.heading_sigma(), origin, report,
                      fixes.t_s + t0, rejected)


def _compass_headings(streams: dict[str, Any], origin: dict[str, float], t0: float
                      ) -> tuple[Headings | None, str]:
    """Heading constant nodes from the phone's own orientation stream (Android rotation
    vector) or else its magnetometer (tilt-compensated with the accelerometer), magnetic
    north turned to true north with the World Magnetic Model's declination."""
    from pipeline.stages.headings import (
        declination_deg,
        magnetometer_headings,
        orientation_headings,
    )

    ori, mag, acc = streams.get("orientation"), streams.get("magnetometer"), streams.get("accel")
    if ori is None and (mag is None or acc is None):
        return None, ""
    src = "phone orientation stream (rotation vector)" if ori is not None else "magnetometer"
    first = ori if ori is not None else mag
    t_first = float(first[0][0]) if first is not None else 0.0
    dec = float(np.radians(declination_deg(origin["lat_deg"], origin["lon_deg"], origin["h_m"],
                                           t_first)))
    if ori is not None:
        h = orientation_headings(ori[0], ori[1], dec)
    elif mag is not None and acc is not None:
        h = magnetometer_headings(mag[0], mag[1], acc[0], acc[1], dec)
    if h.t_s.size == 0:
        return None, ""
    return (Headings(h.t_s - t0, h.heading_rad, h.sigma_rad, h.outlier_prob),
            f"{src}, declination {np.degrees(dec):+.2f} deg (WMM)")


def _gnss_velocities(gnss, t0: float) -> VelocityFixes | None:
    """The fixes' speed and bearing (Doppler, on phones) as horizontal velocity measurements
    where the speed is at least GNSS_VELOCITY_MIN_SPEED_M_S; the vertical is left free."""
    if gnss is None:
        return None
    sp, br = gnss.speed_m_s, gnss.bearing_deg
    ok = np.isfinite(sp) & np.isfinite(br) & (sp >= GNSS_VELOCITY_MIN_SPEED_M_S)
    if not ok.any():
        return None
    b = np.radians(br[ok])
    v = np.column_stack([sp[ok] * np.sin(b), sp[ok] * np.cos(b), np.zeros(int(ok.sum()))])
    cross = sp[ok] * np.radians(GNSS_BEARING_SIGMA_DEG)
    s_h = np.sqrt(GNSS_SPEED_SIGMA_M_S**2 + cross**2)
    sig = np.column_stack([s_h, s_h, np.full(s_h.size, 1e3)])
    return VelocityFixes(gnss.t_s[ok] - t0, v, sig)


def _gyro_at_rest(gyro: AngularRate, t_s: NDArray[np.float64], sigma_rad_s: float,
                  half_window_s: float = 0.25, floor_rad_s: float = float(np.radians(0.002))
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Where the phone is at rest its gyro reads its own bias: the mean reading of the
    window around each rest node, one-sigma sigma / sqrt(n) (and a floor for slow motion the
    rest test cannot see).  Nodes closer than the window to the previous one are skipped so
    that no sample counts twice."""
    keep: list[int] = []
    last = -np.inf
    for i, t in enumerate(t_s):
        if t - last >= 2 * half_window_s:
            keep.append(i)
            last = t
    ts = t_s[keep]
    lo = np.searchsorted(gyro.t_s, ts - half_window_s)
    hi = np.searchsorted(gyro.t_s, ts + half_window_s)
    n = hi - lo
    ok = n >= 5
    cs = np.vstack([np.zeros((1, 3)), np.cumsum(gyro.w_rad_s, axis=0)])
    mean = (cs[hi] - cs[lo]) / np.maximum(n, 1)[:, None]
    sig = np.sqrt(sigma_rad_s**2 / np.maximum(n, 1) + floor_rad_s**2)
    return ts[ok], mean[ok], np.repeat(sig[ok, None], 3, axis=1)


@dataclass
class FixAgreement:
    """How the fused track agrees with the fixes it was given (the one place that judges it;
    the summary, report.json and report.html all show this)."""

    agrees: bool
    warnings: list[str]
    summary: dict[str, Any]


#: accepted fixes beyond 3 sigma on an axis happen at 0.3 % per axis by chance: more than this
#: share of them, or any beyond FIX_WORST_SIGMA, means the track and the fixes disagree
FIX_FAR_SHARE = 0.03
FIX_WORST_SIGMA = 6.0


def fix_agreement(fixes: PositionFixes, t_s: NDArray[np.float64], enu_m: NDArray[np.float64],
                  sigma_enu_m: NDArray[np.float64], rejected: NDArray[np.bool_],
                  used: NDArray[np.bool_] | None = None,
                  sigma_scale: NDArray[np.float64] | None = None,
                  max_rejected_share: float = 0.10) -> FixAgreement:
    """Check every accepted fix against the fused track (times in the fixes' frame): its
    residual normalised by sqrt(sigma_fix^2 + sigma_track^2) per axis, and the share of fixes
    rejected."""
    used = np.ones(fixes.t_s.size, dtype=bool) if used is None else used
    scale = np.ones(3) if sigma_scale is None else np.asarray(sigma_scale, dtype=float)
    inside = used & (fixes.t_s >= t_s[0]) & (fixes.t_s <= t_s[-1])
    x = np.column_stack([np.interp(fixes.t_s, t_s, enu_m[:, k]) for k in range(3)])
    sx = np.column_stack([np.interp(fixes.t_s, t_s, sigma_enu_m[:, k]) for k in range(3)])
    z = (fixes.enu_m - x) / np.sqrt((fixes.sigma_m * scale) ** 2 + sx**2)
    acc = inside & ~rejected
    warnings: list[str] = []
    agrees = True
    n_used = int(inside.sum())
    share = float((rejected & inside).sum() / max(n_used, 1))
    if share > max_rejected_share:
        agrees = False
        warnings.append(f"{int((rejected & inside).sum())} of {n_used} GNSS fixes rejected as "
                        f"outliers ({share:.0%}, more than {max_rejected_share:.0%}): the log "
                        "disagrees with its own fixes")
    worst = float(np.max(np.abs(z[acc]))) if acc.any() else 0.0
    n_far = int(np.sum(np.any(np.abs(z[acc]) > 3.0, axis=1))) if acc.any() else 0
    if acc.any() and (n_far > max(2, FIX_FAR_SHARE * acc.sum()) or worst > FIX_WORST_SIGMA):
        agrees = False
        warnings.append(f"{n_far} accepted GNSS fixes lie more than 3 sigma from the fused "
                        f"track (worst {worst:.1f} sigma): the track or the fixes' stated "
                        "accuracy is wrong")
    dist = np.linalg.norm(fixes.enu_m - x, axis=1)
    summary = {
        "normalised_rms": round(float(np.sqrt(np.mean(z[acc] ** 2))), 4) if acc.any() else None,
        "max_normalised": round(worst, 4),
        "beyond_3_sigma": n_far,
        "max_distance_m": round(float(np.max(dist[acc])), 3) if acc.any() else None,
        "rejected_share": round(share, 4)}
    return FixAgreement(agrees, warnings, summary)


def fuse_inertial(fixes: PositionFixes, accel: SpecificForce, gyro: AngularRate,
                  options: FuseOptions, t0: float, origin: dict[str, float],
                  headings: Headings | None = None, headings_source: str = "external headings",
                  velocities: VelocityFixes | None = None) -> FuseResult:
    """The default fusion: one joint chain of rigid bodies (position, velocity, orientation
    and both IMU biases) with the heading as a mixture (:mod:`fusion_core.inertial`)."""
    t_start = time.perf_counter()
    io_ = InertialOptions(
        rate_hz=options.rate_hz, accel_sigma_m_s2=options.accel_sigma_m_s2,
        gyro_sigma_rad_s=options.gyro_sigma_rad_s,
        accel_bias_sigma_m_s2=options.accel_bias_sigma_m_s2,
        gyro_bias_sigma_rad_s=float(np.radians(options.gyro_bias_sigma_deg_s)),
        accel_bias_rw=options.accel_bias_rw,
        gyro_bias_rw=float(np.radians(options.gyro_bias_rw_deg_s)),
        gnss_outlier_prob=options.gnss_outlier_prob, n_headings=options.heading_kernels,
        max_imu_gap_s=options.max_imu_gap_s, threads=options.threads,
        heading_outlier_prob=headings.outlier_prob if headings is not None else 0.05)
    imu = ImuSamples(accel.t_s, accel.f_m_s2, gyro.t_s, gyro.w_rad_s)
    # zero-velocity constant nodes where the IMU is quiet and the GNSS does not move
    vt, vz, vs = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    n_zv = 0
    gt, gz, gs = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    if options.zero_velocity:
        lo, hi = max(accel.t_s[0], gyro.t_s[0]), min(accel.t_s[-1], gyro.t_s[-1])
        grid = np.arange(lo, hi, 1.0 / options.rate_hz)
        zv = zero_velocity(accel, gyro, grid, fixes=fixes)
        if velocities is not None and velocities.t_s.size:
            # a fix showing speed overrules a quiet IMU (a smooth drive is not rest)
            near = np.abs(velocities.t_s[np.clip(np.searchsorted(velocities.t_s, zv.t_s), 0,
                                                 velocities.t_s.size - 1)] - zv.t_s) < 1.5
            zv = VelocityFixes(zv.t_s[~near], zv.enu_m_s[~near], zv.sigma_m_s[~near])
        vt, vz, vs, n_zv = zv.t_s, zv.enu_m_s, np.broadcast_to(zv.sigma_m_s, zv.enu_m_s.shape), \
            zv.t_s.size
        gt, gz, gs = _gyro_at_rest(gyro, zv.t_s, options.gyro_sigma_rad_s)
    n_gv = 0
    if velocities is not None and velocities.t_s.size:
        n_gv = velocities.t_s.size
        vt = np.concatenate([vt, velocities.t_s])
        vz = np.vstack([vz, velocities.enu_m_s])
        vs = np.vstack([vs, velocities.sigma_m_s])
        o = np.argsort(vt, kind="stable")
        vt, vz, vs = vt[o], vz[o], vs[o]
    meas = InertialMeasurements(
        fixes.t_s, fixes.enu_m, fixes.sigma_m, vt, vz, np.ascontiguousarray(vs), gt, gz, gs,
        *((headings.t_s, headings.heading_rad, np.asarray(headings.sigma_rad, dtype=float))
          if headings is not None
          else (np.zeros(0), np.zeros(0), np.zeros(0))))
    engine = InertialEngine(imu, meas, io_)
    t_prep = time.perf_counter() - t_start

    def on_pass(i: int, n: int) -> None:
        progress("fusion sweeps", i, n, "passes")

    r = engine.solve(on_pass)
    t_solve = time.perf_counter() - t_start - t_prep
    rejected = r.fix_rejected
    outside = r.fix_node < 0
    ok = ~outside
    warnings: list[str] = list(r.messages) if r.status is not InertialStatus.OK else []
    if r.status is InertialStatus.DIVERGED:
        warnings.append("the fused track diverged from the GNSS fixes: positions are not "
                        "trustworthy (check the log's IMU rates, calibration.toml and the "
                        "fixes' accuracy)")
    check = fix_agreement(fixes, r.t_s, r.enu_m, r.sigma_enu_m, rejected, ok,
                          r.fix_sigma_scale, io_.max_rejected_share)
    warnings += check.warnings
    agrees = check.agrees and r.status is not InertialStatus.DIVERGED
    if np.any(r.fix_sigma_scale >= io_.max_variance_factor):
        agrees = False
        warnings.append(f"the GNSS fixes scatter about the track more than "
                        f"{io_.max_variance_factor:g}x their stated accuracy: their sigmas "
                        "were scaled by that much, and the track may still be off")
    elif np.any(r.fix_sigma_scale > 1.0):
        log.info("fusion: the fixes scatter %.2fx (horizontal) and %.2fx (vertical) their "
                 "stated accuracy: their sigmas were scaled", r.fix_sigma_scale[0],
                 r.fix_sigma_scale[2])
    if outside.any():
        warnings.append(f"{int(outside.sum())} GNSS fixes lie outside the IMU's time span "
                        "and were not used")
    hd_end = float(np.degrees(heading_of(r.world_from_device[-1:]))[0])
    heading_part: dict[str, Any] = {
        "resolved": r.heading_resolved,
        "sigma_deg": round(float(np.degrees(np.median(r.heading_sigma_rad))), 4),
        "sigma_deg_end": round(float(np.degrees(r.heading_sigma_rad[-1])), 4),
        "end_deg": round(hd_end, 3),
        "kernels": io_.n_headings,
        "belief": None if r.heading_belief is None else {
            "kind": "bounded circular Gaussian mixture (eq. 5), Runnalls-reduced",
            "means_deg": np.degrees(r.heading_belief.means).round(3).tolist(),
            "sigmas_deg": np.degrees(np.sqrt(r.heading_belief.variances)).round(3).tolist(),
            "weights": np.round(r.heading_belief.weights, 6).tolist()},
        "modes": [{"heading_deg": round(float(np.degrees(m.heading_rad)), 3),
                   "sigma_deg": round(float(np.degrees(m.sigma_rad)), 3),
                   "weight": round(m.weight, 6)} for m in r.heading_modes[:6]],
    }
    if r.heading_resolved:
        heading_part["source"] = ("motion (IMU + GNSS) in the graph" if headings is None
                                  else headings_source)
    else:
        heading_part["source"] = (f"none: unobservable in this log ({len(r.heading_modes)} "
                                  "modes of the heading mixture remain)")
        heading_part.pop("sigma_deg")
    if headings is not None:
        heading_part["constant_nodes"] = int(headings.t_s.size)
    sx = r.sigma_enu_m

    def bias_part(b: NDArray[np.float64], s: NDArray[np.float64], scale: float,
                  unit: str) -> dict[str, Any]:
        return {f"mean_{unit}": (b.mean(axis=0) * scale).round(6).tolist(),
                f"start_{unit}": (b[0] * scale).round(6).tolist(),
                f"end_{unit}": (b[-1] * scale).round(6).tolist(),
                f"sigma_end_{unit}": (s[-1] * scale).round(6).tolist()}

    report = {
        "enu_origin": origin,
        "mode": options.mode,
        "engine": "inertial chain (motion, IMU biases, heading mixture)",
        "rigid_bodies": int(r.t_s.size),
        "sensors": {"gnss_fixes": int(fixes.t_s.size),
                    "accelerometer_samples": int(accel.t_s.size),
                    "gyroscope_samples": int(gyro.t_s.size)},
        "constant_nodes": {"gnss_fixes": int(ok.sum()), "zero_velocity": int(n_zv),
                           "gnss_velocity": int(n_gv),
                           "headings": 0 if headings is None else int(headings.t_s.size)},
        "gnss_fixes_rejected_3d": int(rejected.sum()),
        "gnss_sigma_scale": r.fix_sigma_scale.round(4).tolist(),
        "gnss_fixes_outside_imu": int(outside.sum()),
        "gnss_fix_residuals": check.summary,
        "sigma_median_m": np.median(sx, axis=0).round(4).tolist(),
        "iterations": [r.passes],
        "converged": r.status is not InertialStatus.DIVERGED,
        "track_agrees_with_fixes": agrees,
        "status": r.status.value,
        "heading": heading_part,
        "imu_biases": {
            "accelerometer": bias_part(r.accel_bias_m_s2, r.sigma_accel_bias_m_s2, 1.0, "m_s2"),
            "gyroscope": bias_part(r.gyro_bias_rad_s, r.sigma_gyro_bias_rad_s,
                                   float(np.degrees(1.0)), "deg_s")},
        "warnings": warnings,
        "timings_s": {"prepare": round(t_prep, 4), "solves": [round(t_solve, 4)],
                      "total": round(time.perf_counter() - t_start, 4)},
        "options": asdict(options),
    }
    return FuseResult(r.t_s + t0, r.enu_m, sx, r.velocity_m_s, r.world_from_device,
                      r.heading_sigma_rad, origin, report, fixes.t_s + t0, rejected)


def _screen_fixes(fixes: PositionFixes, graph: RigidBodyGraph, engine: Engine,
                  chi2: float) -> tuple[PositionFixes, int]:
    """Drop the fixes whose whole 3-D residual against a first solve is beyond ``chi2``
    (sum over axes of r^2 / (sigma_fix^2 + sigma_fused^2)).  The engine's mixtures judge each
    axis alone, so a fix that is far off horizontally would still count vertically; a GNSS
    outlier is one event in all three coordinates."""
    x, sx = engine.position()
    node = graph._attach(fixes.t_s)
    d2 = np.sum((fixes.enu_m - x[node]) ** 2 / (fixes.sigma_m**2 + sx[node] ** 2), axis=1)
    keep = d2 <= chi2
    if keep.all() or keep.sum() < 3:
        return fixes, 0
    return (PositionFixes(fixes.t_s[keep], fixes.enu_m[keep], fixes.sigma_m[keep],
                          fixes.outlier_prob), int((~keep).sum()))


def _refine_heading(hd: Headings, sigma_rad: float, coarse: list, solve, solves: list
                    ) -> tuple[Headings, dict[str, Any]]:
    """Profile the heading: hold it at psi + d for d in (-s, 0, s) with tight constant nodes,
    solve a coarser graph, and fit a parabola to the data's misfit J(d) (the MAP objective,
    :meth:`fusion_core.Engine.objective`).  Its minimum is the heading the whole log prefers
    (the joint estimate a batch smoother would find), its curvature the sigma: J is a
    chi-square, so the information is J''/2.  Falls back to the motion fit when the profile is
    not convex."""
    s = float(np.clip(sigma_rad, np.radians(1.0), np.radians(10.0)))
    offsets = np.array([-s, 0.0, s])
    J = []
    n = hd.t_s.size
    for d in offsets:
        held = Headings(hd.t_s, wrap_angle(hd.heading_rad + d),
                        np.full(n, np.radians(0.05) * np.sqrt(n)), 0.0)
        _, e, rep = solve([held], coarse)
        solves.append(rep)
        J.append(e.objective())
    a, b, _ = np.polyfit(offsets, np.asarray(J), 2)
    prof: dict[str, Any] = {"profile_offsets_deg": np.degrees(offsets).round(3).tolist(),
                            "profile_chi2": np.round(J, 3).tolist()}
    if not a > 0:
        prof["profile"] = "not convex: kept the motion fit"
        return hd, prof
    d_best = float(np.clip(-b / (2 * a), -2 * s, 2 * s))
    sig = float(np.sqrt(1.0 / a))
    prof.update({"profile": "refined", "refined_offset_deg": round(float(np.degrees(d_best)), 4),
                 "sigma_deg": float(np.degrees(sig))})
    return Headings(hd.t_s, wrap_angle(hd.heading_rad + d_best), np.full(n, sig * np.sqrt(n)),
                    hd.outlier_prob), prof


TRAJECTORY_COLUMNS = ("time_unix_s,lat_deg,lon_deg,h_m,e_m,n_m,u_m,sigma_e_m,sigma_n_m,"
                      "sigma_u_m,qw,qx,qy,qz,ve_m_s,vn_m_s,vu_m_s,heading_deg,sigma_heading_deg")


def trajectory_csv(res: FuseResult) -> bytes:
    """trajectory.csv: one row per rigid body (quaternion = world_from_device, ENU world,
    heights ellipsoidal)."""
    o = res.origin
    lat, lon, h = pymap3d.enu2geodetic(res.enu_m[:, 0], res.enu_m[:, 1], res.enu_m[:, 2],
                                       o["lat_deg"], o["lon_deg"], o["h_m"])
    q = quat_from_matrix(res.world_from_device)
    hd = np.degrees(heading_of(res.world_from_device))
    sh = np.degrees(res.heading_sigma_rad)
    cols = np.column_stack([res.t_unix_s, lat, lon, h, res.enu_m, res.sigma_enu_m, q,
                            res.velocity_m_s, hd, sh])
    buf = io.StringIO()
    fmt = ["%.6f", "%.9f", "%.9f", "%.4f"] + ["%.4f"] * 6 + ["%.8f"] * 4 + ["%.4f"] * 3 + \
        ["%.3f", "%.3f"]
    np.savetxt(buf, cols, fmt=fmt, delimiter=",", header=TRAJECTORY_COLUMNS, comments="")
    return buf.getvalue().encode()


def trajectory_geojson(res: FuseResult, max_points: int = 5000) -> bytes:
    """trajectory.geojson: the fused track as a LineString [lon, lat, h] (decimated to at most
    ``max_points`` vertices) with the origin and time span as properties."""
    o = res.origin
    step = max(1, int(np.ceil(res.t_unix_s.size / max_points)))
    idx = np.unique(np.r_[np.arange(0, res.t_unix_s.size, step), res.t_unix_s.size - 1])
    lat, lon, h = pymap3d.enu2geodetic(res.enu_m[idx, 0], res.enu_m[idx, 1], res.enu_m[idx, 2],
                                       o["lat_deg"], o["lon_deg"], o["h_m"])
    coords = [[round(float(a), 9), round(float(b), 9), round(float(c), 3)]
              for a, b, c in zip(lon, lat, h, strict=True)]
    fc = {"type": "FeatureCollection", "features": [{
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": coords},
        "properties": {"name": "fused trajectory", "start_unix_s": float(res.t_unix_s[0]),
                       "stop_unix_s": float(res.t_unix_s[-1]), "enu_origin": o,
                       "heights": "ellipsoidal (WGS84)"}}]}
    return (json.dumps(fc) + "\n").encode()


_RESULT_ARRAYS = ("t_unix_s", "enu_m", "sigma_enu_m", "velocity_m_s", "world_from_device",
                  "heading_sigma_rad", "fix_t_unix_s", "fix_rejected")


def log_digest(project: Project) -> list:
    """What a fusion reads from the project: the bytes of every file in sensors/ and of
    calibration.toml (their SHA-256)."""
    files = sorted(p for p in project.sensors_dir.rglob("*") if p.is_file())
    cal = project.calibration_path
    return [tree_digest(files, project.sensors_dir), file_digest(cal) if cal.exists() else None]


def fuse_cached(project: Project, streams: dict[str, Any], options: FuseOptions,
                cache: StageCache | None, geotags: dict[str, Any] | None = None,
                headings: dict[str, Any] | None = None, stage: str = "fusion",
                positions: dict[str, Any] | None = None,
                inputs: list | None = None) -> FuseResult:
    """:func:`fuse_streams`, reused from ``cache`` (as ``stage``) when the project's logs, its
    calibration.toml (``inputs``: their :func:`log_digest`, computed here when not given), the
    geotags, headings and the options are unchanged."""
    cache = cache or StageCache(None)
    k = ""
    if cache.folder is not None:
        k = cache_key("fusion", *(inputs if inputs is not None else log_digest(project)),
                      options, geotags, headings, positions)
    hit = cache.get(stage, k)
    if hit is not None:
        with np.load(hit, allow_pickle=False) as z:
            arrays = {a: z[a] for a in _RESULT_ARRAYS}
            meta = json.loads(str(z["meta"]))
        return FuseResult(**arrays, origin=meta["origin"], report=meta["report"])
    res = fuse_streams(streams, options, geotags, headings, positions)
    if cache.folder is not None:
        buf = io.BytesIO()
        np.savez(buf, **{a: getattr(res, a) for a in _RESULT_ARRAYS},
                 meta=np.array(json.dumps({"origin": res.origin, "report": res.report})))
        with tempfile.TemporaryDirectory(prefix="fusemap-fuse-") as tmp:
            f = Path(tmp) / "fusion.npz"
            f.write_bytes(buf.getvalue())
            cache.put(stage, k, f)
    return res


def split_timings(report: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """report.json's content without wall-clock times (so that equal inputs give equal bytes)
    and the times, which go to timings.json."""
    def strip(d: Any, path: str, out: dict[str, Any]) -> Any:
        if not isinstance(d, dict):
            return d
        keep = {}
        for k, v in d.items():
            where = f"{path}.{k}" if path else k
            if k == "timings_s":
                out[where] = v
            else:
                keep[k] = strip(v, where, out)
        return keep

    times: dict[str, Any] = {}
    return strip(report, "", times), times


def write_report(project: Project, report: dict[str, Any]) -> None:
    """report.json (no wall-clock times) and timings.json, each atomically."""
    plain, times = split_timings(report)
    atomic_write(project.output("timings.json"),
                 (json.dumps(times, indent=2, default=_json_default) + "\n").encode())
    atomic_write(project.output("report.json"),
                 (json.dumps(plain, indent=2, default=_json_default) + "\n").encode())


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def run(project: Project, options: FuseOptions | None = None, *,
        force: bool = False) -> dict[str, Any]:
    """``fusemap fuse``: read, fuse, write; returns report.json's content (with the
    timings, which are written to timings.json)."""
    from pipeline.options import apply_section, read_options_file

    if options is None:
        sections = read_options_file(project.options_path)
        options = apply_section(FuseOptions(), sections.get("fuse"), project.options_path,
                                "fuse")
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
              "outputs": ["trajectory.csv", "trajectory.geojson", "report.json",
                          "timings.json", "report.html"]}
    times = {"fusion": "cached"} if "fusion" in cache.hits else report.get("timings_s", {})
    report["timings_s"] = {**times, "read_log": round(t_read, 4),
                           "total": round(time.perf_counter() - t0, 4)}
    atomic_write(project.output("trajectory.csv"), trajectory_csv(res))
    atomic_write(project.output("trajectory.geojson"), trajectory_geojson(res))
    write_report(project, report)
    write_html_report(project, report, views=False,
                      inputs=lambda: report_html.fusion_inputs(res, streams, options))
    return report


def write_html_report(project: Project, report: dict[str, Any], *, views: bool,
                      inputs: Callable[[], dict[str, Any]], **extra: Any) -> None:
    """report.html beside report.json; a page that cannot be made is a warning, never a
    failed run (it is a view of results already written)."""
    try:
        report_html.write_report_html(project.out_dir, report, views=views, **inputs(),
                                      **extra)
    except Exception as e:  # noqa: BLE001 - a convenience, like view.png
        log.warning("report.html not written: %s", e)
        report["outputs"] = [o for o in report["outputs"] if o != "report.html"]
