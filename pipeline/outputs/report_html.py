"""``report.html``: one self-contained page beside ``report.json`` for a person to read.

The page shows the fused trajectory in plan (east/north) over the GNSS fixes (the rejected ones
marked), the photo geotags and the SfM cameras; the height over time; the one-sigma uncertainty
along the track; per-sensor residuals; top and side views of ``cloud.ply``; and every value of
``report.json`` as nested tables, its warnings first.

Everything is inside the one file: plots are inline SVG (matplotlib, text as text, ids made
unique per plot), the cloud views PNG in data URIs, the style sheet in the head; no script, no
font, nothing from the network.  Equal inputs give equal bytes: no generation time, fixed SVG
hash salts, no SVG metadata, the input's own ordering.  Wall-clock timings (``timings_s``) are
left out unless asked for, as they differ between identical runs.

Inputs are plain dicts of arrays (ENU metres about ``report["enu_origin"]``, UTC unix seconds);
the functions of :mod:`pipeline.outputs.report_inputs` make them from what
:mod:`pipeline.stages.fuse` returns and reads.  The plots are
:mod:`pipeline.outputs.report_figures`.
"""

from __future__ import annotations

import html
import json
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.outputs.atomic import atomic_write
from pipeline.outputs.report import (
    control_row,
    fix_counts,
    fix_counts_row,
    fix_sources,
    focal_row,
    geotags_row,
    radial_row,
)
from pipeline.outputs.report_figures import (
    height_figure,
    plan_figure,
    rejected_mask,
    residual_figure,
    residual_stats,
    sigma_figures,
    utc_text,
    view_images,
)
from pipeline.outputs.report_inputs import (
    as_arrays,
    at_times,
    camera_residuals,
    cameras_from_geojson,
)
from pipeline.outputs.trajectory import read_trajectory_csv
from pipeline.project import Project

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

REPORT_NAME = "report.html"
#: lists longer than this fold away in the report tables
FOLD_LIST_ITEMS = 12


# --- the report's own values ---------------------------------------------------------------------

def _esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _scalar(v: Any) -> str:
    if v is None:
        return '<span class="null">null</span>'
    if isinstance(v, bool):
        return f'<span class="bool {"yes" if v else "no"}">{"true" if v else "false"}</span>'
    if isinstance(v, int | float | np.integer | np.floating):
        return f'<span class="num">{_esc(json.dumps(_plain(v)))}</span>'
    return f'<span class="str">{_esc(v)}</span>'


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def _is_scalar(v: Any) -> bool:
    return v is None or isinstance(v, str | bool | int | float)


def _value_html(v: Any) -> str:
    if isinstance(v, dict):
        if not v:
            return '<span class="null">{} (empty)</span>'
        rows = "".join(f"<tr><th>{_esc(k)}</th><td>{_value_html(x)}</td></tr>"
                       for k, x in v.items())
        return f'<table class="kv">{rows}</table>'
    if isinstance(v, list):
        if not v:
            return '<span class="null">[] (none)</span>'
        if all(_is_scalar(x) for x in v):
            body = ", ".join(_scalar(x) for x in v)
            if len(v) > FOLD_LIST_ITEMS:
                return (f"<details><summary>{len(v)} items</summary>"
                        f'<div class="list">{body}</div></details>')
            return f'<span class="list">[{body}]</span>'
        if all(isinstance(x, list) and x and all(_is_scalar(y) for y in x) for x in v):
            rows = "".join("<tr>" + "".join(f"<td>{_scalar(y)}</td>" for y in x) + "</tr>"
                           for x in v)
            return f'<table class="matrix">{rows}</table>'
        if all(isinstance(x, dict) for x in v):
            cols: list[str] = []
            for x in v:
                cols += [k for k in x if k not in cols]
            head = "".join(f"<th>{_esc(c)}</th>" for c in cols)
            rows = "".join("<tr>" + "".join(
                f"<td>{_value_html(x[c]) if c in x else ''}</td>" for c in cols) + "</tr>"
                for x in v)
            table = f'<table class="rows"><tr>{head}</tr>{rows}</table>'
            if len(v) > FOLD_LIST_ITEMS:
                return f"<details><summary>{len(v)} items</summary>{table}</details>"
            return table
        items = "".join(f"<li>{_value_html(x)}</li>" for x in v)
        return f'<ol class="mixed" start="0">{items}</ol>'
    return _scalar(v)


