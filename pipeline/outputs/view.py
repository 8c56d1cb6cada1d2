"""Look at the outputs: ``cloud.ply`` (coloured points) with the cameras of ``cameras.geojson``
(frusta, joined in time order), rendered headless to a PNG or shown in an open3d window.

``view.png`` (``render_png(..., view="panels")``) is one image of three panels
(`panel_layout`): the perspective view (from the south-west, above) on the left, the top view
(orthographic, north up) on its right and the side view (orthographic, looking across the
cameras' long horizontal axis, north when they have none, `Scene.side_bearing_deg`) along the
bottom, each labelled, the orthographic ones with a scale bar.  The frusta are sized to the scene
(`Scene.frustum_depth_m`): a fraction of the cloud's robust extent, of the cameras' spread and
of the spacing between neighbouring cameras, so that they never swamp the cloud, whether it is
a few centimetres across or kilometres.

Headless rendering uses open3d's ``OffscreenRenderer`` (Filament). Without a GPU it runs on
Mesa's llvmpipe Vulkan driver, i.e. Debian's ``libvulkan1`` and ``mesa-vulkan-drivers``; where
those are missing ``render_png(..., backend="auto")`` falls back to a matplotlib scatter plot,
logs a warning saying how to get the open3d renderer, and returns ``"matplotlib"``.

Everything is drawn in the cloud's ENU frame (metres, east, north, up) shifted to the scene's
centre, so float32 GPU coordinates lose nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import math
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import FusemapError
from pipeline.outputs.atomic import atomic_write
from pipeline.outputs.view_scene import (
    VIEW_MARGIN,
    Scene,
    ViewSetup,
    axis_words,
    bearing_words,
    frustum_lines,
    load_scene,
    point_colours,
    shaded_samples,
    view_axes,
    view_setup,
)

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: "panels": the three views below in one image (`panel_layout`)
VIEWS = ("panels", "perspective", "top", "side")
#: default image sizes (width, height), pixels: of the three panels, of one view
PANELS_SIZE_PX = (1600, 1000)
SINGLE_VIEW_SIZE_PX = (1280, 960)
#: the panels' split: the perspective view's share of the width, the upper row's of the height
PANEL_SPLIT = (0.6, 0.64)
#: gap between panels, pixels, and its colour
PANEL_GAP_PX = 4
PANEL_GAP_RGB = (0.82, 0.82, 0.82)
#: the smallest panels image, pixels a side
MIN_PANELS_PX = 64
#: colour of the panels' labels and scale bars
LABEL_RGB = (0.2, 0.2, 0.2)
PANEL_LABELS = {"perspective": "perspective (from the south-west)", "top": "top (north up)",
                "side": "side (looking {bearing})"}
BACKENDS = ("auto", "open3d", "matplotlib")
#: width of the frustum and track lines, pixels
LINE_WIDTH_PX = 2.0
#: the matplotlib fallback draws at most this many points (a seeded subsample)
MAX_FALLBACK_POINTS = 200_000
CAMERA_RGB = (0.85, 0.1, 0.1)
TRACK_RGB = (1.0, 0.55, 0.0)
BACKGROUND_RGB = (1.0, 1.0, 1.0)
VULKAN_FIX = ("install Debian's libvulkan1 and mesa-vulkan-drivers "
              "(apt-get install libvulkan1 mesa-vulkan-drivers) for open3d's CPU renderer")


# --- open3d --------------------------------------------------------------------------------------

def _open3d_geometries(scene: Scene, shift: NDArray[np.float64]) -> list[tuple[str, Any]]:
    """What open3d draws: the cloud (or, in the interactive window, the mesh), the frusta and
    the track."""
    import open3d as o3d  # heavy: only when open3d draws

    out: list[tuple[str, Any]] = []
    if scene.triangles is not None:
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(scene.xyz_enu_m - shift),
                                         o3d.utility.Vector3iVector(scene.triangles))
        mesh.vertex_colors = o3d.utility.Vector3dVector(point_colours(scene))
        mesh.compute_vertex_normals()
        out.append(("mesh", mesh))
    elif len(scene.xyz_enu_m):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.xyz_enu_m - shift))
        pcd.colors = o3d.utility.Vector3dVector(point_colours(scene))
        out.append(("cloud", pcd))
    if len(scene.camera_enu_m):
        verts, idx = frustum_lines(scene.camera_enu_m - shift, scene.world_from_camera,
                                    scene.frustum_depth_m())
        frusta = o3d.geometry.LineSet(o3d.utility.Vector3dVector(verts),
                                      o3d.utility.Vector2iVector(idx))
        frusta.paint_uniform_color(CAMERA_RGB)
        out.append(("cameras", frusta))
    if len(scene.camera_enu_m) > 1:
        n = len(scene.camera_enu_m)
        track = o3d.geometry.LineSet(
            o3d.utility.Vector3dVector(scene.camera_enu_m - shift),
            o3d.utility.Vector2iVector(np.column_stack([np.arange(n - 1), np.arange(1, n)])))
        track.paint_uniform_color(TRACK_RGB)
        out.append(("track", track))
    return out


def _widened(setup: ViewSetup, size: tuple[int, int], canvas: tuple[int, int]) -> ViewSetup:
    """``setup`` for a ``size`` view, widened to fill ``canvas`` (both (width, height) px), so
    that the ``size`` pixels at the canvas's centre are that view."""
    k = canvas[1] / size[1]
    if setup.fov_v_deg > 0:
        fov = 2.0 * math.degrees(math.atan(math.tan(math.radians(setup.fov_v_deg) / 2) * k))
        return dataclasses.replace(setup, fov_v_deg=fov)
    return dataclasses.replace(setup, half_h=setup.half_h * k)


