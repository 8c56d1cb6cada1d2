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
the functions :func:`track_from_fused`, :func:`gnss_from_streams`, :func:`residuals_from_fused`,
:func:`geotags_from_photos` and :func:`fusion_inputs` make them from what
:mod:`pipeline.stages.fuse` returns and reads.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import html
import io
import json
import logging
import math
import re
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray

from pipeline.project import atomic_write

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

REPORT_NAME = "report.html"
#: vertices per plotted track line in plan (longer tracks are thinned)
MAX_LINE_POINTS = 1500
#: points per time series (longer ones are thinned keeping each bin's extremes)
MAX_SERIES_POINTS = 800
#: segments of the track coloured by its uncertainty
MAX_COLOURED_SEGMENTS = 300
#: cloud views: pixels (width, height)
VIEW_SIZES = {"top": (960, 720), "side": (960, 420)}
#: a view PNG larger than this is embedded as JPEG instead
MAX_VIEW_PNG_BYTES = 250_000
#: residual plots: the y range covers this many robust sigmas (beyond: drawn at the edge)
RESIDUAL_RANGE_SIGMAS = 6.0
#: a GNSS fix whose up sigma is this or more has no height (the fusion gives those 1e4 m)
NO_HEIGHT_SIGMA_M = 1e3
#: lists longer than this fold away in the report tables
FOLD_LIST_ITEMS = 12

TRACK_COLOUR = "#1f5fa8"
GNSS_COLOUR = "#6b6b6b"
REJECTED_COLOUR = "#d62728"
CAMERA_COLOUR = "#f28e2b"
GEOTAG_COLOUR = "#2ca02c"
AXIS_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")

_RC = {
    "svg.fonttype": "none",
    "font.family": "sans-serif",
    "font.sans-serif": ["DejaVu Sans", "Liberation Sans", "Arial", "Helvetica"],
    "font.size": 9.0,
    "axes.titlesize": 10.0,
    "axes.titleweight": "bold",
    "axes.titlelocation": "left",
    "axes.labelsize": 9.0,
    "axes.grid": True,
    "axes.axisbelow": True,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "grid.color": "#dddddd",
    "grid.linewidth": 0.6,
    "legend.fontsize": 8.0,
    "legend.framealpha": 0.92,
    "legend.edgecolor": "#cccccc",
    "image.interpolation": "none",
    "path.simplify": True,
}


# --- inputs from the pipeline's objects ----------------------------------------------------------

def track_from_fused(fused: Any) -> dict[str, NDArray[np.float64]]:
    """The fused trajectory of a :class:`pipeline.stages.fuse.FuseResult`: ``{"t", "enu",
    "sigma"}``."""
    return {"t": np.asarray(fused.t_unix_s, dtype=float),
            "enu": np.asarray(fused.enu_m, dtype=float).reshape(-1, 3),
            "sigma": np.asarray(fused.sigma_enu_m, dtype=float).reshape(-1, 3)}


def read_trajectory_csv(path: Path | str) -> dict[str, NDArray[np.float64]]:
    """``{"t", "enu", "sigma"}`` from a ``trajectory.csv`` (as
    :func:`pipeline.stages.fuse.trajectory_csv`
    writes it)."""
    path = Path(path)
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    col = {name: i for i, name in enumerate(header)}

    def cols(*names: str) -> NDArray[np.float64]:
        return data[:, [col[n] for n in names]].astype(float)

    return {"t": cols("time_unix_s")[:, 0], "enu": cols("e_m", "n_m", "u_m"),
            "sigma": cols("sigma_e_m", "sigma_n_m", "sigma_u_m")}


def gnss_from_streams(streams: Mapping[str, Any] | Any, origin: Mapping[str, float], *,
                      fused: Any = None, options: Any = None) -> dict[str, Any] | None:
    """The GNSS fixes of :func:`pipeline.stages.fuse.load_log`'s streams (or a
    :class:`pipeline.io.sensorlog.GnssFixes`) in ENU about ``origin``, as the fusion saw them.

    ``sigma`` is the one-sigma per axis the fusion gave each fix (from the reported accuracy,
    :class:`pipeline.stages.fuse.FuseOptions` ``options`` for the defaults).  With ``fused``,
    ``rejected`` marks the fixes the fusion rejected: its own mask
    (:attr:`pipeline.stages.fuse.FuseResult.fix_rejected`, the one source of every rejected-fix
    count), matched by time."""
    from pipeline.stages.fuse import FuseOptions, _gnss_enu

    g = streams.get("gnss") if isinstance(streams, Mapping) else streams
    if g is None or g.t_s.size == 0:
        return None
    options = options or FuseOptions()
    _, _, sigma = _gnss_enu(g, options)
    h = np.where(np.isfinite(g.h_m), g.h_m, 0.0)
    e, n, u = pymap3d.geodetic2enu(g.lat_deg, g.lon_deg, h, origin["lat_deg"], origin["lon_deg"],
                                   origin["h_m"])
    enu = np.column_stack([e, n, u]).astype(float)
    out: dict[str, Any] = {"t": np.asarray(g.t_s, dtype=float), "enu": enu, "sigma": sigma,
                           "rejected": None}
    chi2 = float(getattr(options, "reject_fix_chi2", 0.0))
    mask_t = getattr(fused, "fix_t_unix_s", None)
    if fused is not None and mask_t is not None and len(mask_t):
        # the fusion's own marks (fixes at the same time, to the microsecond)
        bad = np.round(np.asarray(mask_t)[np.asarray(fused.fix_rejected, dtype=bool)], 6)
        out["rejected"] = np.isin(np.round(out["t"], 6), bad)
    elif fused is not None and chi2 > 0:
        track = track_from_fused(fused)
        x, sx, inside = _at_times(track, out["t"])
        d2 = np.sum((enu - x) ** 2 / (sigma**2 + sx**2), axis=1)
        rejected = inside & (d2 > chi2)
        if (~rejected).sum() >= 3:  # the fusion keeps every fix when fewer would be left
            out["rejected"] = rejected
        else:
            out["rejected"] = np.zeros(enu.shape[0], dtype=bool)
    return out