def _get(report: Mapping[str, Any], *path: str) -> Any:
    d: Any = report
    for p in path:
        if not isinstance(d, Mapping) or p not in d:
            return None
        d = d[p]
    return d


def _fusion_part(report: Mapping[str, Any]) -> Mapping[str, Any] | None:
    """The fusion's report.json part: the report itself (fuse) or its "log" (run)."""
    if "gnss_fixes_rejected_3d" in report:
        return report
    log_part = report.get("log")
    return log_part if isinstance(log_part, Mapping) else None


def _either(report: Mapping[str, Any], *path: str) -> Any:
    """A value at the top level, else under "log" (run reports nest the fusion's part)."""
    v = _get(report, *path)
    return _get(report, "log", *path) if v is None else v


def _warnings(report: Mapping[str, Any], gnss, notes: Sequence[str]) -> list[tuple[str, str]]:
    """[(severity, html)] for the warnings box, in a fixed order."""
    out: list[tuple[str, str]] = []
    for w in _get(report, "warnings") or []:
        out.append(("warn", _esc(w)))
    unreg = _get(report, "photos", "unregistered") or []
    if unreg:
        found = _get(report, "photos", "found")
        names = ", ".join(f"<code>{_esc(n)}</code>" for n in unreg)
        out.append(("bad", f"{len(unreg)} of {_esc(found)} photos not registered by SfM: "
                           f"{names}"))
    others = _get(report, "photos", "other_models") or []
    if others:
        out.append(("warn", f"SfM built {len(others)} other model(s) that were not used "
                            f"(photos in each: {_esc(', '.join(map(str, others)))})"))
    rows = _either(report, "rows_rejected") or {}
    if rows:
        items = "".join(f"<li><code>{_esc(k)}</code>: {_esc(v)} row(s)</li>"
                        for k, v in rows.items())
        total = sum(int(v) for v in rows.values() if isinstance(v, int | float))
        out.append(("warn", f"{total} log row(s) skipped when reading:<ul>{items}</ul>"))
    for f in _either(report, "files_skipped") or []:
        out.append(("warn", f"log file skipped: {_esc(f)}"))
    fusion = _fusion_part(report)
    n_rej, n_checked = fix_counts(fusion) if fusion is not None else (0, 0)
    if fusion is not None and n_rej:
        made_of = fix_sources(fusion)
        out.append(("warn", f"{n_rej} of {n_checked} "
                            f"{'position' if made_of else 'GNSS'} fixes rejected as outliers "
                            "by the fusion" + (f" ({_esc(made_of)})" if made_of else "")))
    elif gnss is not None and rejected_mask(gnss).any():
        out.append(("warn", f"{int(rejected_mask(gnss).sum())} GNSS fixes beyond the fusion's "
                            "outlier test against the fused track"))
    if _either(report, "converged") is False:
        out.append(("bad", "the fusion did not converge within its iteration limit"))
    src = _either(report, "heading", "source")
    if isinstance(src, str) and src.startswith("none"):
        out.append(("warn", f"heading: {_esc(src)}"))
    if _get(report, "georeference", "collinear_track") is True:
        out.append(("warn", "the cameras lie on a line: the rotation about it is weakly "
                            "determined"))
    for n in notes:
        out.append(("warn", _esc(n)))
    return out


