"""HEIC (pipeline.photos.heic, pillow-heif) against the JPEG of the same shot, its orientations,
damaged files, and its JPEG copy for SfM (pipeline.photos.write.heif_to_jpeg)."""

from __future__ import annotations

import dataclasses
import shutil
from datetime import datetime, timedelta, timezone
from pathlib import Path

import cv2
import numpy as np
import piexif
import pillow_heif
import pytest
from photo_samples import (
    RDF,
    dji_packet_attributes,
    jpeg_bytes,
    rewrite_exif,
    time_atol_s,
)

from pipeline.errors import BadInputError
from pipeline.photos import (
    heif_to_jpeg,
    is_heif,
    list_photos,
    read_photo_meta,
    write_photo_exif,
)

#: HEVC at this quality changes a pixel by a few levels on average
heic_pixel_atol = 6.0
WALK = Path(__file__).resolve().parents[3] / "sample_projects" / "walk" / "images"


def stored_pixels(path: Path) -> np.ndarray:
    """A JPEG's stored grid (EXIF orientation not applied), RGB."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    assert img is not None
    return np.ascontiguousarray(img[..., ::-1])


def write_heic(path: Path, rgb: np.ndarray, exif: bytes | None = None,
               xmp: bytes | None = None) -> Path:
    """A HEIC as an iPhone writes one: the sensor's grid, an irot/imir from the EXIF
    Orientation (libheif writes it), the EXIF and the XMP."""
    heif = pillow_heif.from_bytes("RGB", (rgb.shape[1], rgb.shape[0]), rgb.tobytes())
    if exif is not None:
        heif.info["exif"] = exif
    if xmp is not None:
        heif.info["xmp"] = xmp
    heif.save(path, quality=95)
    return path


def test_heic_round_trip_against_the_jpeg(tmp_path: Path) -> None:
    src = WALK / "IMG_0001.jpg"
    if not src.exists():
        pytest.skip(f"sample photo {src} not available")
    # the sample's pixels with an iPhone's EXIF: portrait (Orientation 6), no OffsetTime (the
    # zone is inferred from the GPS time), focal lengths, GPS with accuracy
    jpeg = tmp_path / "IMG_0001.jpg"
    local = datetime(2024, 7, 1, 9, 30, 15, 250_000, tzinfo=timezone(timedelta(hours=-7)))
    write_photo_exif(src, jpeg, lat_deg=37.7749295, lon_deg=-122.4194155, alt_m=16.5,
                     gps_accuracy_m=4.7, capture_time=local, orientation=6,
                     focal_length_mm=6.86, focal_length_35mm=24, make="Apple",
                     model="iPhone 15 Pro", compass_deg=201.25)
    rewrite_exif(jpeg, lambda e: [e["Exif"].pop(t, None) for t in (
        piexif.ExifIFD.OffsetTime, piexif.ExifIFD.OffsetTimeOriginal,
        piexif.ExifIFD.OffsetTimeDigitized)])
    jmeta = read_photo_meta(jpeg)
    assert jmeta.orientation == 6 and jmeta.time_source == "DateTimeOriginal+offset from GPS time"
    heic = write_heic(tmp_path / "IMG_0001.HEIC", stored_pixels(jpeg),
                      exif=piexif.dump({k: v for k, v in piexif.load(str(jpeg)).items()
                                        if k != "thumbnail"}),
                      xmp=dji_packet_attributes())
    assert is_heif(heic) and not is_heif(jpeg)
    hmeta = read_photo_meta(heic)
    assert hmeta.file_format == "heif" and jmeta.file_format == "jpeg"
    # the same photo: time, GPS, focal, orientation, size (the stored grid), notes
    for f in ("width", "height", "orientation", "time_unix_s", "time_source", "lat_deg",
              "lon_deg", "alt_m", "gps_accuracy_m", "focal_length_mm", "focal_length_35mm",
              "focal_px", "make", "model", "compass_deg", "compass_source"):
        assert getattr(hmeta, f) == getattr(jmeta, f), f
    assert (hmeta.width, hmeta.height) == (640, 480)  # not the upright 480 x 640 libheif shows
    assert abs(hmeta.time_unix_s - local.timestamp()) <= time_atol_s
    assert hmeta.warnings == jmeta.warnings
    assert hmeta.gimbal_pitch_deg == -89.9 and hmeta.attitude_source == "drone-dji XMP"

    # the JPEG copy SfM reads: the stored grid with the EXIF, so it reads as the JPEG does
    copy = tmp_path / "copy" / "IMG_0001.HEIC"  # the same name: pycolmap reads by content
    copy.parent.mkdir()
    heif_to_jpeg(heic, copy)
    cmeta = read_photo_meta(copy)
    assert cmeta.file_format == "jpeg"
    for f in ("width", "height", "orientation", "time_unix_s", "lat_deg", "lon_deg",
              "focal_px", "make", "model"):
        assert getattr(cmeta, f) == getattr(jmeta, f), f
    diff = np.abs(stored_pixels(copy).astype(float) - stored_pixels(jpeg)).mean()
    assert diff < heic_pixel_atol
    assert sorted(p.name for p in copy.parent.iterdir()) == ["IMG_0001.HEIC"]  # no temp files


@pytest.mark.parametrize("orientation", range(1, 9))
def test_heic_orientations(tmp_path: Path, rng: np.random.Generator, orientation: int) -> None:
    """Each EXIF orientation: libheif shows the photo turned by its irot/imir; the metadata
    report the sensor's grid and the flag, and the JPEG copy holds the grid again."""
    rgb = np.zeros((48, 64, 3), np.uint8)  # the sensor's grid: a bright block top-left
    rgb[:16, :16] = 255
    rgb[:16, 16:32, 1] = 255
    heic = write_heic(tmp_path / "p.heic", rgb, exif=piexif.dump(
        {"0th": {piexif.ImageIFD.Orientation: orientation, piexif.ImageIFD.Make: b"Apple"},
         "Exif": {}, "GPS": {}}))
    meta = read_photo_meta(heic)
    assert (meta.width, meta.height, meta.orientation) == (64, 48, orientation)
    assert meta.make == "Apple"
    assert meta.warnings == ["no focal length in EXIF: focal_px unknown",
                             "no usable GPS position in the photo",
                             "no DateTimeOriginal and no other capture time in the photo"]
    copy = tmp_path / "p.jpg"
    heif_to_jpeg(heic, copy)
    assert piexif.load(str(copy))["0th"][piexif.ImageIFD.Orientation] == orientation
    assert np.abs(stored_pixels(copy).astype(float) - rgb).mean() < heic_pixel_atol


