"""pipeline.view: headless PNG renders of a synthetic out/ folder written by pipeline.export."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from matplotlib.image import imread

from pipeline import export, view
from pipeline.errors import BadInputError, FusemapError

min_pixel_std = 5.0
min_fraction_not_background = 0.01
min_camera_pixels = 20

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
    export.write_ply(tmp_path / "cloud.ply", xyz, rgb, ORIGIN)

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
    data = export.cameras_geojson([f"IMG_{i}.jpg" for i in range(n)], 1.7e9 + np.arange(n),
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
        view._render_open3d(view.Scene(np.zeros((1, 3)), None, np.zeros((0, 3)),
                                       np.zeros((0, 3, 3)), None), 32, 32, "top", 1.0)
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
    _check_image(png, 1280, 960)


@pytest.mark.parametrize("view_name", ["perspective", "top"])
def test_render_png_matplotlib(out_dir, tmp_path, view_name):
    png = tmp_path / "mpl.png"
    assert view.render_png(out_dir, png, width=480, height=360, view=view_name,
                           backend="matplotlib") == "matplotlib"
    _check_image(png, 480, 360)


def test_render_png_falls_back(out_dir, tmp_path, monkeypatch, caplog):
    def no_vulkan(*args, **kwargs):
        raise FusemapError("open3d's OffscreenRenderer is unavailable (simulated)")

    monkeypatch.setattr(view, "_render_open3d", no_vulkan)
    png = tmp_path / "fallback.png"
    with caplog.at_level(logging.WARNING, logger="pipeline.view"):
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
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BadInputError, match="nothing to show"):
        view.render_png(empty, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