def _summary(report: Mapping[str, Any], track, gnss) -> list[tuple[str, str]]:
    items: list[tuple[str, str]] = []
    o = _get(report, "enu_origin")
    if isinstance(o, Mapping) and {"lat_deg", "lon_deg", "h_m"} <= set(o):
        items.append(("ENU origin (WGS84)",
                      f"{o['lat_deg']:.8f}°, {o['lon_deg']:.8f}°, h {o['h_m']:.3f} m"))
    times = track["t"] if track is not None and track["t"].size else (
        gnss["t"] if gnss is not None and gnss["t"].size else None)
    if times is not None:
        items.append(("time span", f"{utc_text(float(times[0]))} + "
                                   f"{float(times[-1] - times[0]):.1f} s"))
    photos = _get(report, "photos")
    if isinstance(photos, Mapping) and "registered" in photos:
        items.append(("photos registered", f"{photos['registered']} of {photos.get('found')}"))
    items += [r for r in (focal_row(report), radial_row(report)) if r is not None]
    for label, path, fmt in (
            ("cloud points", ("points",), "{}"),
            ("camera position residual", ("georeference", "position_residual_rms_m"),
             "{:.3f} m RMS"),
            ("camera up residual", ("georeference", "up_residual_rms_deg"), "{:.3f}° RMS"),
            ("camera clock − log clock", ("time_offset_s",), "{:+.3f} s"),
            ("LAS CRS", ("las", "epsg"), "EPSG:{}")):
        v = _get(report, *path)
        if v is not None:
            items.append((label, fmt.format(v)))
    ctl = control_row(report)
    if ctl is not None:
        items.append(ctl)
    unused = _either(report, "rows_unused") or {}
    if unused:  # good rows left out by design (another GNSS provider's): not a warning
        items.append(("log rows not used", "; ".join(f"{k}: {v}" for k, v in unused.items())))
    n = _either(report, "sensors", "gnss_fixes")
    fusion = _fusion_part(report)
    if n is not None and fusion is not None:
        items.append(("GNSS fixes", str(n)))
        items.append(fix_counts_row(fusion))
        gt = geotags_row(fusion)
        if gt is not None:
            items.append(gt)
    if fusion is not None and fusion.get("status"):
        items.append(("fusion status", str(fusion["status"])))
    for label, path in (("rigid bodies", ("rigid_bodies",)), ("fuse mode", ("mode",))):
        v = _either(report, *path)
        if v is not None:
            items.append((label, str(v)))
    hd = _either(report, "heading")
    if isinstance(hd, Mapping) and "source" in hd:
        s = str(hd["source"])
        if not s.startswith("none") and isinstance(hd.get("sigma_deg"), int | float):
            s += f" (σ {hd['sigma_deg']:.2f}°)"
        items.append(("heading", s))
    conv = _either(report, "converged")
    if conv is not None:
        items.append(("fusion converged", "yes" if conv else "NO"))
    return items


def _without_timings(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _without_timings(x) for k, x in v.items() if k != "timings_s"}
    if isinstance(v, list):
        return [_without_timings(x) for x in v]
    return v


# --- the page ------------------------------------------------------------------------------------