def residuals_from_fused(fused: Any, streams: Mapping[str, Any],
                         gnss: Mapping[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """Per-sensor residuals against a :class:`pipeline.stages.fuse.FuseResult`.

    - ``"GNSS position"`` (m, east/north/up): fix minus the fused track at the fix's time
      (``gnss`` as from :func:`gnss_from_streams`; its ``rejected`` marks are kept);
    - ``"accelerometer"`` (m/s^2, device x/y/z): between two rigid bodies, the measured
      specific force turned to ENU with the fused orientation and averaged, minus
      ``(v_k+1 - v_k) / dt - g`` from the fused velocities, turned back to the device's axes;
    - ``"gyroscope"`` (rad/s, device x/y/z): the mean rate measured between two rigid bodies
      minus ``Log(R_k^T R_k+1) / dt`` from the fused orientations.

    The means integrate the samples' linear interpolant over each interval exactly."""
    from fusion_core.rotation import G, interpolate_rotations, log_so3

    out: dict[str, dict[str, Any]] = {}
    track = track_from_fused(fused)
    if gnss is not None and len(gnss["t"]):
        x, _, inside = _at_times(track, np.asarray(gnss["t"], dtype=float))
        r = np.asarray(gnss["enu"], dtype=float) - x
        if gnss.get("sigma") is not None:  # a fix without a height has none to compare
            r[np.asarray(gnss["sigma"], dtype=float)[:, 2] >= NO_HEIGHT_SIGMA_M, 2] = np.nan
        rej = gnss.get("rejected")
        out["GNSS position"] = {
            "t": np.asarray(gnss["t"], dtype=float)[inside], "r": r[inside], "unit": "m",
            "labels": ["east", "north", "up"],
            "rejected": None if rej is None else np.asarray(rej, dtype=bool)[inside]}
    t_n = track["t"]
    if t_n.size < 2:
        return out
    dt_n = np.diff(t_n)
    ok = dt_n > 0
    t_mid = (t_n[:-1] + t_n[1:]) / 2
    R = np.asarray(fused.world_from_device, dtype=float)
    acc = streams.get("accel")
    if acc is not None and len(acc[0]):
        ta = np.asarray(acc[0], dtype=float)
        f_world = np.einsum("nij,nj->ni", interpolate_rotations(t_n, R, ta),
                            np.asarray(acc[1], dtype=float))
        f_meas = _interval_means(t_n, ta, f_world)
        v = np.asarray(fused.velocity_m_s, dtype=float)
        f_pred = np.diff(v, axis=0) / np.where(ok, dt_n, 1.0)[:, None] + np.array([0.0, 0.0, G])
        R_mid = interpolate_rotations(t_n, R, t_mid)
        r = np.einsum("nji,nj->ni", R_mid, f_meas - f_pred)  # back to device axes
        keep = ok & np.all(np.isfinite(r), axis=1)
        out["accelerometer"] = {"t": t_mid[keep], "r": r[keep], "unit": "m/s^2",
                                "labels": ["x", "y", "z"]}
    gyr = streams.get("gyro")
    if gyr is not None and len(gyr[0]):
        w_meas = _interval_means(t_n, np.asarray(gyr[0], dtype=float),
                                 np.asarray(gyr[1], dtype=float))
        rel = log_so3(np.swapaxes(R[:-1], -1, -2) @ R[1:])
        w_pred = rel / np.where(ok, dt_n, 1.0)[:, None]
        keep = ok & np.all(np.isfinite(w_meas), axis=1)
        out["gyroscope"] = {"t": t_mid[keep], "r": (w_meas - w_pred)[keep], "unit": "rad/s",
                            "labels": ["x", "y", "z"]}
    return out


def geotags_from_photos(photos: Mapping[str, Any], origin: Mapping[str, float],
                        time_offset_s: float | None = None) -> dict[str, Any] | None:
    """Photo geotags in ENU about ``origin``: ``{"names", "enu", "t"}`` from a mapping of image
    name to :class:`pipeline.photos.exif.PhotoMeta` (photos without a geotag are left out; a missing
    altitude is NaN up; ``t`` is the capture time minus ``time_offset_s``, on the log's clock)."""
    names, llh, t = [], [], []
    for name, m in photos.items():
        if m.lat_deg is None or m.lon_deg is None:
            continue
        names.append(str(name))
        llh.append((m.lat_deg, m.lon_deg, np.nan if m.alt_m is None else m.alt_m))
        t.append(np.nan if m.time_unix_s is None else m.time_unix_s - (time_offset_s or 0.0))
    if not names:
        return None
    a = np.asarray(llh, dtype=float)
    e, n, u = pymap3d.geodetic2enu(a[:, 0], a[:, 1], np.nan_to_num(a[:, 2]), origin["lat_deg"],
                                   origin["lon_deg"], origin["h_m"])
    u = np.where(np.isfinite(a[:, 2]), u, np.nan)
    return {"names": names, "enu": np.column_stack([e, n, u]), "t": np.asarray(t, dtype=float)}


def fusion_inputs(fused: Any, streams: Mapping[str, Any], options: Any = None
                  ) -> dict[str, Any]:
    """``track``, ``gnss`` and ``residuals`` for :func:`write_report_html` from a fusion:
    ``write_report_html(out, report, **fusion_inputs(fused, streams, options))``."""
    gnss = gnss_from_streams(streams, fused.origin, fused=fused, options=options)
    return {"track": track_from_fused(fused), "gnss": gnss,
            "residuals": residuals_from_fused(fused, streams, gnss)}


def camera_residuals(cameras: Mapping[str, Any], track: Mapping[str, Any]
                     ) -> dict[str, Any] | None:
    """SfM camera centres minus the fused track at the cameras' times (log clock), m."""
    t = np.asarray(cameras["t"], dtype=float)
    x, _, inside = _at_times(track, t)
    if not inside.any():
        return None
    r = np.asarray(cameras["enu"], dtype=float) - x
    return {"t": t[inside], "r": r[inside], "unit": "m", "labels": ["east", "north", "up"]}


def _at_times(track: Mapping[str, Any], t: NDArray[np.float64]
              ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Track position and sigma interpolated at ``t``, and which ``t`` lie on the track."""
    tt = np.asarray(track["t"], dtype=float)
    enu = np.asarray(track["enu"], dtype=float)
    sig = np.asarray(track["sigma"], dtype=float)
    x = np.column_stack([np.interp(t, tt, enu[:, k]) for k in range(3)])
    s = np.column_stack([np.interp(t, tt, sig[:, k]) for k in range(3)])
    inside = np.isfinite(t) & (t >= tt[0]) & (t <= tt[-1]) if tt.size else np.zeros(t.shape, bool)
    return x.reshape(-1, 3), s.reshape(-1, 3), inside


def _interval_means(t_nodes: NDArray[np.float64], t: NDArray[np.float64],
                    x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean over each [t_k, t_k+1] of the samples' linear interpolant: its exact integral
    (trapezoids between samples, the partial ones at the ends) over dt; NaN where the interval
    is not inside the samples' span or holds no sample (a gap)."""
    x = np.asarray(x, dtype=float).reshape(t.size, -1)
    if t.size < 2:
        return np.full((max(t_nodes.size - 1, 0), x.shape[1]), np.nan)
    h = np.diff(t)
    cum = np.vstack([np.zeros((1, x.shape[1])),
                     np.cumsum((x[:-1] + x[1:]) / 2 * h[:, None], axis=0)])
    i = np.clip(np.searchsorted(t, t_nodes, side="right") - 1, 0, t.size - 2)
    tau = np.clip(t_nodes - t[i], 0.0, h[i])[:, None]
    slope = (x[i + 1] - x[i]) / h[i][:, None]
    F = cum[i] + x[i] * tau + 0.5 * slope * tau**2
    dt_n = np.diff(t_nodes)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.diff(F, axis=0) / dt_n[:, None]
    count = np.diff(np.searchsorted(t, t_nodes))
    ok = (t_nodes[:-1] >= t[0]) & (t_nodes[1:] <= t[-1]) & (dt_n > 0) & (count > 0)
    return np.where(ok[:, None], mean, np.nan)


# --- reading the output folder -------------------------------------------------------------------

def _cameras(out_dir: Path, origin: Mapping[str, float] | None) -> dict[str, Any] | None:
    from pipeline.outputs.export import read_cameras_geojson

    path = out_dir / "cameras.geojson"
    if not path.exists():
        return None
    g = read_cameras_geojson(path)
    if not g["names"]:
        return None
    o = origin or g["enu_origin"] or {"lat_deg": float(g["lat_deg"][0]),
                                      "lon_deg": float(g["lon_deg"][0]),
                                      "h_m": float(g["h_m"][0])}
    e, n, u = pymap3d.geodetic2enu(g["lat_deg"], g["lon_deg"], g["h_m"], o["lat_deg"],
                                   o["lon_deg"], o["h_m"])
    t = np.asarray(g["t_unix_s"], dtype=float)
    return {"names": list(g["names"]), "enu": np.column_stack([e, n, u]).reshape(-1, 3),
            "t": np.where(t > 0, t, np.nan), "sigma": g["sigma_enu_m"]}


def _arrays(d: Mapping[str, Any] | None, *keys: str) -> dict[str, Any] | None:
    """A copy of ``d`` with ``keys`` as float arrays (enu/sigma as (n, 3))."""
    if d is None:
        return None
    out = dict(d)
    for k in keys:
        if out.get(k) is None:
            continue
        a = np.asarray(out[k], dtype=float)
        out[k] = a.reshape(-1, 3) if k in ("enu", "sigma") else a.reshape(-1)
    return out


# --- plots ---------------------------------------------------------------------------------------

@contextlib.contextmanager
def _style(name: str) -> Iterator[None]:
    import matplotlib

    rc: Any = {**_RC, "svg.hashsalt": f"fusemap-report-{name}"}
    with matplotlib.rc_context(rc):
        yield


def _svg(fig: Any, name: str, label: str) -> str:
    """The figure as an SVG element for inline use: no prolog, metadata or namespaces, the
    ids used prefixed with ``name`` (several plots share one document), the others dropped."""
    buf = io.StringIO()
    fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    s = buf.getvalue()
    s = s[s.index("<svg"):]
    s = re.sub(r"<metadata>.*?</metadata>\s*", "", s, flags=re.S)
    s = re.sub(r"<style[^>]*>.*?</style>\s*", "", s, flags=re.S)
    s = _strip_root_attrs(s)
    refs = set(re.findall(r'(?:href="#|url\(#)([^")]+)', s))

    def fix_id(m: re.Match[str]) -> str:
        return f' id="{name}-{m.group(1)}"' if m.group(1) in refs else ""

    s = re.sub(r' id="([^"]+)"', fix_id, s)
    s = re.sub(r'(href="#|url\(#)([^")]+)', lambda m: f"{m.group(1)}{name}-{m.group(2)}", s)
    s = re.sub(r"<defs>\s*</defs>\s*", "", s)
    s = re.sub(r' d="([^"]*)"', lambda m: f' d="{_compact_path(m.group(1))}"', s)
    s = s.replace("<svg ", f'<svg class="plot" role="img" aria-label="{html.escape(label)}" ', 1)
    return s.strip() + "\n"


def _compact_path(d: str) -> str:
    """SVG path data with coordinates to 0.01 pt and no spaces around the commands."""
    def num(m: re.Match[str]) -> str:
        v = f"{float(m.group()):.2f}".rstrip("0").rstrip(".")
        return "0" if v in ("-0", "") else v

    d = re.sub(r"-?\d+\.\d+", num, d)
    return re.sub(r"\s*([MLCQZz])\s*", r"\1", d).strip()


def _strip_root_attrs(s: str) -> str:
    end = s.index(">")
    root = re.sub(r'\s(?:xmlns(?::xlink)?|width|height|version)="[^"]*"', "", s[:end])
    return root + s[end:]


def _figure(width_in: float, height_in: float, **kw: Any) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), layout="constrained", facecolor="white", **kw)


def _thin(n: int, max_points: int = MAX_LINE_POINTS) -> NDArray[np.intp]:
    """Evenly strided indices, the last one included."""
    step = max(1, math.ceil(n / max_points))
    return np.unique(np.r_[np.arange(0, n, step), n - 1]) if n else np.zeros(0, np.intp)


def _envelope(y: NDArray[np.float64], max_points: int = MAX_SERIES_POINTS) -> NDArray[np.intp]:
    """Indices keeping each bin's minimum and maximum (spikes survive the thinning)."""
    n = y.size
    if n <= max_points:
        return np.arange(n)
    edges = np.linspace(0, n, max_points // 2 + 1).astype(int)
    idx: list[int] = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        seg = y[a:b]
        if b <= a or not np.isfinite(seg).any():
            continue
        i, j = a + int(np.nanargmin(seg)), a + int(np.nanargmax(seg))
        idx.extend((i, j) if i <= j else (j, i))
    return np.unique(np.asarray(idx, dtype=np.intp))


def _utc(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _plan_figure(track, gnss, geotags, cameras) -> str | None:
    if not any(x is not None for x in (track, gnss, geotags, cameras)):
        return None
    with _style("plan"):
        fig = _figure(9.6, 7.2)
        ax = fig.add_subplot()
        if gnss is not None:
            rej = _rejected(gnss)
            g = gnss["enu"]
            ax.scatter(g[~rej, 0], g[~rej, 1], s=9, color=GNSS_COLOUR, alpha=0.7, linewidths=0,
                       label=f"GNSS fixes ({int((~rej).sum())})", zorder=2)
            if rej.any():
                ax.scatter(g[rej, 0], g[rej, 1], s=46, marker="x", color=REJECTED_COLOUR,
                           linewidths=1.6, label=f"GNSS fixes rejected ({int(rej.sum())})",
                           zorder=5)
        if track is not None and track["t"].size:
            i = _thin(track["t"].size)
            x = track["enu"][i]
            ax.plot(x[:, 0], x[:, 1], color=TRACK_COLOUR, lw=1.6, label="fused trajectory",
                    zorder=3)
            ax.plot(*x[0, :2], "o", ms=7, mfc="white", mec=TRACK_COLOUR, mew=2, zorder=6,
                    label="start")
            ax.plot(*x[-1, :2], "s", ms=7, mfc=TRACK_COLOUR, mec=TRACK_COLOUR, zorder=6,
                    label="end")
        if geotags is not None and cameras is not None:
            cam = dict(zip(cameras["names"], cameras["enu"], strict=True))
            segs = [(geotags["enu"][k, :2], cam[n][:2]) for k, n in enumerate(geotags["names"])
                    if n in cam]
            if segs:
                from matplotlib.collections import LineCollection

                ax.add_collection(LineCollection(segs, colors=GEOTAG_COLOUR, linewidths=0.7,
                                                 linestyles="dotted", zorder=3))
        if cameras is not None:
            c = cameras["enu"]
            ax.scatter(c[:, 0], c[:, 1], s=26, marker="s", color=CAMERA_COLOUR,
                       edgecolors="#7a4300", linewidths=0.6,
                       label=f"SfM cameras ({len(cameras['names'])})", zorder=4)
        if geotags is not None:
            q = geotags["enu"]
            ax.scatter(q[:, 0], q[:, 1], s=30, marker="^", facecolors="none",
                       edgecolors=GEOTAG_COLOUR, linewidths=1.2,
                       label=f"photo geotags ({len(geotags['names'])})", zorder=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.legend(loc="best")
        return _svg(fig, "plan", "plan view: trajectory, GNSS fixes, cameras and geotags")


def _rejected(gnss: Mapping[str, Any]) -> NDArray[np.bool_]:
    rej = gnss.get("rejected")
    n = gnss["enu"].shape[0]
    return np.zeros(n, bool) if rej is None else np.asarray(rej, dtype=bool).reshape(n)


def _valid_times(d: Mapping[str, Any] | None, t0: float, span: tuple[float, float]
                 ) -> NDArray[np.bool_]:
    if d is None or d.get("t") is None:
        return np.zeros(0, bool)
    t = np.asarray(d["t"], dtype=float)
    lo, hi = span
    pad = max(60.0, 0.1 * (hi - lo))
    return np.isfinite(t) & (t >= lo - pad) & (t <= hi + pad)


def _height_figure(track, gnss, geotags, cameras, t0: float, span) -> str | None:
    if track is None and gnss is None and not (_valid_times(cameras, t0, span).any()
                                               or _valid_times(geotags, t0, span).any()):
        return None
    with _style("height"):
        fig = _figure(9.6, 4.2)
        ax = fig.add_subplot()
        if track is not None and track["t"].size:
            i = _thin(track["t"].size, MAX_SERIES_POINTS)
            t, u, su = track["t"][i] - t0, track["enu"][i, 2], track["sigma"][i, 2]
            ax.fill_between(t, u - su, u + su, color=TRACK_COLOUR, alpha=0.18, linewidth=0,
                            label="fused ±1σ")
            ax.plot(t, u, color=TRACK_COLOUR, lw=1.4, label="fused up")
        if gnss is not None:
            rej = _rejected(gnss)
            has_h = np.ones(rej.shape, bool) if gnss.get("sigma") is None else \
                gnss["sigma"][:, 2] < NO_HEIGHT_SIGMA_M
            t = gnss["t"] - t0
            ok, bad = ~rej & has_h, rej & has_h
            ax.scatter(t[ok], gnss["enu"][ok, 2], s=9, color=GNSS_COLOUR, alpha=0.7,
                       linewidths=0, label="GNSS fixes", zorder=3)
            if bad.any():
                ax.scatter(t[bad], gnss["enu"][bad, 2], s=40, marker="x", color=REJECTED_COLOUR,
                           linewidths=1.5, label="GNSS fixes rejected", zorder=5)
        for d, kw in ((cameras, {"marker": "s", "s": 24, "color": CAMERA_COLOUR,
                                 "edgecolors": "#7a4300", "linewidths": 0.6,
                                 "label": "SfM cameras"}),
                      (geotags, {"marker": "^", "s": 28, "facecolors": "none",
                                 "edgecolors": GEOTAG_COLOUR, "linewidths": 1.2,
                                 "label": "photo geotags"})):
            ok = _valid_times(d, t0, span)
            if d is not None and ok.any():
                ok &= np.isfinite(d["enu"][:, 2])
                ax.scatter(d["t"][ok] - t0, d["enu"][ok, 2], zorder=4, **kw)
        ax.set_xlabel(f"time since {_utc(t0)} (s)")
        ax.set_ylabel("up (m, about the ENU origin)")
        ax.legend(loc="best", ncols=2)
        return _svg(fig, "height", "height over time")


def _sigma_figures(track, gnss, t0: float) -> list[str]:
    if track is None or not track["t"].size:
        return []
    out = []
    with _style("sigma-time"):
        fig = _figure(9.6, 3.6)
        ax = fig.add_subplot()
        t = track["t"] - t0
        for k, (lab, c, ls) in enumerate(zip(("σ east", "σ north", "σ up"), AXIS_COLOURS,
                                             ("-", "--", "-"), strict=False)):
            i = _envelope(track["sigma"][:, k])
            ax.plot(t[i], track["sigma"][i, k], color=c, lw=1.4, ls=ls, label=lab)
        if gnss is not None and gnss.get("sigma") is not None:
            ax.scatter(gnss["t"] - t0, gnss["sigma"][:, 0], s=7, color=GNSS_COLOUR, alpha=0.6,
                       linewidths=0, label="GNSS σ east/north (reported)", zorder=1)
        ax.set_ylim(bottom=0)
        ax.set_xlabel(f"time since {_utc(t0)} (s)")
        ax.set_ylabel("one sigma (m)")
        ax.legend(loc="best", ncols=4)
        out.append(_svg(fig, "sigma-time", "one-sigma uncertainty over time"))
    with _style("sigma-plan"):
        from matplotlib.collections import LineCollection
        from matplotlib.colors import Normalize

        fig = _figure(9.6, 6.0)
        ax = fig.add_subplot()
        i = _thin(track["t"].size, MAX_COLOURED_SEGMENTS)
        xy = track["enu"][i, :2]
        sh = np.hypot(track["sigma"][i, 0], track["sigma"][i, 1])
        segs = np.stack([xy[:-1], xy[1:]], axis=1)
        hi = float(np.nanmax(sh)) if sh.size else 1.0
        lc = LineCollection(list(segs), array=(sh[:-1] + sh[1:]) / 2, cmap="viridis",
                            norm=Normalize(0.0, hi if hi > 0 else 1.0), linewidths=3.0)
        ax.add_collection(lc)
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
        fig.colorbar(lc, ax=ax, label="horizontal one sigma √(σE² + σN²) (m)", shrink=0.85)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        out.append(_svg(fig, "sigma-plan", "horizontal uncertainty along the track"))
    return out


def _robust_limit(r: NDArray[np.float64]) -> float:
    a = np.abs(r[np.isfinite(r)])
    if not a.size:
        return 1.0
    med = float(np.median(a))
    lim = max(RESIDUAL_RANGE_SIGMAS * 1.4826 * med, float(np.percentile(a, 99.0)))
    top = float(a.max())
    lim = min(lim, top) if top > 0 else 1.0
    return lim * 1.08 if lim > 0 else 1.0


def _residual_figure(residuals: Mapping[str, Mapping[str, Any]], t0: float) -> str | None:
    items = [(k, v) for k, v in residuals.items() if np.asarray(v["t"]).size]
    if not items:
        return None
    with _style("residuals"):
        fig = _figure(9.6, 2.5 * len(items) + 0.5)
        axes = fig.subplots(len(items), 1, sharex=True, squeeze=False)[:, 0]
        for ax, (name, d) in zip(axes, items, strict=True):
            t = np.asarray(d["t"], dtype=float) - t0
            r = np.asarray(d["r"], dtype=float).reshape(t.size, -1)
            rej = d.get("rejected")
            rej = np.zeros(t.size, bool) if rej is None else np.asarray(rej, bool)
            labels = list(d.get("labels") or [f"axis {k}" for k in range(r.shape[1])])
            if r.shape[1] == 1:
                labels = labels[:1] if d.get("labels") else ["residual"]
            lim = _robust_limit(r[~rej])
            sparse = t.size <= 400
            for k in range(r.shape[1]):
                c = AXIS_COLOURS[k % len(AXIS_COLOURS)]
                y = np.where(rej, np.nan, r[:, k])
                rms = float(np.sqrt(np.nanmean(y**2))) if np.isfinite(y).any() else float("nan")
                lab = f"{labels[k] if k < len(labels) else k}: rms {rms:.3g}"
                yc = np.clip(y, -lim, lim)
                if sparse:
                    ax.plot(t, yc, "o-", ms=2.5, lw=0.6, color=c, label=lab)
                else:
                    i = _envelope(y)
                    ax.plot(t[i], yc[i], lw=0.7, color=c, label=lab)
                out_hi, out_lo = y > lim, y < -lim
                if out_hi.any() or out_lo.any():
                    ax.scatter(t[out_hi], np.full(int(out_hi.sum()), lim), marker="^", s=18,
                               color=c, zorder=5)
                    ax.scatter(t[out_lo], np.full(int(out_lo.sum()), -lim), marker="v", s=18,
                               color=c, zorder=5)
            if rej.any():
                for x in t[rej]:
                    ax.axvline(x, color=REJECTED_COLOUR, lw=0.8, alpha=0.5, zorder=0)
                ax.plot([], [], color=REJECTED_COLOUR, lw=0.8, alpha=0.5,
                        label=f"rejected fixes ({int(rej.sum())})")
            ax.axhline(0.0, color="#444444", lw=0.7, zorder=1)
            ax.set_ylim(-lim, lim)
            ax.set_title(f"{name}  ({d.get('unit', '')})")
            ax.set_ylabel(str(d.get("unit", "")))
            ax.legend(loc="upper right", ncols=min(4, r.shape[1] + int(rej.any())))
        axes[-1].set_xlabel(f"time since {_utc(t0)} (s)")
        return _svg(fig, "residuals", "per-sensor residuals")


def _residual_stats(residuals: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for name, d in residuals.items():
        t = np.asarray(d["t"], dtype=float)
        r = np.asarray(d["r"], dtype=float).reshape(t.size, -1)
        rej = d.get("rejected")
        keep = np.ones(t.size, bool) if rej is None else ~np.asarray(rej, bool)
        labels = list(d.get("labels") or ([""] if r.shape[1] == 1 else
                                          [str(k) for k in range(r.shape[1])]))
        for k in range(r.shape[1]):
            y = r[keep, k]
            y = y[np.isfinite(y)]
            lab = labels[k] if k < len(labels) else str(k)
            if y.size:
                rows.append([name, lab, str(d.get("unit", "")), str(y.size),
                             f"{y.mean():.4g}", f"{np.sqrt(np.mean(y**2)):.4g}",
                             f"{np.abs(y).max():.4g}",
                             str(int((~keep).sum())) if rej is not None else ""])
            else:
                rows.append([name, lab, str(d.get("unit", "")), "0", "", "", "", ""])
    return rows


# --- cloud views ---------------------------------------------------------------------------------

def _view_images(out_dir: Path) -> tuple[list[tuple[str, str]], list[str]]:
    """[(view, html)] of the top and side views of cloud.ply, and the warnings."""
    from pipeline.outputs import view

    images: list[tuple[str, str]] = []
    notes: list[str] = []
    try:
        scene = view.load_scene(out_dir)
    except Exception as e:  # noqa: BLE001 - the page reports it, never fails on it
        return [], [f"cloud views not rendered: {e}"]
    with tempfile.TemporaryDirectory(prefix="fusemap-report-") as tmp:
        for name, (w, h) in VIEW_SIZES.items():
            png = Path(tmp) / f"{name}.png"
            try:
                with view.quiet_stdout():
                    used = view.render_png(out_dir, png, width=w, height=h, view=name)
                data = png.read_bytes()
            except Exception as e:  # noqa: BLE001
                notes.append(f"cloud {name} view not rendered: {e}")
                continue
            extent = None
            if used == "open3d":
                with contextlib.suppress(Exception):
                    extent = _view_extent(scene, name, w, h)
            try:
                images.append((name, _view_html(name, data, extent, used)))
            except Exception as e:  # noqa: BLE001
                notes.append(f"cloud {name} view not embedded: {e}")
    return images, notes


def _view_extent(scene: Any, name: str, w: int, h: int) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) in metres of an orthographic open3d view, as
    :func:`pipeline.outputs.view._render_open3d` places its camera."""
    from pipeline.outputs import view

    lo, hi = scene.bounds()
    shift = (lo + hi) / 2
    setup = view._view_setup(scene.fit_points() - shift, name, w / h)
    c = setup.centre + shift
    half_w = setup.half_h * w / h
    a, b = (0, 1) if name == "top" else (0, 2)
    return (float(c[a] - half_w), float(c[a] + half_w), float(c[b] - setup.half_h),
            float(c[b] + setup.half_h))


def _view_html(name: str, png: bytes, extent, used: str) -> str:
    from matplotlib.image import imread

    data, mime = png, "image/png"
    if len(png) > MAX_VIEW_PNG_BYTES:
        from PIL import Image

        buf = io.BytesIO()
        Image.open(io.BytesIO(png)).convert("RGB").save(buf, format="JPEG", quality=88)
        data, mime = buf.getvalue(), "image/jpeg"
    b64 = base64.b64encode(data).decode("ascii")
    if extent is None:
        return (f'<img class="view" alt="{name} view of the cloud ({used})" '
                f'src="data:{mime};base64,{b64}">\n')
    img = imread(io.BytesIO(png), format="png")
    h, w = img.shape[:2]
    with _style(f"view-{name}"):
        fig = _figure(9.6, 9.6 * h / w * 0.92 + 0.6)
        ax = fig.add_subplot()
        ax.imshow(img, extent=extent, interpolation="none", origin="upper")
        ax.set_aspect("equal")
        ax.grid(False)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)" if name == "top" else "up (m)")
        svg = _svg(fig, f"view-{name}", f"{name} view of the point cloud")
    if mime != "image/png":  # the same pixels, smaller: swap the embedded image's data
        svg = re.sub(r'data:image/png;base64,[^"]+', lambda _: f"data:{mime};base64,{b64}",
                     svg, count=1)
    return svg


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
    n_rej = _either(report, "gnss_fixes_rejected_3d")
    if n_rej:
        n_all = _either(report, "sensors", "gnss_fixes")
        out.append(("warn", f"{_esc(n_rej)} of {_esc(n_all)} GNSS fixes rejected as outliers "
                            "by the fusion"))
    elif gnss is not None and _rejected(gnss).any():
        out.append(("warn", f"{int(_rejected(gnss).sum())} GNSS fixes beyond the fusion's "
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
        items.append(("time span", f"{_utc(float(times[0]))} + "
                                   f"{float(times[-1] - times[0]):.1f} s"))
    photos = _get(report, "photos")
    if isinstance(photos, Mapping) and "registered" in photos:
        items.append(("photos registered", f"{photos['registered']} of {photos.get('found')}"))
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
    n = _either(report, "sensors", "gnss_fixes")
    if n is not None:
        rej = _either(report, "gnss_fixes_rejected_3d")
        items.append(("GNSS fixes", f"{n}" + (f" ({rej} rejected)" if rej else "")))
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
    rej = _rejected(gnss)
    if not rej.any():
        return ""
    t = gnss["t"][rej]
    g = gnss["enu"][rej]
    x = None if track is None else _at_times(track, t)[0]
    rows = []
    for k in range(t.size):
        d = "" if x is None else f"{np.linalg.norm(g[k] - x[k]):.2f}"
        rows.append([f"{t[k] - t0:.2f}", _utc(float(t[k])), f"{g[k, 0]:.2f}", f"{g[k, 1]:.2f}",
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
    trk = _arrays(track, "t", "enu", "sigma")
    csv = out_dir / "trajectory.csv"
    if trk is None and csv.exists():
        trk = _guarded("trajectory.csv", notes, read_trajectory_csv, csv)
    gn = _arrays(gnss, "t", "enu", "sigma")
    tags = _arrays(geotags, "enu", "t")
    cams = _guarded("cameras.geojson", notes, _cameras, out_dir, origin)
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

    plan = _guarded("plan view", notes, _plan_figure, trk, gn, tags, cams)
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
        hfig = _guarded("height plot", notes, _height_figure, trk, gn, tags, cams, t0, span)
        if hfig:
            add("height", "Height over time",
                '<p class="caption">Up (ellipsoidal height minus the origin\'s) of the fused '
                "track with its one-sigma band, the GNSS fixes, cameras and geotags at their "
                f"times (log clock).</p>\n{hfig}")
        sig = _guarded("uncertainty plots", notes, _sigma_figures, trk, gn, t0) or []
        if sig:
            add("uncertainty", "Uncertainty along the track",
                '<p class="caption">One-sigma position uncertainty of the fused track per axis '
                "over time (the GNSS fixes' own reported sigma in grey), and the horizontal "
                "one sigma in plan.</p>\n" + "".join(sig))
        if res:
            rfig = _guarded("residual plots", notes, _residual_figure, res, t0)
            stats = _guarded("residual statistics", notes, _residual_stats, res)
            body = ('<p class="caption">Measurement minus the fused estimate, per sensor and '
                    "axis. The y range is robust; values beyond it are drawn at the edge (▲ ▼). "
                    "Rejected GNSS fixes are marked by red lines and left out of the "
                    "statistics.</p>\n")
            body += (rfig or "") + (_stats_table(stats) if stats else "")
            add("residuals", "Residuals", body)
    if views and (out_dir / "cloud.ply").exists():
        imgs, vnotes = _view_images(out_dir)
        notes.extend(vnotes)
        if imgs:
            caps = {"top": "Top view, orthographic, north up.",
                    "side": "Side view, orthographic, looking north (east to the right)."}
            body = "".join(f"<h3>{_esc(name)}</h3><p class=\"caption\">{caps.get(name, '')} "
                           "Cloud points in their colours, cameras as red frusta joined in time "
                           f"order.</p>\n{h}" for name, h in imgs)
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