def _render_open3d_views(scene: Scene, sizes: dict[str, tuple[int, int]],
                         point_size_px: float) -> dict[str, NDArray[np.uint8]]:
    """Each view of ``sizes`` ({view: (width, height) px}) drawn by one OffscreenRenderer as
    large as the largest, each cut from the centre of a render widened to fill it
    (`_widened`).  One renderer a call: open3d 0.20 (Filament on llvmpipe) can hang on the first
    frame of a second renderer in a process that drew a triangle mesh."""
    import open3d as o3d  # heavy: only when open3d draws
    from open3d.visualization import rendering  # heavy: as open3d

    lo, hi = scene.bounds()
    shift = (lo + hi) / 2
    canvas = (max(w for w, _ in sizes.values()), max(h for _, h in sizes.values()))
    previous = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        renderer = rendering.OffscreenRenderer(*canvas)
    except RuntimeError as e:  # "Failed to load vulkan library!", no EGL, ...
        raise FusemapError(f"open3d's OffscreenRenderer is unavailable ({e}); {VULKAN_FIX}"
                           ) from e
    finally:
        o3d.utility.set_verbosity_level(previous)
    images: dict[str, NDArray[np.uint8]] = {}
    try:
        renderer.scene.set_background([*BACKGROUND_RGB, 1.0])
        renderer.scene.view.set_post_processing(False)  # unlit colours exactly as given
        points = rendering.MaterialRecord()
        points.shader = "defaultUnlit"
        points.point_size = float(point_size_px)
        lines = rendering.MaterialRecord()
        lines.shader = "unlitLine"
        drawn_as_lines = []
        for name, geom in _open3d_geometries(scene, shift):
            renderer.scene.add_geometry(name, geom, points if name == "cloud" else lines)
            if name != "cloud":
                drawn_as_lines.append(name)
        cam = renderer.scene.camera
        fit, bearing = scene.fit_points() - shift, scene.side_bearing_deg()
        aspect = canvas[0] / canvas[1]
        for view, (w, h) in sizes.items():
            setup = _widened(view_setup(fit, view, w / h, bearing), (w, h), canvas)
            lines.line_width = setup.line_width(LINE_WIDTH_PX)  # its width follows the view
            for name in drawn_as_lines:
                renderer.scene.modify_geometry_material(name, lines)
            if setup.fov_v_deg > 0:
                cam.set_projection(setup.fov_v_deg, aspect, setup.near, setup.far,
                                   rendering.Camera.FovType.Vertical)
            else:
                half_w = setup.half_h * aspect
                cam.set_projection(rendering.Camera.Projection.Ortho, -half_w, half_w,
                                   -setup.half_h, setup.half_h, setup.near, setup.far)
            cam.look_at(setup.centre, setup.eye, setup.up)
            full = np.asarray(renderer.render_to_image())
            y0, x0 = (canvas[1] - h) // 2, (canvas[0] - w) // 2
            images[view] = np.ascontiguousarray(full[y0:y0 + h, x0:x0 + w, :3], dtype=np.uint8)
        del cam
    finally:
        del renderer
    return images