_CSS = """
:root { --ink: #1d2430; --muted: #5b6574; --line: #d9dee5; --band: #f5f7fa;
  --accent: #1f5fa8; }
* { box-sizing: border-box; }
body { margin: 0; color: var(--ink); background: #eef1f5;
  font: 15px/1.45 system-ui, -apple-system, "Segoe UI", "DejaVu Sans", "Liberation Sans",
  Arial, sans-serif; }
main { max-width: 1120px; margin: 0 auto; padding: 24px 28px 60px; background: #fff;
  min-height: 100vh; box-shadow: 0 0 0 1px var(--line); }
header h1 { margin: 0 0 4px; font-size: 26px; letter-spacing: 0.01em; }
header p { margin: 0; color: var(--muted); }
nav { margin: 14px 0 6px; padding: 8px 0; border-top: 1px solid var(--line);
  border-bottom: 1px solid var(--line); font-size: 14px; }
nav a { color: var(--accent); text-decoration: none; margin-right: 16px; white-space: nowrap; }
h2 { margin: 34px 0 8px; font-size: 20px; padding-bottom: 4px;
  border-bottom: 2px solid var(--accent); }
h3 { margin: 20px 0 6px; font-size: 16px; }
p.caption, .note { color: var(--muted); font-size: 13.5px; margin: 4px 0 10px; }
.alerts { margin: 18px 0; border: 1px solid #f0b35a; border-left: 6px solid #d97706;
  background: #fff8eb; padding: 10px 16px; border-radius: 4px; }
.alerts h2 { margin: 0 0 6px; border: none; font-size: 18px; color: #8a4b00; }
.alerts ul { margin: 4px 0; padding-left: 20px; }
.alerts li { margin: 3px 0; }
.alerts li.bad { color: #a11a1a; font-weight: 600; }
.alerts.ok { border-color: #9fd3a8; border-left-color: #2f9e44; background: #f0faf2; }
.alerts.ok h2 { color: #22693a; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(240px, 1fr));
  gap: 10px; margin: 12px 0; }
.card { background: var(--band); border: 1px solid var(--line); border-radius: 6px;
  padding: 8px 12px; }
.card .k { color: var(--muted); font-size: 12px; text-transform: uppercase;
  letter-spacing: 0.04em; }
.card .v { font-size: 16px; font-weight: 600; font-variant-numeric: tabular-nums; }
svg.plot { display: block; width: 100%; height: auto; margin: 6px 0; }
svg.plot * { stroke-linejoin: round; stroke-linecap: butt; }
img.view { display: block; max-width: 100%; height: auto; border: 1px solid var(--line); }
table { border-collapse: collapse; font-size: 13.5px; }
th, td { text-align: left; vertical-align: top; padding: 3px 8px;
  border-bottom: 1px solid var(--line); }
table.kv { width: 100%; }
table.kv > tbody > tr > th, table.kv > tr > th { width: 15em; color: #2c3645;
  font-weight: 600; background: var(--band); }
table.kv table.kv > tbody > tr > th, table.kv table.kv > tr > th { width: 13em;
  background: #fbfcfd; }
table.rows th, table.stats th { background: var(--band); }
table.stats td.n, table.stats th.n { text-align: right; font-variant-numeric: tabular-nums; }
table.matrix td { border: none; padding: 0 10px 0 0; }
.num { font-family: "DejaVu Sans Mono", "Liberation Mono", Menlo, Consolas, monospace;
  font-size: 12.5px; }
.null { color: #8a93a0; font-style: italic; }
.bool.yes { color: #22693a; font-weight: 600; }
.bool.no { color: #a11a1a; font-weight: 600; }
code { font-family: "DejaVu Sans Mono", "Liberation Mono", Menlo, Consolas, monospace;
  font-size: 12.5px; background: var(--band); padding: 0 3px; border-radius: 3px; }
details { margin: 6px 0; }
summary { cursor: pointer; color: var(--accent); }
pre.json { background: var(--band); border: 1px solid var(--line); padding: 10px;
  font-size: 12px; overflow-x: auto; max-height: 40em; }
.legend span { display: inline-block; margin-right: 14px; }
"""


def _section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{anchor}"><h2>{_esc(title)}</h2>\n{body}</section>\n'


