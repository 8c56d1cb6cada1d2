"""pipeline.outputs.view: headless PNG renders of synthetic out/ folders written by
pipeline.outputs.ply and .geojson: one
view, and view.png's three panels; frusta sized to the scene from a 5 cm object to an 800 m
survey."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from matplotlib.image import imread

from pipeline.errors import BadInputError, FusemapError
from pipeline.outputs import geojson, ply, view, view_scene

min_pixel_std = 5.0
min_fraction_not_background = 0.01
min_camera_pixels = 20
#: in each panel of view.png: the cloud covers at least this share of the panel's pixels, the
#: frusta at most this share, and at most this many frustum pixels per cloud pixel
min_cloud_share = 0.04
max_frusta_share = 0.10
max_frusta_per_cloud_pixel = 0.35

ORIGIN = {"lat_deg": 55.7, "lon_deg": 13.19, "h_m": 70.0}


@pytest.fixture
def out_dir(tmp_path, rng):
    """cloud.ply: a grey ground grid and a green-blue box (no red, so red pixels are cameras);
    cameras.geojson: eight cameras on a ring looking at the box."""
    g = np.linspace(-5.0, 5.0, 31)
    gx, gy = np.meshgrid(g, g)
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    box = rng.uniform([-1.0, -1.0, 0.0], [1.0, 1.0, 2.0], size=(3000, 3))
    xyz = np.vstack([ground, box]) + [40.0, -25.0, 3.0]
    rgb = np.vstack([np.full((len(ground), 3), 110),
                     np.column_stack([np.full(len(box), 20), 60 + 90 * box[:, 0] ** 2,
                                      100 + 70 * box[:, 2]])]).astype(np.uint8)
    ply.write_ply(tmp_path / "cloud.ply", xyz, rgb, ORIGIN)

    n = 8
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    target = np.array([40.0, -25.0, 4.0])
    centres = target + np.column_stack([6 * np.cos(a), 6 * np.sin(a), np.full(n, 0.5)])
    R = []
    for c in centres:  # COLMAP axes: z toward the target, x right, y down
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R.append(np.column_stack([x, np.cross(z, x), z]))
    data = geojson.cameras_geojson([f"IMG_{i}.jpg" for i in range(n)], 1.7e9 + np.arange(n),
                                  centres, np.array(R), np.full((n, 3), 0.5), ORIGIN)
    (tmp_path / "cameras.geojson").write_bytes(data)
    return tmp_path


def _check_image(path, width, height):
    img = imread(path)
    assert img.shape[:2] == (height, width)
    rgb = np.round(img[:, :, :3] * 255).astype(int)
    assert rgb.std() > min_pixel_std
    background = np.round(np.array(view.BACKGROUND_RGB) * 255).astype(int)
    assert np.any(rgb != background, axis=2).mean() > min_fraction_not_background
    return rgb


def _open3d_or_skip():
    try:
        view._render_open3d_views(view_scene.Scene(np.zeros((1, 3)), None, np.zeros((0, 3)),
                                             np.zeros((0, 3, 3)), None), {"top": (32, 32)}, 1.0)
    except FusemapError as e:
        pytest.skip(f"no headless open3d renderer here: {e}")


@pytest.mark.parametrize(("view_name", "width", "height"),
                         [("perspective", 640, 480), ("top", 400, 300), ("side", 320, 400)])
def test_render_png_open3d(out_dir, tmp_path, view_name, width, height):
    _open3d_or_skip()
    png = tmp_path / f"{view_name}.png"
    used = view.render_png(out_dir, png, width=width, height=height, view=view_name,
                           backend="open3d")
    assert used == "open3d"
    rgb = _check_image(png, width, height)
    camera_red = (rgb[:, :, 0] > 150) & (rgb[:, :, 1] < 80) & (rgb[:, :, 2] < 80)
    assert camera_red.sum() >= min_camera_pixels  # the frusta are drawn


def test_render_png_from_files_default_size(out_dir, tmp_path):
    _open3d_or_skip()
    png = tmp_path / "cloud.png"
    view.render_png([out_dir / "cloud.ply", out_dir / "cameras.geojson"], png)
    _check_image(png, *view.PANELS_SIZE_PX)
    view.render_png(out_dir, png, view="top")
    _check_image(png, *view.SINGLE_VIEW_SIZE_PX)


@pytest.mark.parametrize("view_name", ["perspective", "top"])
def test_render_png_matplotlib(out_dir, tmp_path, view_name):
    png = tmp_path / "mpl.png"
    assert view.render_png(out_dir, png, width=480, height=360, view=view_name,
                           backend="matplotlib") == "matplotlib"
    _check_image(png, 480, 360)


def test_render_png_falls_back(out_dir, tmp_path, monkeypatch, caplog):
    def no_vulkan(*args, **kwargs):
        raise FusemapError("open3d's OffscreenRenderer is unavailable (simulated)")

    monkeypatch.setattr(view, "_render_open3d_views", no_vulkan)
    png = tmp_path / "fallback.png"
    with caplog.at_level(logging.WARNING, logger="pipeline.outputs.view"):
        assert view.render_png(out_dir, png, width=320, height=240, view="side") == "matplotlib"
    assert "falling back" in caplog.text
    _check_image(png, 320, 240)
    with pytest.raises(FusemapError, match="simulated"):
        view.render_png(out_dir, png, width=320, height=240, backend="open3d")


def test_render_png_bad_input(out_dir, tmp_path):
    with pytest.raises(ValueError, match="view 'front'"):
        view.render_png(out_dir, tmp_path / "x.png", view="front")
    with pytest.raises(ValueError, match="16 <= width <= 8192"):
        view.render_png(out_dir, tmp_path / "x.png", width=4)
    with pytest.raises(ValueError, match="panels need width >= 64"):
        view.render_png(out_dir, tmp_path / "x.png", width=300, height=40)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BadInputError, match="nothing to show"):
        view.render_png(empty, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


# --- view.png: three panels, frusta sized to the scene -------------------------------------------

def _look_at(centres, target):
    """COLMAP world_from_camera rotations of cameras at ``centres`` looking at ``target``."""
    R = []
    for c in centres:
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R.append(np.column_stack([x, np.cross(z, x), z]))
    return np.array(R)


def _write_scene(folder, xyz, rgb, centres, R):
    folder.mkdir(parents=True, exist_ok=True)
    ply.write_ply(folder / "cloud.ply", xyz, rgb, ORIGIN)
    n = len(centres)
    data = geojson.cameras_geojson([f"IMG_{i:04d}.jpg" for i in range(n)],
                                  1.7e9 + np.arange(n), centres, R, np.full((n, 3), 0.5), ORIGIN)
    (folder / "cameras.geojson").write_bytes(data)
    return folder


def _object_scan(rng, scale, n_cameras):
    """A statue (a blue blob) on a green ground disc, photographed from a ring of cameras, the
    whole scaled by ``scale`` (1: ground 8 m across, ring 10 m across)."""
    disc = rng.uniform(-1.0, 1.0, size=(6000, 2))
    disc = disc[np.linalg.norm(disc, axis=1) < 1.0] * 4.0
    ground = np.column_stack([disc, rng.normal(0.0, 0.02, len(disc))])
    body = rng.normal(size=(6000, 3)) * [0.8, 0.8, 1.2] + [0.0, 0.0, 1.5]
    rgb = np.vstack([np.tile([40, 150, 70], (len(ground), 1)),
                     np.column_stack([np.full(len(body), 30), 90 + 40 * np.tanh(body[:, 0]),
                                      np.clip(120 + 50 * body[:, 2], 0, 255)])])
    a = np.linspace(0.0, 2 * np.pi, n_cameras, endpoint=False)
    centres = np.column_stack([5 * np.cos(a), 5 * np.sin(a), np.full(n_cameras, 1.6)])
    R = _look_at(centres, np.array([0.0, 0.0, 1.2]))
    shift = np.array([12.0, -7.0, 2.0])
    return ((np.vstack([ground, body]) + shift) * scale, rgb.astype(np.uint8),
            (centres + shift) * scale, R)


def _survey(rng, side_m=800.0, grid=12, height_m=120.0):
    """A drone survey: rolling green ground with blue buildings 10-40 m tall, nadir cameras at
    ``height_m`` on a lawnmower grid (12 x 12: 61 m apart)."""
    g = rng.uniform(-side_m / 2, side_m / 2, size=(60000, 2))
    z = 12 * np.sin(g[:, 0] / 90) * np.cos(g[:, 1] / 130)
    buildings = np.vstack([rng.uniform([-15, -15, 0], [15, 15, hh], size=(800, 3)) + [cx, cy, 0]
                           for cx, cy, hh in rng.uniform([-300, -300, 10], [300, 300, 40],
                                                         size=(25, 3))])
    xyz = np.vstack([np.column_stack([g, z]), buildings])
    rgb = np.vstack([np.column_stack([np.full(len(g), 60), 120 + 4 * z, np.full(len(g), 60)]),
                     np.tile([40, 90, 170], (len(buildings), 1))]).astype(np.uint8)
    s = np.linspace(-side_m * 0.42, side_m * 0.42, grid)
    centres = np.array([[x, y, height_m] for j, y in enumerate(s)
                        for x in (s if j % 2 == 0 else s[::-1])])
    nadir = np.column_stack([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    return xyz, rgb, centres, np.tile(nadir, (len(centres), 1, 1))


SCENES = {
    # a 5 cm object ringed by 72 photos 2 mm apart (a fixed 1 cm frustum would hide it)
    "tiny": lambda rng: _object_scan(rng, 0.005, 72),
    "statue": lambda rng: _object_scan(rng, 1.0, 8),
    # 144 nadir photos over 800 m (a frustum of a fixed share of the scene would cover it)
    "large": _survey,
}


def _panel_pixels(png, width, height):
    """{view: (cloud share, frusta share, frusta pixels per cloud pixel)} of a panels image.
    Cloud pixels are green or blue (the scenes have no grey, red or orange points); frustum
    pixels are CAMERA_RGB red."""
    img = imread(png)
    assert img.shape[:2] == (height, width)
    rgb = np.round(img[:, :, :3] * 255).astype(int)
    out = {}
    for name, (x, y, w, h) in view.panel_layout(width, height).items():
        p = rgb[y:y + h, x:x + w]
        r, g, b = p[..., 0], p[..., 1], p[..., 2]
        cloud = (np.maximum(g, b) - r) > 40
        red = (r > 150) & (g < 80) & (b < 80)
        out[name] = (cloud.mean(), red.mean(), red.sum() / max(cloud.sum(), 1))
    return out


def test_panel_layout_tiles_the_image():
    for width, height in ((1600, 1000), (640, 480), (64, 64), (3001, 997)):
        layout = view.panel_layout(width, height)
        assert list(layout) == ["perspective", "top", "side"]
        covered = np.zeros((height, width), dtype=int)
        for x, y, w, h in layout.values():
            assert w >= 16 and h >= 16 and x + w <= width and y + h <= height
            covered[y:y + h, x:x + w] += 1
        assert covered.max() == 1  # no overlap
        assert (covered == 0).mean() < 0.02 + 2 * view.PANEL_GAP_PX / min(width, height)
    persp, top, side = view.panel_layout(1600, 1000).values()
    assert persp[:2] == (0, 0) and top[1] == 0 and top[0] > persp[2]  # top view to its right
    assert side[1] > persp[3] and side[2] == 1600  # side view below, the whole width
    with pytest.raises(ValueError, match="width >= 64"):
        view.panel_layout(63, 500)


def test_view_png_has_three_panels(out_dir, tmp_path):
    _open3d_or_skip()
    width, height = 1200, 750
    png = tmp_path / "view.png"
    assert view.render_png(out_dir, png, width=width, height=height) == "open3d"
    rgb = _check_image(png, width, height)
    gap = np.round(np.array(view.PANEL_GAP_RGB) * 255).astype(int)
    background = np.round(np.array(view.BACKGROUND_RGB) * 255).astype(int)
    ink = np.round(np.array(view.LABEL_RGB) * 255).astype(int)
    layout = view.panel_layout(width, height)
    (px, py, pw, ph), (tx, _, _, _), (_, sy, _, _) = layout.values()
    assert np.all(rgb[:ph, pw:tx] == gap)  # between the perspective and the top view
    assert np.all(rgb[ph:sy, :] == gap)  # above the side view
    for name, (x, y, w, h) in layout.items():
        panel = rgb[y:y + h, x:x + w]
        assert np.any(panel != background, axis=2).mean() > min_fraction_not_background, name
        camera_red = (panel[:, :, 0] > 150) & (panel[:, :, 1] < 80) & (panel[:, :, 2] < 80)
        assert camera_red.sum() >= min_camera_pixels, name
        corner = panel[:h // 8, :w // 3]  # the label
        assert (np.abs(corner - ink).max(axis=2) < 30).sum() > 20, name


@pytest.mark.parametrize("scene", list(SCENES))
def test_frusta_sized_to_the_scene(tmp_path, rng, scene):
    _open3d_or_skip()
    folder = _write_scene(tmp_path / scene, *SCENES[scene](rng))
    width, height = 1200, 750
    png = tmp_path / f"{scene}.png"
    view.render_png(folder, png, width=width, height=height, backend="open3d")
    for name, (cloud, frusta, per_cloud_pixel) in _panel_pixels(png, width, height).items():
        assert cloud >= min_cloud_share, (scene, name, cloud)
        assert 0 < frusta <= max_frusta_share, (scene, name, frusta)
        assert per_cloud_pixel <= max_frusta_per_cloud_pixel, (scene, name, per_cloud_pixel)


def _scene(rng, which, scale=1.0):
    xyz, rgb, centres, R = SCENES[which](rng)
    return view_scene.Scene(xyz * scale, rgb, centres * scale, R, ORIGIN)


def test_frustum_depth_follows_the_scene():
    for which in SCENES:
        base = _scene(np.random.default_rng(3), which)
        depth = base.frustum_depth_m()
        # the same scene in other units: the frusta scale with it
        for scale in (1e-3, 1e4):
            scaled = _scene(np.random.default_rng(3), which, scale)
            assert scaled.frustum_depth_m() == pytest.approx(depth * scale, rel=1e-9)
        # never more than the shares of the cloud, of the cameras' spread and spacing
        assert depth <= view_scene.FRUSTUM_CLOUD_FRACTION * base.cloud_extent_m() * (1 + 1e-12)
        assert depth <= view_scene.FRUSTUM_SPREAD_FRACTION * base.camera_spread_m() * (1 + 1e-12)
        assert depth <= view_scene.FRUSTUM_SPACING_FRACTION * base.camera_spacing_m() * (1 + 1e-12)
        # and so neighbouring frusta (base 2 x depth x tan x aspect wide) do not touch
        width = 2 * depth * view_scene.FRUSTUM_TAN_HALF_HEIGHT * view_scene.FRUSTUM_ASPECT
        assert width < base.camera_spacing_m()
    survey = _scene(np.random.default_rng(3), "large")
    assert survey.camera_spacing_m() == pytest.approx(800 * 0.84 / 11)
    # no cameras to compare with: a share of the cloud; one camera, no cloud: 1 m
    lone = view_scene.Scene(survey.xyz_enu_m, None, survey.camera_enu_m[:1],
                      survey.world_from_camera[:1], ORIGIN)
    assert lone.frustum_depth_m() == pytest.approx(
        view_scene.FRUSTUM_CLOUD_FRACTION * survey.cloud_extent_m())
    alone = view_scene.Scene(np.zeros((0, 3)), None, np.zeros((1, 3)), np.eye(3)[None], ORIGIN)
    assert alone.frustum_depth_m() == 1.0
    # cameras at the same place (a tripod) are no spacing
    tripod = view_scene.Scene(survey.xyz_enu_m, None, np.zeros((5, 3)),
                              np.tile(np.eye(3), (5, 1, 1)),
                              ORIGIN)
    assert tripod.camera_spacing_m() == 0.0 and tripod.frustum_depth_m() > 0


def test_view_png_matplotlib_panels(out_dir, tmp_path, monkeypatch, caplog):
    png = tmp_path / "mpl.png"
    assert view.render_png(out_dir, png, width=900, height=600, backend="matplotlib") \
        == "matplotlib"
    _check_image(png, 900, 600)

    def no_vulkan(*args, **kwargs):
        raise FusemapError("open3d's OffscreenRenderer is unavailable (simulated)")

    monkeypatch.setattr(view, "_render_open3d_views", no_vulkan)
    with caplog.at_level(logging.WARNING, logger="pipeline.outputs.view"):
        assert view.render_png(out_dir, png, width=900, height=600) == "matplotlib"
    assert caplog.text.count("falling back") == 1  # once, not once a panel
    _check_image(png, 900, 600)


def _street(tmp_path, bearing_deg: float):
    """A street 100 m long toward ``bearing_deg`` (clockwise from north): a facade on each
    side 6 m off, cameras every 5 m along its middle looking along it."""
    rng = np.random.default_rng(5)
    b = np.radians(bearing_deg)
    along, across = np.array([np.sin(b), np.cos(b), 0.0]), np.array([np.cos(b), -np.sin(b), 0.0])
    s = rng.uniform(0.0, 100.0, 20000)
    side = rng.choice([-6.0, 6.0], s.size)
    xyz = (s[:, None] * along + side[:, None] * across
           + rng.uniform(0.0, 8.0, s.size)[:, None] * [0.0, 0.0, 1.0])
    rgb = np.column_stack([np.full(s.size, 20), np.full(s.size, 120), np.full(s.size, 200)])
    t = np.arange(0.0, 100.0, 5.0)
    centres = t[:, None] * along + [0.0, 0.0, 1.5]
    z = along
    x = np.cross(z, [0.0, 0.0, 1.0])
    R = np.tile(np.column_stack([x, np.cross(z, x), z]), (len(t), 1, 1))
    return _write_scene(tmp_path, xyz, rgb.astype(np.uint8), centres, R)


def test_side_view_looks_across_the_cameras_long_axis(tmp_path, out_dir, monkeypatch):
    """A street walked toward N 20 W is seen from the side along its length (looking N 70 E,
    the label says so), not end on as a view looking north would; cameras on a ring have no
    long axis and the side view looks north."""
    assert view_scene.load_scene(out_dir).side_bearing_deg() == 0.0
    assert view.panel_label("side", view_scene.load_scene(out_dir)) == "side (looking north)"
    for walk, look in ((-20.0, 70.0), (0.0, 90.0), (90.0, 0.0), (45.0, -45.0)):
        scene = view_scene.load_scene(_street(tmp_path / f"s{walk:g}", walk))
        assert scene.side_bearing_deg() == look, walk
    folder = tmp_path / "s-20"
    assert view.panel_label("side", view_scene.load_scene(folder)) == "side (looking N 70° E)"
    # the cameras' 95 m lie across the image, not in its depth; looking north, 32 m would
    scene = view_scene.load_scene(folder)
    for bearing, spread in ((scene.side_bearing_deg(), 95.0), (0.0, 95.0 * np.sin(np.radians(20)))):
        look, right = view_scene.side_axes(bearing)
        assert np.ptp(scene.camera_enu_m @ right) == pytest.approx(spread, abs=0.5)
        assert np.ptp(scene.camera_enu_m @ look) == pytest.approx(
            np.sqrt(95.0**2 - spread**2), abs=0.5)
        setup = view_scene.view_setup(scene.fit_points(), "side", 3.0, bearing)
        assert setup.half_h * 3.0 >= spread / 2  # the panel holds them
    _open3d_or_skip()
    png = tmp_path / "street.png"
    view.render_png(folder, png, width=1200, height=750, backend="open3d")
    _check_image(png, 1200, 750)
