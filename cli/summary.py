"""The commands' closing summaries on the terminal: every count is report.json's (the report
the command returned), never a second computation."""

from __future__ import annotations

import argparse
import json
from typing import Any

from rich.console import Console
from rich.table import Table

from pipeline.outputs.report import (
    control_row,
    fix_counts_row,
    focal_row,
    geotags_row,
    radial_row,
)


def print_fuse_summary(args: argparse.Namespace, report: dict, project: Any) -> None:
    o = report["enu_origin"]
    h = report["heading"]
    sig = report.get("sigma_median_m")
    rows = [
        ("rigid bodies", f"{report['rigid_bodies']} ({report['mode']} mode), converged: "
                         f"{report['converged']}"),
        ("sensors used", ", ".join(f"{k} {v}" for k, v in report["sensors"].items())),
        ("rows rejected", rejected_rows(report)),
        *unused_rows(report),
        fix_counts_row(report),
        ("status", str(report.get("status", "ok" if report["converged"] else "not converged"))),
        ("accuracy (median 1 sigma)", "n/a" if sig is None else
         f"E {sig[0]:.2f} m, N {sig[1]:.2f} m, U {sig[2]:.2f} m" + widened(report)),
        ("heading", h["source"] + (f" (sigma {h['sigma_deg']:.1f} deg)"
                                   if h.get("sigma_deg") else "")),
        ("ENU origin", f"{o['lat_deg']:.7f}, {o['lon_deg']:.7f}, h {o['h_m']:.2f} m "
                       "(ellipsoidal)"),
        ("cached stages reused", ", ".join(report.get("cache", {}).get("reused", [])) or "none"),
        ("time", f"{report['timings_s']['total']:.2f} s"),
    ]
    if report.get("imu_biases"):
        b = report["imu_biases"]
        rows.insert(4, ("IMU biases (end)", "accel " + " ".join(
            f"{x:+.3f}" for x in b["accelerometer"]["end_m_s2"]) + " m/s^2, gyro " + " ".join(
            f"{x:+.3f}" for x in b["gyroscope"]["end_deg_s"]) + " deg/s"))
    rows.insert(0, ("warnings", str(len(report.get("warnings", [])))))
    if not args.quiet and not args.log_json:
        for w in report.get("warnings", []):
            print(f"warning: {w}")
    print_table(args, "fusemap fuse", rows, [str(project.output(n)) for n in report["outputs"]])


def widened(report: dict) -> str:
    """The accuracy line's note when the sigma was widened for fixes correlated in time
    (report.json ``gnss_fix_residuals.sigma_factor``), else ""."""
    f = (report.get("gnss_fix_residuals") or {}).get("sigma_factor") or [1.0, 1.0, 1.0]
    if max(f) <= 1.0:
        return ""
    lag1 = report["gnss_fix_residuals"].get("lag1_autocorrelation") or []
    return (" (widened: the fixes' errors are correlated in time, lag-1 "
            + "/".join(f"{r:.2f}" for r in lag1) + ")")


def print_table(args: argparse.Namespace, title: str, rows: list[tuple[str, str]],
             outputs: list[str]) -> None:
    """The closing summary: a table (one JSON line with --log-json), then where the outputs
    are (full paths, one per line)."""
    if args.quiet:
        return
    if args.log_json:
        print(json.dumps({"summary": title, **dict(rows), "outputs": outputs}))
        return
    table = Table(title=title, show_header=False, title_justify="left", box=None,
                  padding=(0, 2))
    table.add_column(style="bold")
    table.add_column()
    for k, v in rows:
        table.add_row(k, v)
    console = Console(width=max(100, Console().width), highlight=False)
    with console.capture() as cap:
        console.print(table)
    print("\n".join(line.rstrip() for line in cap.get().splitlines()))
    print("wrote:")
    for o in outputs:
        print(f"  {o}")


def rejected_rows(part: dict, key: str = "rows_rejected") -> str:
    """The count of the log rows skipped (``rows_rejected``: bad rows; ``rows_unused``: good
    rows left out by design), with each reason's count."""
    rej = part.get(key, {}) or {}
    n = sum(int(v) for v in rej.values())
    if not n:
        return "0"
    return f"{n} (" + ", ".join(f"{k} {v}" for k, v in sorted(rej.items()) if v) + ")"