def _stats_table(rows: list[list[str]]) -> str:
    head = ["sensor", "axis", "unit", "n", "mean", "RMS", "max |r|", "rejected"]
    num = {3, 4, 5, 6, 7}
    h = "".join(f'<th class="n">{c}</th>' if i in num else f"<th>{c}</th>"
                for i, c in enumerate(head))
    body = "".join("<tr>" + "".join(
        f'<td class="n">{_esc(c)}</td>' if i in num else f"<td>{_esc(c)}</td>"
        for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f'<table class="stats"><tr>{h}</tr>{body}</table>\n'


def _cameras_table(cameras, geotags, t0: float | None) -> str:
    tags = {} if geotags is None else dict(zip(geotags["names"], geotags["enu"], strict=True))
    head = ["image", "time (s)", "east (m)", "north (m)", "up (m)", "σE", "σN", "σU",
            "geotag offset E/N (m)"]
    rows = []
    for k, name in enumerate(cameras["names"]):
        t = cameras["t"][k]
        c = cameras["enu"][k]
        s = cameras["sigma"][k] if cameras.get("sigma") is not None else np.full(3, np.nan)
        g = tags.get(name)
        off = "" if g is None else f"{g[0] - c[0]:+.2f} / {g[1] - c[1]:+.2f}"
        ts = "" if not np.isfinite(t) else (f"{t - t0:.2f}" if t0 is not None else f"{t:.2f}")
        rows.append([str(name), ts, f"{c[0]:.3f}", f"{c[1]:.3f}", f"{c[2]:.3f}",
                     f"{s[0]:.3f}", f"{s[1]:.3f}", f"{s[2]:.3f}", off])
    h = "".join(f"<th>{_esc(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" if i == 0 else
                                    f'<td class="num">{_esc(c)}</td>' for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return (f"<details><summary>{len(rows)} cameras: positions (ENU), one sigma and geotag "
            f'offsets</summary><table class="rows">'
            f"<tr>{h}</tr>{body}</table></details>\n")


def _rejected_table(gnss, track, t0: float) -> str:
    rej = rejected_mask(gnss)
    if not rej.any():
        return ""
    t = gnss["t"][rej]
    g = gnss["enu"][rej]
    x = None if track is None else at_times(track, t)[0]
    rows = []
    for k in range(t.size):
        d = "" if x is None else f"{np.linalg.norm(g[k] - x[k]):.2f}"
        rows.append([f"{t[k] - t0:.2f}", utc_text(float(t[k])), f"{g[k, 0]:.2f}", f"{g[k, 1]:.2f}",
                     f"{g[k, 2]:.2f}", d])
    head = ["time (s)", "UTC", "east (m)", "north (m)", "up (m)", "3-D distance to track (m)"]
    h = "".join(f"<th>{c}</th>" for c in head)
    body = "".join("<tr>" + "".join(f'<td class="num">{_esc(c)}</td>' for c in r) + "</tr>"
                   for r in rows)
    return (f"<details><summary>{len(rows)} rejected GNSS fixes</summary>"
            f'<table class="rows"><tr>{h}</tr>{body}</table></details>\n')


def _guarded(what: str, notes: list[str], fn, *args: Any) -> Any:
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - a plot is a convenience, never fatal
        log.warning("report.html: %s not drawn: %s", what, e)
        notes.append(f"{what} not drawn: {type(e).__name__}: {e}")
        return None


def render_report_html(out_dir: Path | str, report: Mapping[str, Any], *,
                       track: Mapping[str, Any] | None = None,
                       gnss: Mapping[str, Any] | None = None,
                       geotags: Mapping[str, Any] | None = None,
                       residuals: Mapping[str, Mapping[str, Any]] | None = None,
                       views: bool = True, timings: bool = False) -> str:
    """The page as text (see :func:`write_report_html`)."""
    out_dir = Path(out_dir)
    notes: list[str] = []
    origin = _get(report, "enu_origin")
    trk = as_arrays(track, "t", "enu", "sigma")
    csv = out_dir / "trajectory.csv"
    if trk is None and csv.exists():
        trk = _guarded("trajectory.csv", notes, read_trajectory_csv, csv)
    gn = as_arrays(gnss, "t", "enu", "sigma")
    tags = as_arrays(geotags, "enu", "t")
    cams = _guarded("cameras.geojson", notes, cameras_from_geojson, out_dir, origin)
    res: dict[str, Mapping[str, Any]] = dict(residuals or {})
    if trk is not None and cams is not None and "SfM cameras − fused track" not in res:
        cr = _guarded("camera residuals", notes, camera_residuals, cams, trk)
        if cr is not None:
            res["SfM cameras − fused track"] = cr

    starts = [float(d["t"][0]) for d in (trk, gn) if d is not None and len(d["t"])]
    stops = [float(d["t"][-1]) for d in (trk, gn) if d is not None and len(d["t"])]
    if not starts and cams is not None and np.isfinite(cams["t"]).any():
        starts, stops = [float(np.nanmin(cams["t"]))], [float(np.nanmax(cams["t"]))]
    t0 = min(starts) if starts else None
    span = (t0, max(stops)) if t0 is not None else (0.0, 0.0)

    parts: list[str] = []
    nav: list[tuple[str, str]] = []

    def add(anchor: str, title: str, body: str) -> None:
        nav.append((anchor, title))
        parts.append(_section(anchor, title, body))

    plan = _guarded("plan view", notes, plan_figure, trk, gn, tags, cams)
    if plan:
        legend = ("Fused trajectory (blue, start ○, end ■) over the GNSS fixes (grey; rejected "
                  "ones red ×), SfM camera centres (orange ■) and photo geotags (green △, dotted "
                  "to their camera). East and north in metres about the ENU origin; equal scale.")
        body = f'<p class="caption">{legend}</p>\n{plan}'
        if gn is not None:
            body += _rejected_table(gn, trk, t0 or 0.0)
        if cams is not None:
            body += _cameras_table(cams, tags, t0)
        add("trajectory", "Trajectory (plan view)", body)
    if t0 is not None:
        hfig = _guarded("height plot", notes, height_figure, trk, gn, tags, cams, t0, span)
        if hfig:
            add("height", "Height over time",
                '<p class="caption">Up (ellipsoidal height minus the origin\'s) of the fused '
                "track with its one-sigma band, the GNSS fixes, cameras and geotags at their "
                f"times (log clock).</p>\n{hfig}")
        sig = _guarded("uncertainty plots", notes, sigma_figures, trk, gn, t0) or []
        if sig:
            add("uncertainty", "Uncertainty along the track",
                '<p class="caption">One-sigma position uncertainty of the fused track per axis '
                "over time (the GNSS fixes' own reported sigma in grey), and the horizontal "
                "one sigma in plan.</p>\n" + "".join(sig))
        if res:
            rfig = _guarded("residual plots", notes, residual_figure, res, t0)
            stats = _guarded("residual statistics", notes, residual_stats, res)
            body = ('<p class="caption">Measurement minus the fused estimate, per sensor and '
                    "axis. The y range is robust; values beyond it are drawn at the edge (▲ ▼). "
                    "Rejected GNSS fixes are marked by red lines and left out of the "
                    "statistics.</p>\n")
            body += (rfig or "") + (_stats_table(stats) if stats else "")
            add("residuals", "Residuals", body)
    if views and (out_dir / "cloud.ply").exists():
        imgs, vnotes = view_images(out_dir)
        notes.extend(vnotes)
        if imgs:
            body = "".join(f"<h3>{_esc(name)}</h3><p class=\"caption\">{_esc(cap)} "
                           "Cloud points in their colours, cameras as red frusta joined in time "
                           f"order.</p>\n{h}" for name, cap, h in imgs)
            add("cloud", "Point cloud", body)
        else:
            add("cloud", "Point cloud",
                '<p class="note">The cloud views could not be rendered (see the warnings).</p>')

    shown = _plain(report) if timings else _without_timings(_plain(report))
    tables = _value_html(shown)
    raw = html.escape(json.dumps(shown, indent=2, allow_nan=True, default=str))
    note = "" if timings else ('<p class="note">Wall-clock timings (<code>timings_s</code>) '
                               "are not shown, so that identical runs give identical pages.</p>")
    add("report", "report.json",
        f"{note}{tables}\n<details><summary>raw JSON</summary>"
        f'<pre class="json">{raw}</pre></details>\n')

    alerts = _warnings(report, gn, notes)
    if alerts:
        items = "".join(f'<li class="{s}">{h}</li>' for s, h in alerts)
        alert_html = (f'<div class="alerts" id="warnings"><h2>Warnings ({len(alerts)})</h2>'
                      f"<ul>{items}</ul></div>\n")
    else:
        alert_html = '<div class="alerts ok" id="warnings"><h2>No warnings</h2></div>\n'
    cards = "".join(f'<div class="card"><div class="k">{_esc(k)}</div>'
                    f'<div class="v">{_esc(v)}</div></div>' for k, v in _summary(report, trk, gn))
    kind = "photos to point cloud (fusemap run)" if "photos" in report else \
        "phone log to trajectory (fusemap fuse)"
    nav_html = "".join(f'<a href="#{a}">{_esc(t)}</a>' for a, t in
                       [("warnings", "Warnings"), *nav])
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            "<title>fusemap report</title>\n"
            f"<style>{_CSS}</style>\n</head>\n<body>\n<main>\n"
            f"<header><h1>fusemap report</h1><p>{_esc(kind)}; positions in metres east, north, "
            "up about the ENU origin; times UTC.</p></header>\n"
            f"<nav>{nav_html}</nav>\n{alert_html}"
            f'<div class="cards">{cards}</div>\n' + "".join(parts)
            + "</main>\n</body>\n</html>\n")


def write_report_html(out_dir: Path, report: dict, *, track: dict | None = None,
                      gnss: dict | None = None, geotags: dict | None = None,
                      residuals: dict | None = None, views: bool = True,
                      timings: bool = False) -> Path:
    """Write ``OUT/report.html`` (atomically) and return its path.

    Args:
        out_dir: the output folder (``cloud.ply``, ``cameras.geojson``, ``trajectory.csv`` are
            read from it when present).
        report: report.json's content.
        track: ``{"t": (n,) unix s, "enu": (n, 3) m, "sigma": (n, 3) m}``, the fused
            trajectory; None reads ``OUT/trajectory.csv`` if there is one.
        gnss: ``{"t": (k,), "enu": (k, 3), "sigma": (k, 3) or None, "rejected": (k,) bool or
            None}``, the GNSS fixes in the same ENU frame.
        geotags: ``{"names": [...], "enu": (p, 3), "t": (p,) optional}``, photo geotags in ENU.
        residuals: ``{sensor: {"t": (m,), "r": (m,) or (m, k), "unit": str, "labels": [...]
            optional, "rejected": (m,) bool optional}}``.  The cameras' residual against the
            track is added when both are known.
        views: render top and side views of ``OUT/cloud.ply`` (a failure becomes a warning).
        timings: also show the report's wall-clock ``timings_s``.
    """
    out_dir = Path(out_dir)
    page = render_report_html(out_dir, report, track=track, gnss=gnss, geotags=geotags,
                              residuals=residuals, views=views, timings=timings)
    path = out_dir / REPORT_NAME
    atomic_write(path, page.encode("utf-8"))
    return path


def write_html_report(project: Project, report: dict[str, Any], *, views: bool,
                      inputs: Callable[[], dict[str, Any]], **extra: Any) -> None:
    """report.html beside report.json (:func:`write_report_html`, with ``inputs()`` and
    ``extra`` as its arguments); a page that cannot be made is a warning, never a failed run
    (it is a view of results already written), and leaves report.html out of
    ``report["outputs"]``."""
    try:
        write_report_html(project.out_dir, report, views=views, **inputs(), **extra)
    except Exception as e:  # noqa: BLE001 - a convenience, like view.png
        log.warning("report.html not written: %s", e)
        report["outputs"] = [o for o in report["outputs"] if o != REPORT_NAME]