def test_heic_orientation_from_the_container(tmp_path: Path) -> None:
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:10] = 200
    tiff_orientation = (b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF ' + RDF.encode()
                        + b'><rdf:Description xmlns:tiff="http://ns.adobe.com/tiff/1.0/" '
                        b'tiff:Orientation="6"/></rdf:RDF></x:xmpmeta>')
    # EXIF says 1 but the container rotates (libheif took the XMP's 6): the container wins
    heic = write_heic(tmp_path / "a.heic", rgb, xmp=tiff_orientation, exif=piexif.dump(
        {"0th": {piexif.ImageIFD.Orientation: 1}, "Exif": {}, "GPS": {}}))
    meta = read_photo_meta(heic)
    assert (meta.width, meta.height, meta.orientation) == (64, 48, 6)
    assert any("EXIF Orientation 1 disagrees with the HEIF's own rotation" in w
               for w in meta.warnings)
    # no EXIF at all: the orientation from the container, said so
    heic = write_heic(tmp_path / "b.heic", rgb, xmp=tiff_orientation)
    meta = read_photo_meta(heic)
    assert (meta.width, meta.height, meta.orientation) == (64, 48, 6)
    assert any("no EXIF in the file" in w for w in meta.warnings)
    assert any("6 from the HEIF's own rotation" in w for w in meta.warnings)
    copy = tmp_path / "b.jpg"
    heif_to_jpeg(heic, copy)
    assert read_photo_meta(copy).orientation == 6
    assert np.abs(stored_pixels(copy).astype(float) - rgb).mean() < heic_pixel_atol


def test_list_photos_takes_heic_by_content(tmp_path: Path, rng: np.random.Generator) -> None:
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    write_heic(tmp_path / "IMG_0002.HEIC", rgb)
    write_heic(tmp_path / "export.dat", rgb)  # a HEIC by content, whatever its name
    (tmp_path / "IMG_0001.jpg").write_bytes(jpeg_bytes(rng))
    (tmp_path / "clip.mov").write_bytes(b"\x00\x00\x00\x14ftypqt  \x00\x00\x00\x00qt  ")
    (tmp_path / "fake.heic").write_text("not really a HEIC\n")
    photos, skipped = list_photos(tmp_path)
    assert [p.name for p in photos] == ["IMG_0001.jpg", "IMG_0002.HEIC", "export.dat"]
    assert [s.split(":")[0] for s in skipped] == ["clip.mov", "fake.heic"]
    assert all("nor HEIC/HEIF" in s for s in skipped)


