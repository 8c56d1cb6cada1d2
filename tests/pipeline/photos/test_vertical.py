"""pipeline.photos.vertical: the up of a photo's vertical lines, on a rendered box of known
pose, and None where there are no lines."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core.rotation import exp_so3
from pipeline.photos.vertical import vertical_up

#: the vanishing point's direction from rendered edges, degrees
max_error_deg = 0.5


def _render_posts(pitch_deg: float, roll_deg: float, f: float = 500.0, w: int = 640,
                  h: int = 480) -> tuple[np.ndarray, np.ndarray]:
    """Vertical posts (white on grey) seen by a camera pitched and rolled: the image and the
    true world up in camera axes."""
    import cv2

    # world: x east, y north, z up; camera looking north, then pitched up and rolled
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # rows: cam axes
    R = exp_so3(np.radians([pitch_deg, 0.0, 0.0])).T @ base
    R = exp_so3(np.radians([0.0, 0.0, roll_deg])).T @ R  # cam_from_world
    img = np.full((h, w), 90, np.uint8)
    for x in np.linspace(-6.0, 6.0, 13):
        for y in (8.0, 12.0):
            p = np.array([[x, y, -3.0], [x, y, 6.0]]) @ R.T
            uv = p[:, :2] / p[:, 2:] * f + [w / 2, h / 2]
            cv2.line(img, tuple(np.rint(uv[0]).astype(int)), tuple(np.rint(uv[1]).astype(int)),
                     230, 3, cv2.LINE_AA)
    return img, R @ [0.0, 0.0, 1.0]


@pytest.mark.parametrize(("pitch", "roll"), [(0.0, 0.0), (15.0, 0.0), (-8.0, 5.0), (25.0, -10.0)])
def test_vertical_up_of_rendered_posts(pitch, roll):
    img, up = _render_posts(pitch, roll)
    got = vertical_up(img, 500.0)
    assert got is not None and got.inliers >= 10
    assert np.degrees(np.arccos(np.clip(got.up @ up, -1, 1))) < max_error_deg


def test_no_lines_no_answer():
    rng = np.random.default_rng(1)
    assert vertical_up(np.full((240, 320), 128, np.uint8), 300.0) is None
    noise = rng.integers(0, 255, (240, 320)).astype(np.uint8)
    assert vertical_up(noise, 300.0) is None


@pytest.mark.parametrize(("pitch", "roll"), [(10.0, 3.0), (-5.0, -4.0)])
def test_vertical_up_of_a_photo_stored_sideways(pitch, roll):
    """Pixels stored a quarter turn round (EXIF orientation 6: up is the camera's -x): the
    verticals run along the rows, found with the flag's up as the hint."""
    img, up = _render_posts(pitch, roll)
    stored = np.ascontiguousarray(np.rot90(img))  # upright (x, y) -> stored (y, -x)
    got = vertical_up(stored, 500.0, up_hint=(-1.0, 0.0, 0.0))
    assert got is not None
    truth = np.array([up[1], -up[0], up[2]])
    assert np.degrees(np.arccos(np.clip(got.up @ truth, -1, 1))) < max_error_deg


def test_a_heic_photo_gives_the_lines_of_its_jpeg(tmp_path):
    """A real street photo (Lund, iPhone 4S) re-encoded as HEIC with its EXIF, as an iPhone
    writes one: photo_lines_up decodes it through pillow-heif in the stored grid (OpenCV
    cannot read HEIC) and finds the up of the JPEG."""
    from pathlib import Path

    import cv2
    import piexif
    pillow_heif = pytest.importorskip("pillow_heif")
    pycolmap = pytest.importorskip("pycolmap")

    from pipeline.photos.exif import read_photo_meta
    from pipeline.photos.vertical import photo_lines_up
    from pipeline.stages.timesync import flag_up

    src = Path(__file__).resolve().parents[2] / "data" / "real" / "mapillary_lund" / "12.jpg"
    if not src.exists():
        pytest.skip(f"real photo {src} not available")
    stored = cv2.imread(str(src), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)[..., ::-1]
    heif = pillow_heif.from_bytes("RGB", (stored.shape[1], stored.shape[0]),
                                  np.ascontiguousarray(stored).tobytes())
    heif.info["exif"] = piexif.dump({k: v for k, v in piexif.load(str(src)).items()
                                     if k != "thumbnail"})
    heic = tmp_path / "12.HEIC"
    heif.save(heic, quality=90)
    meta = read_photo_meta(src)
    assert read_photo_meta(heic).orientation == meta.orientation
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=meta.width, height=meta.height,
                          params=[meta.focal_px, meta.width / 2, meta.height / 2])
    hint = flag_up(meta)
    up_jpeg = photo_lines_up(str(src), cam, hint)
    up_heic = photo_lines_up(str(heic), cam, hint)
    assert up_jpeg is not None and up_heic is not None
    assert np.degrees(np.arccos(np.clip(up_jpeg @ up_heic, -1.0, 1.0))) < 0.5
