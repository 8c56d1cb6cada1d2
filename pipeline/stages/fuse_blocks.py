"""The per-axis mixture blocks engine driver (``blocks`` and ``paper`` modes, and the logs the
inertial chain cannot fuse): build the rigid-body graph from what the log has, solve it, drop
the fixes a first solve shows to be outliers, and resolve the heading from motion (profiled
over the whole log) or from the given headings.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from fusion_core import (
    AngularRate,
    Engine,
    GraphOptions,
    Headings,
    PositionFixes,
    RigidBodyGraph,
    SolveOptions,
    SpecificForce,
    VelocityFixes,
)
from fusion_core.motion import TOO_LITTLE_MOTION, MotionHeadingOptions, motion_headings
from fusion_core.rotation import wrap_angle
from fusion_core.summarise import (
    covered,
    jerk_psd_from_data,
    node_times,
    preintegrate,
    summarise_accel,
    summarise_gyro,
    zero_velocity,
)
from pipeline.progress import progress
from pipeline.stages.fix_check import fix_agreement, widen_for_correlation
from pipeline.stages.fuse_types import (
    MAX_INERTIAL_GNSS_SIGMA_M,
    FuseOptions,
    FuseResult,
    FusionEngine,
    FusionMode,
    FusionStatus,
    imu_covers,
)
from pipeline.stages.steps import detect_steps, step_velocities

__all__ = ["fuse_blocks", "refine_heading", "screen_fixes", "walking_velocities"]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: a solve: (extra constant nodes, the IMU streams or None for the full-rate ones) to the
#: graph, its engine and the engine's solve report
Solve = Callable[[list, "list | None"], tuple[RigidBodyGraph, Engine, Any]]


def fuse_blocks(fixes: PositionFixes, accel: SpecificForce | None, gyro: AngularRate | None,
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

    if options.mode == FusionMode.PAPER:
        imu: list = [s for s in (accel, gyro) if s is not None]
    else:
        imu, heading_accel = summarised(options.rate_hz)
    t_prep = time.perf_counter() - t_start

    used = {"fixes": fixes}
    refine = (headings is None and options.heading_from_motion
              and options.mode != FusionMode.PAPER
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
        used["fixes"], n_rejected_3d = screen_fixes(fixes, graph, engine,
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
    final: list = []  # the heading constant nodes of the final solve
    if headings is not None:
        log.info("fusion: final solve with the heading from %s", headings_source)
        plan["solves"] = plan["done"] + 1
        final = [headings]
        graph, engine, rep = solve(final)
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
                heading_part["source"] = "none: " + str(heading_part.pop(
                    "why", TOO_LITTLE_MOTION))
                break
            if refine:
                log.info("fusion: profiling the heading from motion")
                hd, prof = refine_heading(hd, float(np.radians(summ["sigma_deg"])),
                                          coarse or [], solve, solves)
                heading_part.update(prof)
            log.info("fusion: final solve with the heading")
            final = [hd]
            graph, engine, rep = solve(final)
            solves.append(rep)
            full_rate = True
    if refine and not full_rate:
        # no heading found: the answer is the full-rate graph without one (the solves so far
        # ran on the coarser profiling graph)
        graph, engine, rep = solve([])
        solves.append(rep)
    steps_part: dict[str, Any] = {"used": False}
    if options.steps and accel is not None and options.mode != FusionMode.PAPER:
        pdr, steps_part = walking_velocities(accel, graph, engine, options,
                                             float(np.median(fixes_h.sigma_m[:, :2])))
        if pdr.t_s.size:
            log.info("fusion: final solve with %d walking velocities", pdr.t_s.size)
            plan["solves"] += 1
            graph, engine, rep = solve([*final, pdr])
            solves.append(rep)
    progress("fusion sweeps", plan["solves"] * it_max, plan["solves"] * it_max, "sweeps")
    x, sx = engine.position()
    v, _ = engine.velocity()
    Rwd = engine.world_from_device()
    total = time.perf_counter() - t_start
    why = ("" if options.mode != FusionMode.DEFAULT else
           ": the log lacks an IMU the inertial chain can use" if accel is None or gyro is None
           or not imu_covers(accel, gyro, fixes) else
           f": the fixes (median sigma {float(np.median(fixes.sigma_m[:, :2])):.0f} m) are too "
           "poor to bound an inertial chain")
    report = {
        "enu_origin": origin,
        "mode": options.mode,
        "engine": f"{FusionEngine.BLOCKS}{why}",
        "jerk_psd": round(float(jerk_psd), 6),
        "rigid_bodies": graph.n_nodes,
        "sensors": {k: int(v) for k, v in {
            "gnss_fixes": fixes.t_s.size,
            "accelerometer_samples": 0 if accel is None else accel.t_s.size,
            "gyroscope_samples": 0 if gyro is None else gyro.t_s.size}.items()},
        "constant_nodes": graph.sensors(),
        "gnss_fixes_rejected_3d": int(n_rejected_3d),
        "iterations": [r.iterations for r in solves],
        "converged": bool(all(r.converged for r in solves)),
        "heading": heading_part,
        "steps": steps_part,
        "timings_s": {"prepare": round(t_prep, 4),
                      "solves": [round(r.seconds, 4) for r in solves],
                      "total": round(total, 4)},
        "options": asdict(options),
    }
    rejected = np.zeros(fixes.t_s.size, dtype=bool)
    if n_rejected_3d:
        rejected = ~np.isin(fixes.t_s, used["fixes"].t_s)
    check = fix_agreement(fixes, graph.t_s, x, sx, rejected)
    sx = widen_for_correlation(sx, check, fixes.sigma_m)  # fixes correlated in time
    report["sigma_median_m"] = np.median(sx, axis=0).round(4).tolist()
    report["gnss_fix_residuals"] = check.summary
    report["warnings"] = check.warnings
    report["track_agrees_with_fixes"] = check.agrees
    return FuseResult(graph.t_s + t0, x, sx, v, Rwd, engine.heading_sigma(), origin, report,
                      fixes.t_s + t0, rejected, fix_enu_m=fixes.enu_m,
                      fix_sigma_m=fixes.sigma_m, fix_residual_m=check.residual_m,
                      engine=FusionEngine.BLOCKS, status=FusionStatus.of_report(report))



def walking_velocities(accel: SpecificForce, graph: RigidBodyGraph, engine: Engine,
                       options: FuseOptions, fix_sigma_m: float
                       ) -> tuple[VelocityFixes, dict[str, Any]]:
    """Pedestrian dead reckoning (:mod:`pipeline.stages.steps`): the steps in the
    accelerometer and, where the solve's heading is known, the walking velocities they give
    along the fused orientation (``[fuse] step_length_m``); and the report part (``steps``).
    Only where the fixes (median horizontal sigma ``fix_sigma_m``) are too poor to bound the
    track (above ``MAX_INERTIAL_GNSS_SIGMA_M``): with good fixes the step model's own errors
    cost more than it adds."""
    steps = detect_steps(accel.t_s, accel.f_m_s2)
    pdr = step_velocities(steps, graph.t_s, engine.world_from_device(), engine.heading_sigma(),
                          options.step_length_m)
    part: dict[str, Any] = {
        "used": False, "detected": steps.count,
        "walking_s": round(float(np.sum(np.diff(steps.walking, axis=1))), 2),
        "rate_hz": round(steps.rate_hz, 3), "step_length_m": options.step_length_m,
        "velocity_constant_nodes": 0}
    if fix_sigma_m <= MAX_INERTIAL_GNSS_SIGMA_M:
        if steps.count:
            part["why_unused"] = (f"the fixes (median sigma {fix_sigma_m:.1f} m) bound the "
                                  "track")
        return VelocityFixes(np.zeros(0), np.zeros((0, 3)), np.ones(3)), part
    if steps.count and not pdr.t_s.size:
        part["why_unused"] = "the heading is unknown (or the phone's forward axis vertical)"
    part.update(used=bool(pdr.t_s.size), velocity_constant_nodes=int(pdr.t_s.size))
    return pdr, part


def screen_fixes(fixes: PositionFixes, graph: RigidBodyGraph, engine: Engine,
                 chi2: float) -> tuple[PositionFixes, int]:
    """Drop the fixes whose whole 3-D residual against a first solve is beyond ``chi2``
    (sum over axes of r^2 / (sigma_fix^2 + sigma_fused^2)).  The engine's mixtures judge each
    axis alone, so a fix that is far off horizontally would still count vertically; a GNSS
    outlier is one event in all three coordinates."""
    x, sx = engine.position()
    node = graph.attach(fixes.t_s)
    d2 = np.sum((fixes.enu_m - x[node]) ** 2 / (fixes.sigma_m**2 + sx[node] ** 2), axis=1)
    keep = d2 <= chi2
    if keep.all() or keep.sum() < 3:
        return fixes, 0
    return (PositionFixes(fixes.t_s[keep], fixes.enu_m[keep], fixes.sigma_m[keep],
                          fixes.outlier_prob), int((~keep).sum()))


def refine_heading(hd: Headings, sigma_rad: float, coarse: list, solve: Solve, solves: list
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