@pytest.mark.parametrize("cut", [0.3, 0.7])
def test_damaged_heic(tmp_path: Path, rng: np.random.Generator, cut: float) -> None:
    good = write_heic(tmp_path / "good.heic", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    data = good.read_bytes()
    path = tmp_path / "cut.heic"
    path.write_bytes(data[:int(len(data) * cut)])
    assert not read_photo_meta(good).warnings[0].startswith("HEIF structure")
    try:
        meta = read_photo_meta(path)  # the header may still be whole ...
    except BadInputError as e:  # ... else a one-line BadInputError naming the file
        assert "cut.heic" in str(e) and "HEIC/HEIF" in str(e) and "\n" not in str(e)
        return
    assert (meta.width, meta.height) == (64, 48)
    assert any(w.startswith("HEIF structure: box 'mdat'") and "truncated" in w
               for w in meta.warnings)
    with pytest.raises(BadInputError, match="cut.heic.*HEIC/HEIF"):
        heif_to_jpeg(path, tmp_path / "copy.jpg")  # ... and then the pixels cannot decode
    assert not (tmp_path / "copy.jpg").exists()


def test_heic_photos_through_sfm(tmp_path: Path) -> None:
    """A mixed folder through pycolmap: the HEIC photos are read from JPEG copies (cached) and
    come out under their own names."""
    from pipeline.cache import StageCache
    from pipeline.stages import sfm

    names = sorted(p.name for p in WALK.glob("IMG_*.jpg"))[:8] if WALK.exists() else []
    if len(names) < 8:
        pytest.skip("sample_projects/walk missing")
    images = tmp_path / "images"
    images.mkdir()
    used = []
    for i, name in enumerate(names):
        if i % 2:
            exif = piexif.dump({k: v for k, v in piexif.load(str(WALK / name)).items()
                                if k != "thumbnail"})
            used.append(write_heic(images / name.replace(".jpg", ".HEIC"),
                                   stored_pixels(WALK / name), exif=exif).name)
        else:
            shutil.copy(WALK / name, images / name)
            used.append(name)
    used.sort()
    cache = StageCache(tmp_path / "cache")
    options = sfm.SfmOptions(threads=2, mapping_attempts=1)
    res = sfm.run(images, used, tmp_path / "work", options, cache=cache)
    assert res.names == used and not res.unregistered  # every photo, under its own name
    assert {res.reconstruction.images[i].name for i in res.reconstruction.images} == set(used)
    assert len(res.points_xyz) > 100
    focal = {round(f, 6) for f in res.focal_px.values()}
    assert len(focal) == 1  # one camera: the HEIC copies read the same EXIF focal length
    assert sorted(p.name for p in images.iterdir()) == used  # the photos are left alone
    # a rerun with another mapper option reuses the copies and the matches (the seed would
    # not: it seeds the matches' verification too)
    sfm.run(images, used, tmp_path / "work2",
            dataclasses.replace(options, init_min_num_inliers=25), cache=cache)
    assert {"heic", "matches"} <= set(cache.hits)
    # the photos' lines are read from the same copies (a reduced JPEG decode, not the HEIC's
    # full one): the same stored grid, the same pixels within the copy's JPEG coding
    from pipeline.photos.vertical import _stored_grey
    from pipeline.project import Project
    from pipeline.stages import products

    hits = len(cache.hits)
    folder = products.photos_as_read(Project(tmp_path), used, tmp_path / "work3", cache)
    assert folder != images and "heic" in cache.hits[hits:]  # no second conversion
    for n in used[:2]:
        copy, own = _stored_grey(str(folder / n)), _stored_grey(str(images / n))
        assert copy is not None and own is not None and copy.shape == own.shape
        assert np.abs(copy.astype(float) - own).mean() < 3.0
    assert products.photos_as_read(Project(tmp_path), [used[0]], tmp_path / "w4", cache) == \
        images  # no HEIC among them: the project's own folder