# --- matplotlib fallback -------------------------------------------------------------------------

def _render_matplotlib(scene: Scene, width: int, height: int, view: str,
                       point_size_px: float) -> NDArray[np.uint8]:
    # heavy: only for the matplotlib fallback
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure  # heavy: as above

    dpi = 100.0
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=BACKGROUND_RGB)
    canvas = FigureCanvasAgg(fig)
    xyz = scene.xyz_enu_m
    colours = point_colours(scene) if len(xyz) else np.zeros((0, 3))
    if len(xyz) > MAX_FALLBACK_POINTS:
        keep = np.random.default_rng(0).choice(len(xyz), MAX_FALLBACK_POINTS, replace=False)
        xyz, colours = xyz[keep], colours[keep]
    cam = scene.camera_enu_m
    s = point_size_px**2
    pts = scene.fit_points()
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = np.maximum(hi - lo, 1e-3) * VIEW_MARGIN / 2
    lo, hi = lo - pad, hi + pad
    if view == "perspective":
        ax = fig.add_subplot(projection="3d")
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=colours, s=s, depthshade=False,
                   linewidths=0)
        ax.plot(cam[:, 0], cam[:, 1], cam[:, 2], "^-", color=CAMERA_RGB, ms=5)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_zlabel("up (m)")
    else:
        # image axes: east and north, or (side view) its right and up
        bearing = scene.side_bearing_deg()
        basis = np.column_stack(view_axes(view, bearing))
        p2, c2, f2 = xyz @ basis, cam @ basis, pts @ basis
        ax = fig.add_subplot()
        ax.scatter(p2[:, 0], p2[:, 1], c=colours, s=s, linewidths=0)
        ax.plot(c2[:, 0], c2[:, 1], "^-", color=CAMERA_RGB, ms=5)
        if len(cam):  # optical axes
            k = scene.frustum_depth_m()
            z = scene.world_from_camera[:, :, 2] @ basis
            ax.quiver(c2[:, 0], c2[:, 1], z[:, 0] * k, z[:, 1] * k, color=CAMERA_RGB,
                      angles="xy", scale_units="xy", scale=1.0)
        lo2, hi2 = f2.min(axis=0), f2.max(axis=0)
        pad2 = np.maximum(hi2 - lo2, 1e-3) * VIEW_MARGIN / 2
        ax.set_xlim(lo2[0] - pad2[0], hi2[0] + pad2[0])
        ax.set_ylim(lo2[1] - pad2[1], hi2[1] + pad2[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(axis_words(bearing + 90.0) if view == "side" else "east (m)")
        ax.set_ylabel("north (m)" if view == "top" else "up (m)")
    ax.set_title(f"fusemap {view} view (matplotlib fallback)")
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[:, :, :3]
    return np.ascontiguousarray(image)


# --- panels --------------------------------------------------------------------------------------

def panel_layout(width: int, height: int) -> dict[str, tuple[int, int, int, int]]:
    """Where each view goes in the panels image: ``{view: (x, y, w, h)}`` in pixels, ``(x, y)``
    the panel's top-left corner.  The perspective view takes the upper left (``PANEL_SPLIT``:
    60 % of the width, 64 % of the height), the top view the upper right, the side view the
    whole width below them; ``PANEL_GAP_PX`` apart."""
    width, height = int(width), int(height)
    if width < MIN_PANELS_PX or height < MIN_PANELS_PX:
        raise ValueError(f"the panels need width >= {MIN_PANELS_PX} and height >= "
                         f"{MIN_PANELS_PX} pixels; got {width}x{height}")
    g = PANEL_GAP_PX
    pw = round(width * PANEL_SPLIT[0])
    th = round(height * PANEL_SPLIT[1])
    return {"perspective": (0, 0, pw, th), "top": (pw + g, 0, width - pw - g, th),
            "side": (0, th + g, width, height - th - g)}


def _nice_length(x: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above ``x`` (> 0)."""
    k = math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**k <= x:
            return m * 10.0**k
    return 10.0**k


def _length_text(m: float) -> str:
    if m >= 1000:
        return f"{m / 1000:g} km"
    if m >= 1:
        return f"{m:g} m"
    if m >= 0.01:
        return f"{m * 100:g} cm"
    return f"{m * 1000:g} mm"


def _font(size: int) -> Any:
    from PIL import ImageFont  # heavy: only when a panel is labelled

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def panel_label(view: str, scene: Scene) -> str:
    """A panel's label: the side view's names where it looks (`Scene.side_bearing_deg`)."""
    return PANEL_LABELS[view].format(bearing=bearing_words(scene.side_bearing_deg()))


def _annotate(image: NDArray[np.uint8], view: str, scene: Scene) -> NDArray[np.uint8]:
    """The panel's label (top left) and, on an orthographic view, a scale bar (bottom left)."""
    from PIL import Image, ImageDraw  # heavy: only when a panel is labelled

    h, w = image.shape[:2]
    pil = Image.fromarray(image)
    draw = ImageDraw.Draw(pil)
    ink = tuple(round(255 * c) for c in LABEL_RGB)
    paper = tuple(round(255 * c) for c in BACKGROUND_RGB)
    size = max(11, min(18, h // 24))
    font = _font(size)
    pad = max(4, size // 2)

    def text(xy: tuple[int, int], words: str) -> None:  # on a patch of background
        box = draw.textbbox(xy, words, font=font)
        draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=paper)
        draw.text(xy, words, fill=ink, font=font)

    text((pad, pad), panel_label(view, scene))
    if view != "perspective":
        lo, hi = scene.bounds()
        setup = view_setup(scene.fit_points() - (lo + hi) / 2, view, w / h,
                           scene.side_bearing_deg())
        m_per_px = 2.0 * setup.half_h / h
        length = _nice_length(0.2 * w * m_per_px)
        bar = length / m_per_px
        y = h - pad - 2
        x0, x1 = pad, pad + round(bar)
        label = _length_text(length)
        right = draw.textbbox((x1 + pad, y - size), label, font=font)[2]
        draw.rectangle((x0 - 3, y - size - 2, right + 3, y + 3), fill=paper)
        draw.line([(x0, y), (x1, y)], fill=ink, width=2)
        for x in (x0, x1):
            draw.line([(x, y - size // 3), (x, y)], fill=ink, width=2)
        draw.text((x1 + pad, y - size), label, fill=ink, font=font)
    return np.asarray(pil, dtype=np.uint8)[:, :, :3]


def _render_views(scene: Scene, sizes: dict[str, tuple[int, int]], point_size_px: float,
                  backend: str) -> tuple[dict[str, NDArray[np.uint8]], str]:
    """Each view of ``sizes`` ({view: (width, height) px}) with ``backend`` ("open3d",
    "matplotlib" or "auto": open3d, else matplotlib with one warning): the images and the
    backend that drew them."""
    if backend in ("auto", "open3d"):
        try:
            return _render_open3d_views(scene, sizes, point_size_px), "open3d"
        except FusemapError as e:
            if backend == "open3d":
                raise
            logger.warning("%s; falling back to a matplotlib render", e)
    return {v: _render_matplotlib(scene, w, h, v, point_size_px)
            for v, (w, h) in sizes.items()}, "matplotlib"


def _render_panels(scene: Scene, width: int, height: int, point_size_px: float,
                   backend: str) -> tuple[NDArray[np.uint8], str]:
    """The three views in one image (`panel_layout`), drawn by one backend (open3d: by one
    renderer, `_render_open3d_views`)."""
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = np.round(np.asarray(PANEL_GAP_RGB) * 255).astype(np.uint8)
    layout = panel_layout(width, height)
    panels, used = _render_views(scene, {v: (w, h) for v, (_, _, w, h) in layout.items()},
                                 point_size_px, backend)
    for view, (x, y, w, h) in layout.items():
        panel = panels[view]
        if used == "open3d":  # the matplotlib figures have titles and axes of their own
            panel = _annotate(panel, view, scene)
        image[y:y + h, x:x + w] = panel
    return image, used


# --- entry points --------------------------------------------------------------------------------

def render_png(source: Path | str | Sequence[Path | str], png_path: Path | str, *,
               width: int | None = None, height: int | None = None, view: str = "panels",
               point_size_px: float = 3.0, backend: str = "auto", mesh: bool = False) -> str:
    """Render the cloud and cameras to a PNG (written atomically), headless.

    Args:
        source: an output folder (its ``cloud.ply`` and ``cameras.geojson``), or the files.
        mesh: draw the folder's ``mesh.ply`` (``fusemap mesh``), shaded, instead of the cloud
            (the matplotlib fallback draws its vertices as points).
        png_path: the image to write.
        width, height: image size in pixels, 16..8192 (64.. for the panels); default
            ``PANELS_SIZE_PX`` for the panels, ``SINGLE_VIEW_SIZE_PX`` for one view.
        view: ``"panels"`` (the three views below in one image, `panel_layout`: view.png),
            ``"perspective"`` (from the south-west, above), ``"top"`` (orthographic, north up)
            or ``"side"`` (orthographic, looking across the cameras' long horizontal axis,
            `Scene.side_bearing_deg`; north when they have none).
        point_size_px: point diameter in pixels.
        backend: ``"open3d"`` (OffscreenRenderer; FusemapError if it cannot start),
            ``"matplotlib"``, or ``"auto"`` (open3d, else matplotlib with a warning).

    Returns:
        The backend that drew the image: ``"open3d"`` or ``"matplotlib"``.
    """
    if view not in VIEWS:
        raise ValueError(f"view {view!r} is not one of {', '.join(VIEWS)}")
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
    default_w, default_h = PANELS_SIZE_PX if view == "panels" else SINGLE_VIEW_SIZE_PX
    width = default_w if width is None else int(width)
    height = default_h if height is None else int(height)
    for name, v in (("width", width), ("height", height)):
        if not 16 <= v <= 8192:
            raise ValueError(f"{name} {v} out of range: 16 <= {name} <= 8192 pixels")
    if view == "panels":
        panel_layout(width, height)  # the size is checked before anything is read
    # a mesh is drawn as its shaded surface samples: open3d 0.20's offscreen renderer (Filament
    # on llvmpipe) can spin for good on a triangle mesh (measured: `fusemap view --mesh --png`
    # of a 40k-triangle street, both cores busy for minutes)
    scene = shaded_samples(load_scene(source, mesh=mesh))
    if view == "panels":
        image, used = _render_panels(scene, width, height, point_size_px, backend)
    else:
        images, used = _render_views(scene, {view: (width, height)}, point_size_px, backend)
        image = images[view]
    if image.shape[:2] != (height, width):
        raise FusemapError(f"{used} drew {image.shape[1]}x{image.shape[0]} pixels, not "
                           f"{width}x{height}")
    from matplotlib.image import imsave  # heavy: only when a PNG is written

    buf = io.BytesIO()
    imsave(buf, image, format="png")
    atomic_write(Path(png_path), buf.getvalue())
    return used


def show(out_dir: Path | str | Sequence[Path | str], mesh: bool = False) -> None:
    """Open an interactive open3d window on the cloud (or ``mesh.ply``) and cameras (needs a
    display)."""
    import open3d as o3d  # heavy: only when open3d draws

    scene = load_scene(out_dir, mesh=mesh)
    lo, hi = scene.bounds()
    geoms = [g for _, g in _open3d_geometries(scene, (lo + hi) / 2)]
    o3d.visualization.draw_geometries(geoms, window_name="fusemap")


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null for the duration (C++ libraries print there)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