def unused_rows(part: dict) -> list[tuple[str, str]]:
    """The summary's row for good log rows left out by design (none when there are none)."""
    return [("rows not used", rejected_rows(part, "rows_unused"))] \
        if part.get("rows_unused") else []


def points_row(rep: dict) -> str:
    """The cloud's point count: dense (with its density per m^2 of ground) or sparse."""
    d = rep.get("dense") or {}
    if d.get("points"):
        return (f"{rep['points']} dense, {d['density']['per_m2_occupied']:.0f} per m^2 "
                f"(sparse: {rep.get('sparse_points', 0)})")
    return f"{rep['points']} sparse" if "sparse_points" in rep else str(rep["points"])


def print_run_summary(args: argparse.Namespace, rep: dict, project: Any) -> None:
    g = rep["georeference"]
    ph = rep["photos"]
    lg = rep.get("log")
    rows = [
        ("images registered", f"{ph['registered']} of {ph['found']}"
                              + (f" ({ph['heic']} HEIC)" if ph.get("heic") else "")
                              + f" ({ph['matching']} matching)"
                              + (f"; other models: {ph['other_models']}"
                                 if ph["other_models"] else "")),
        *[r for r in [focal_row(rep), radial_row(rep)] if r is not None],
        ("points", points_row(rep)),
        ("sensors used", "photos only (geotags + orientation)" if lg is None else
         ", ".join(f"{k} {v}" for k, v in lg["sensors"].items())),
        ("rows rejected", "n/a" if lg is None else rejected_rows(lg)),
        *(unused_rows(lg) if lg is not None else []),
    ]
    if lg is not None:
        rows += [r for r in [geotags_row(lg)] if r is not None]
        rows += [fix_counts_row(lg),
                 ("fusion status", str(lg.get("status", "ok" if lg.get("converged", True)
                                                 else "not converged")))]
    rows += [
        ("georeferenced with", g["priors"]["positions"]),
        *[r for r in [control_row(rep)] if r is not None],
        ("levelled with", g["priors"]["up"]),
        ("heading from", g["priors"].get("heading", "the camera positions' layout" + (
            "" if lg is None else " and the log"))),
        ("camera residual", f"{g['position_residual_rms_m']:.2f} m RMS"
         if g.get("position_residual_rms_m") is not None else "n/a (no camera positions)"),
    ]
    if rep["time_offset_s"] is not None:
        rows.append(("camera clock - log clock", f"{rep['time_offset_s']:+.3f} s "
                                                 f"({rep['time_offset_method']})"))
    rows += [
        ("camera_from_device", rep["camera_from_device_method"]),
        ("warnings", str(len(rep["warnings"]))),
        ("cached stages reused", ", ".join(rep.get("cache", {}).get("reused", [])) or "none"),
        ("time", f"SfM {rep['timings_s']['sfm']:.1f} s, total "
                 f"{rep['timings_s']['total']:.1f} s"),
    ]
    if not args.quiet and not args.log_json:
        for w in rep["warnings"][:10]:
            print(f"warning: {w}")
        if len(rep["warnings"]) > 10:
            print(f"... {len(rep['warnings']) - 10} more warnings in report.json")
    print_table(args, "fusemap run", rows, [str(project.output(n)) for n in rep["outputs"]])


def print_mesh_summary(args: argparse.Namespace, res: Any, outputs: list[str]) -> None:
    """``fusemap mesh``'s closing table (a :class:`pipeline.stages.mesh.MeshResult`)."""
    s = res.summary()
    if args.log_json and not args.quiet:
        print(json.dumps({"summary": "fusemap mesh", **s, "outputs": outputs}))
        return
    print_table(args, "fusemap mesh", [
        ("mesh", f"{s['vertices']:,} vertices, {s['triangles']:,} triangles, "
                 f"{s['area_m2']:,.1f} m^2"),
        ("from", f"{s['cloud_points']:,} cloud points (Poisson octree depth "
                 f"{s['octree_depth']}; {s['trimmed_vertices']:,} vertices away from every "
                 "point trimmed)"),
        ("time", f"{s['seconds']:.1f} s"),
        *(("warning", w) for w in s["warnings"])], outputs)
