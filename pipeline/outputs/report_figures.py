"""report.html's figures: matplotlib plots as inline SVG (text as text, ids made unique per
plot, fixed hash salts, no metadata, so that equal inputs give equal bytes) and the cloud's top
and side views (:mod:`pipeline.outputs.view`) as PNG/JPEG data URIs.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import html
import io
import math
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.outputs import view, view_scene
from pipeline.outputs.report_inputs import NO_HEIGHT_SIGMA_M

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



# --- plots ---------------------------------------------------------------------------------------

@contextlib.contextmanager
def plot_style(name: str) -> Iterator[None]:
    import matplotlib  # heavy: only when a figure is drawn

    rc: Any = {**_RC, "svg.hashsalt": f"fusemap-report-{name}"}
    with matplotlib.rc_context(rc):
        yield


def svg_element(fig: Any, name: str, label: str) -> str:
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


def new_figure(width_in: float, height_in: float, **kw: Any) -> Any:
    from matplotlib.figure import Figure  # heavy: only when a figure is drawn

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


def utc_text(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def plan_figure(track, gnss, geotags, cameras) -> str | None:
    if not any(x is not None for x in (track, gnss, geotags, cameras)):
        return None
    with plot_style("plan"):
        fig = new_figure(9.6, 7.2)
        ax = fig.add_subplot()
        if gnss is not None:
            rej = rejected_mask(gnss)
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
                from matplotlib.collections import LineCollection  # heavy: as above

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
        return svg_element(fig, "plan", "plan view: trajectory, GNSS fixes, cameras and geotags")


def rejected_mask(gnss: Mapping[str, Any]) -> NDArray[np.bool_]:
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


def height_figure(track, gnss, geotags, cameras, t0: float, span) -> str | None:
    if track is None and gnss is None and not (_valid_times(cameras, t0, span).any()
                                               or _valid_times(geotags, t0, span).any()):
        return None
    with plot_style("height"):
        fig = new_figure(9.6, 4.2)
        ax = fig.add_subplot()
        if track is not None and track["t"].size:
            i = _thin(track["t"].size, MAX_SERIES_POINTS)
            t, u, su = track["t"][i] - t0, track["enu"][i, 2], track["sigma"][i, 2]
            ax.fill_between(t, u - su, u + su, color=TRACK_COLOUR, alpha=0.18, linewidth=0,
                            label="fused ±1σ")
            ax.plot(t, u, color=TRACK_COLOUR, lw=1.4, label="fused up")
        if gnss is not None:
            rej = rejected_mask(gnss)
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
        ax.set_xlabel(f"time since {utc_text(t0)} (s)")
        ax.set_ylabel("up (m, about the ENU origin)")
        ax.legend(loc="best", ncols=2)
        return svg_element(fig, "height", "height over time")


def sigma_figures(track, gnss, t0: float) -> list[str]:
    if track is None or not track["t"].size:
        return []
    out = []
    with plot_style("sigma-time"):
        fig = new_figure(9.6, 3.6)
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
        ax.set_xlabel(f"time since {utc_text(t0)} (s)")
        ax.set_ylabel("one sigma (m)")
        ax.legend(loc="best", ncols=4)
        out.append(svg_element(fig, "sigma-time", "one-sigma uncertainty over time"))
    with plot_style("sigma-plan"):
        # heavy: only when a figure is drawn
        from matplotlib.collections import LineCollection
        from matplotlib.colors import Normalize  # heavy: as above

        fig = new_figure(9.6, 6.0)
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
        out.append(svg_element(fig, "sigma-plan", "horizontal uncertainty along the track"))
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


def residual_figure(residuals: Mapping[str, Mapping[str, Any]], t0: float) -> str | None:
    items = [(k, v) for k, v in residuals.items() if np.asarray(v["t"]).size]
    if not items:
        return None
    with plot_style("residuals"):
        fig = new_figure(9.6, 2.5 * len(items) + 0.5)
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
        axes[-1].set_xlabel(f"time since {utc_text(t0)} (s)")
        return svg_element(fig, "residuals", "per-sensor residuals")


def residual_stats(residuals: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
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

def view_images(out_dir: Path) -> tuple[list[tuple[str, str, str]], list[str]]:
    """[(view, caption, html)] of the top and side views of cloud.ply, and the warnings."""
    images: list[tuple[str, str, str]] = []
    notes: list[str] = []
    try:
        scene = view_scene.load_scene(out_dir)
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
                images.append((name, _view_caption(name, scene),
                               _view_html(name, data, extent, used, _view_xlabel(name, scene))))
            except Exception as e:  # noqa: BLE001
                notes.append(f"cloud {name} view not embedded: {e}")
    return images, notes


def _view_extent(scene: Any, name: str, w: int, h: int) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) in metres of an orthographic open3d view, as
    :func:`pipeline.outputs.view_scene.view_setup` places open3d's camera."""
    lo, hi = scene.bounds()
    shift = (lo + hi) / 2
    bearing = scene.side_bearing_deg()
    setup = view_scene.view_setup(scene.fit_points() - shift, name, w / h, bearing)
    c = setup.centre + shift
    half_w = setup.half_h * w / h
    right, up = view_scene.view_axes(name, bearing)
    x, y = float(c @ right), float(c @ up)
    return (x - half_w, x + half_w, y - setup.half_h, y + setup.half_h)


def _view_xlabel(name: str, scene: Any) -> str:
    """The horizontal axis of an orthographic view: east, or the side view's right."""
    if name != "side":
        return "east (m)"
    return view_scene.axis_words(scene.side_bearing_deg() + 90.0)


def _view_caption(name: str, scene: Any) -> str:
    if name == "top":
        return "Top view, orthographic, north up."
    b = scene.side_bearing_deg()
    return (f"Side view, orthographic, looking {view_scene.bearing_words(b)} (across the "
            f"cameras' long axis; {view_scene.bearing_words(b + 90.0)} to the right).")


def _view_html(name: str, png: bytes, extent, used: str, xlabel: str = "east (m)") -> str:
    from matplotlib.image import imread  # heavy: only when a view is embedded

    data, mime = png, "image/png"
    if len(png) > MAX_VIEW_PNG_BYTES:
        from PIL import Image  # heavy: only for a large view

        buf = io.BytesIO()
        Image.open(io.BytesIO(png)).convert("RGB").save(buf, format="JPEG", quality=88)
        data, mime = buf.getvalue(), "image/jpeg"
    b64 = base64.b64encode(data).decode("ascii")
    if extent is None:
        return (f'<img class="view" alt="{name} view of the cloud ({used})" '
                f'src="data:{mime};base64,{b64}">\n')
    img = imread(io.BytesIO(png), format="png")
    h, w = img.shape[:2]
    with plot_style(f"view-{name}"):
        fig = new_figure(9.6, 9.6 * h / w * 0.92 + 0.6)
        ax = fig.add_subplot()
        ax.imshow(img, extent=extent, interpolation="none", origin="upper")
        ax.set_aspect("equal")
        ax.grid(False)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("north (m)" if name == "top" else "up (m)")
        svg = svg_element(fig, f"view-{name}", f"{name} view of the point cloud")
    if mime != "image/png":  # the same pixels, smaller: swap the embedded image's data
        svg = re.sub(r'data:image/png;base64,[^"]+', lambda _: f"data:{mime};base64,{b64}",
                     svg, count=1)
    return svg
