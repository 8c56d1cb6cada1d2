"""Photo metadata (pipeline.photos.exif): writer/reader round trips, the real Lund iPhone photos,
bad and damaged input, a fuzzed real JPEG."""

from __future__ import annotations

import json
import math
import struct
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import cv2
import numpy as np
import piexif
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from photo_samples import (
    LUND_PHOTOS,
    REPO_LUND,
    jpeg_bytes,
    lund_photo,
    rewrite_exif,
    time_atol_s,
)

from pipeline.errors import BadInputError, FusemapError
from pipeline.photos import (
    PhotoMeta,
    list_photos,
    read_photo_meta,
    write_photo_exif,
)

latlon_atol_deg = 1e-7  # D/M/S with seconds to 1e-4" is 1.4e-8 deg
alt_atol_m = 1e-3
focal_atol_mm = 1e-3
accuracy_atol_m = 1e-3
compass_atol_deg = 0.01
lund_lat_deg, lund_lon_deg = 55.70, 13.19
lund_radius_deg = 0.05  # the walk is ~170 m long
lund_heading_disagreement_deg = 93.25  # TrueHeading - MagneticHeading in every Lund photo
fuzz_examples = 200
fuzz_min_examples_run = 150  # hypothesis may stop a little early if it runs out of new inputs


def app1_span(data: bytes) -> tuple[int, int]:
    """(start, end) of the EXIF APP1 payload (the TIFF structure) in a JPEG."""
    pos = 2
    while pos + 4 <= len(data):
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if data[pos + 1] == 0xE1 and data[pos + 4:pos + 10] == b"Exif\x00\x00":
            return pos + 10, pos + 2 + length
        pos += 2 + length
    raise AssertionError("no EXIF APP1 segment")


# ----------------------------------------------------------------------------- round trips
@pytest.mark.parametrize(
    ("lat", "lon", "alt", "offset_h"),
    [(-33.8567844, -70.6482751, -12.345, -7.0),  # south + west, below sea level
     (55.7002916, 13.1947333, 37.25, 2.0),  # north + east
     (-0.0000123, 179.9999999, 0.0, 5.75)],  # near the equator / antimeridian, +05:45
)
def test_round_trip(tmp_path: Path, rng: np.random.Generator, lat: float, lon: float,
                    alt: float, offset_h: float) -> None:
    zone = timezone(timedelta(hours=offset_h))
    local = datetime(2023, 3, 14, 15, 9, 26, 535_000, tzinfo=zone)
    expected_utc = datetime(2023, 3, 14, 15, 9, 26, 535_000) - timedelta(hours=offset_h)
    expected_unix_s = expected_utc.replace(tzinfo=UTC).timestamp()
    out = tmp_path / "photo.jpg"
    description = {"MAPCaptureTime": "1999_01_01_00_00_00_000", "MAPAccelerometerVector":
                   {"x": 0.1, "y": -0.98, "z": 0.05}}
    write_photo_exif(jpeg_bytes(rng), out, lat_deg=lat, lon_deg=lon, alt_m=alt,
                     gps_accuracy_m=4.2, capture_time=local, orientation=6,
                     focal_length_mm=4.25, focal_length_35mm=26, make="Google", model="Pixel 7",
                     compass_deg=123.45, image_description=description)

    meta = read_photo_meta(out)
    assert isinstance(meta, PhotoMeta)
    assert meta.path == str(out)
    assert (meta.width, meta.height) == (64, 48)
    assert abs(meta.lat_deg - lat) <= latlon_atol_deg
    assert abs(meta.lon_deg - lon) <= latlon_atol_deg
    assert abs(meta.alt_m - alt) <= alt_atol_m
    assert abs(meta.time_unix_s - expected_unix_s) <= time_atol_s
    assert meta.time_source == "DateTimeOriginal+OffsetTimeOriginal"
    assert meta.orientation == 6
    assert abs(meta.focal_length_mm - 4.25) <= focal_atol_mm
    assert meta.focal_length_35mm == 26.0
    assert meta.focal_px == pytest.approx(26.0 / math.hypot(36, 24) * math.hypot(64, 48))
    assert (meta.make, meta.model) == ("Google", "Pixel 7")
    assert abs(meta.gps_accuracy_m - 4.2) <= accuracy_atol_m
    assert meta.gps_accuracy_source == "GPSHPositioningError"
    assert abs(meta.compass_deg - 123.45) <= compass_atol_deg
    assert meta.compass_source == "GPSImgDirection (true)"
    assert meta.accel_device_g == (0.1, -0.98, 0.05)
    # the photo as a phone writes it: nothing to fall back on, nothing broken
    assert meta.warnings == []


def test_writer_is_atomic_and_checks_input(tmp_path: Path, rng: np.random.Generator) -> None:
    src = tmp_path / "in.jpg"
    src.write_bytes(jpeg_bytes(rng))
    out = tmp_path / "out.jpg"
    write_photo_exif(src, out, lat_deg=1.0, lon_deg=2.0)
    write_photo_exif(out, out, alt_m=-3.0)  # in place: the old EXIF is replaced, not merged
    meta = read_photo_meta(out)
    assert meta.lat_deg is None and abs(meta.alt_m + 3.0) <= alt_atol_m
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.jpg", "out.jpg"]  # no temp files
    with pytest.raises(ValueError, match="-90 <= lat_deg <= 90"):
        write_photo_exif(src, out, lat_deg=91.0, lon_deg=0.0)
    with pytest.raises(ValueError, match="1 <= orientation <= 8"):
        write_photo_exif(src, out, orientation=9)
    text = tmp_path / "notes.jpg"
    text.write_text("not a jpeg")
    with pytest.raises(BadInputError, match="notes.jpg"):
        write_photo_exif(text, out)


def test_mapillary_json_and_gps_edge_cases(tmp_path: Path, rng: np.random.Generator) -> None:
    out = tmp_path / "p.jpg"
    write_photo_exif(jpeg_bytes(rng), out, lat_deg=0.0, lon_deg=0.0, gps_dop=10.0,
                     focal_length_mm=4.3, make="Apple", image_description='{"MAPCaptureTime": ')
    meta = read_photo_meta(out)
    assert meta.make == "Apple" and meta.focal_length_mm == pytest.approx(4.3)  # EXIF kept
    assert any("does not parse" in w for w in meta.warnings)
    assert meta.lat_deg is None and meta.lon_deg is None
    assert any("(0, 0)" in w for w in meta.warnings)
    assert meta.gps_accuracy_m == pytest.approx(10.0) and meta.gps_accuracy_source == "GPSDOP"
    assert read_photo_meta(out, default_dop_to_m=5.0).gps_accuracy_m == pytest.approx(50.0)
    assert meta.focal_px is None  # no 35 mm equivalent, no sensor size
    assert read_photo_meta(out, sensor_width_mm=4.8).focal_px == pytest.approx(4.3 / 4.8 * 64)

    write_photo_exif(jpeg_bytes(rng), out, compass_deg=10.0, compass_ref="M",
                     image_description={"MAPCompassHeading": {"TrueHeading": 13.5,
                                                              "MagneticHeading": 10.0,
                                                              "AccuracyDegrees": 15}})
    meta = read_photo_meta(out)  # a true heading beats a magnetic one
    assert (meta.compass_deg, meta.compass_source) == (13.5, "MAPCompassHeading.TrueHeading")
    assert meta.compass_accuracy_deg == 15.0

    # the Mapillary Android app: MAPLocalTimeZone "+0200"; no DateTimeOriginal
    write_photo_exif(jpeg_bytes(rng), out, image_description={
        "MAPCaptureTime": "2014_07_31_18_57_43_182", "MAPLocalTimeZone": "+0200"})
    meta = read_photo_meta(out, tz_offset_h=-5)  # the photo's own zone wins over the argument
    expected_unix_s = datetime(2014, 7, 31, 16, 57, 43, 182_000, tzinfo=UTC).timestamp()
    assert abs(meta.time_unix_s - expected_unix_s) <= time_atol_s
    assert meta.time_source == "MAPCaptureTime+MAPLocalTimeZone"

    def year_zero(exif: dict) -> None:
        exif["Exif"][piexif.ExifIFD.DateTimeOriginal] = b"0001:01:01 00:00:00"
        exif["Exif"][piexif.ExifIFD.OffsetTimeOriginal] = b"+14:00"

    rewrite_exif(out, year_zero)
    meta = read_photo_meta(out)  # out of range: falls back to MAPCaptureTime
    assert any("outside 1980..2100" in w for w in meta.warnings)
    assert meta.time_source == "MAPCaptureTime+MAPLocalTimeZone"
    assert any(w.startswith("no usable DateTimeOriginal") for w in meta.warnings + meta.info)


# ----------------------------------------------------------------------------- real photos
@pytest.mark.parametrize("name", LUND_PHOTOS)
def test_lund_iphone_photos(name: str) -> None:
    path = lund_photo(name)
    meta = read_photo_meta(path)
    raw = piexif.load(str(path))
    desc = json.loads(raw["0th"][piexif.ImageIFD.ImageDescription])
    dop_num, dop_den = raw["GPS"][piexif.GPSIFD.GPSDOP]

    assert (meta.width, meta.height) == (1024, 768)
    assert abs(meta.lat_deg - lund_lat_deg) < lund_radius_deg
    assert abs(meta.lon_deg - lund_lon_deg) < lund_radius_deg
    assert abs(meta.lat_deg - float(desc["MAPLatitude"])) < 1e-5  # the app's 6 decimals
    assert meta.alt_m == float(desc["MAPAltitude"])
    assert (meta.make, meta.model) == ("Apple", "iPhone4,1")  # from MAPDevice*, no EXIF Make
    assert meta.orientation == 1
    assert meta.focal_length_mm == pytest.approx(4.3)
    assert meta.focal_length_35mm == 35.0
    assert meta.focal_px == pytest.approx(35.0 / math.hypot(36, 24) * math.hypot(1024, 768))

    # time: MAPCaptureTime is local; MAPLocalTimeZone says "... offset 7200 (Daylight)"
    assert desc["MAPLocalTimeZone"] == "Europe/Stockholm (GMT+2) offset 7200 (Daylight)"
    local = datetime.strptime(desc["MAPCaptureTime"], "%Y_%m_%d_%H_%M_%S_%f")
    expected_unix_s = (local - timedelta(hours=2)).replace(tzinfo=UTC).timestamp()
    assert abs(meta.time_unix_s - expected_unix_s) <= time_atol_s
    assert meta.time_source == "MAPCaptureTime+MAPLocalTimeZone"
    # a zoned Mapillary capture time is as good as EXIF's: a note, not a warning
    assert any("no DateTimeOriginal" in w and "MAPCaptureTime" in w for w in meta.info)
    assert not any("MAPCaptureTime" in w for w in meta.warnings)

    # accuracy: the app's metres, in MAPGPSAccuracyMeters and (the same number) in GPSDOP
    assert meta.gps_accuracy_m in (5.0, 10.0)
    assert meta.gps_accuracy_m == dop_num / dop_den == float(desc["MAPGPSAccuracyMeters"])
    assert meta.gps_accuracy_source == "MAPGPSAccuracyMeters"

    heading = desc["MAPCompassHeading"]
    assert meta.compass_deg == heading["TrueHeading"]
    assert meta.compass_accuracy_deg == heading["AccuracyDegrees"]
    assert meta.compass_source == "MAPCompassHeading.TrueHeading"
    assert heading["TrueHeading"] - heading["MagneticHeading"] == pytest.approx(
        lund_heading_disagreement_deg, abs=0.01)
    assert any("differ by 93 deg" in w for w in meta.warnings)
    vec = desc["MAPAccelerometerVector"]
    assert meta.accel_device_g == (vec["x"], vec["y"], vec["z"])
    assert np.linalg.norm(meta.accel_device_g) == pytest.approx(1.0, abs=0.1)  # gravity, in g


def test_list_photos_on_the_real_folder(tmp_path: Path) -> None:
    lund_photo(LUND_PHOTOS[0])
    photos, skipped = list_photos(REPO_LUND)
    assert [p.name for p in photos] == sorted(LUND_PHOTOS)
    assert sorted(s.split(":")[0] for s in skipped) == ["LICENSE.OpenSfM", "README.md"]


# ----------------------------------------------------------------------------- bad input
def test_no_exif_gives_nones_and_warnings(tmp_path: Path, rng: np.random.Generator) -> None:
    out = tmp_path / "bare.jpg"
    out.write_bytes(jpeg_bytes(rng, 40, 30))
    meta = read_photo_meta(out)
    assert (meta.width, meta.height) == (40, 30)
    assert meta.lat_deg is None and meta.time_unix_s is None and meta.orientation is None
    assert meta.focal_px is None and meta.gps_accuracy_m is None and meta.compass_deg is None
    assert (meta.time_source, meta.gps_accuracy_source) == ("none", "none")
    assert any("no EXIF" in w for w in meta.warnings)


def test_png_and_tiff(tmp_path: Path, rng: np.random.Generator) -> None:
    img = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    for ext in (".png", ".tif"):
        ok, buf = cv2.imencode(ext, img)
        assert ok
        path = tmp_path / f"img{ext}.dat"  # recognised by content, not by name
        path.write_bytes(buf.tobytes())
        meta = read_photo_meta(path)
        assert (meta.width, meta.height) == (30, 20), ext


def test_corrupted_exif_segment_still_returns(tmp_path: Path, rng: np.random.Generator) -> None:
    good = tmp_path / "good.jpg"
    write_photo_exif(jpeg_bytes(rng), good, lat_deg=-33.9, lon_deg=151.2, alt_m=5.0,
                     capture_time=datetime(2020, 1, 2, 3, 4, 5, tzinfo=UTC), make="X" * 50)
    data = good.read_bytes()
    start, end = app1_span(data)
    broken = 0
    for trial in range(40):
        mutated = bytearray(data)
        for i in rng.integers(start, end, 1 + trial % 8):
            mutated[i] ^= 0xFF
        path = tmp_path / f"bad{trial}.jpg"
        path.write_bytes(bytes(mutated))
        meta = read_photo_meta(path)  # never piexif's exceptions
        assert (meta.width, meta.height) == (64, 48)
        broken += bool(meta.warnings)
    assert broken > 0

    # a count that would make piexif build a 4 GB format string: dropped, the rest kept
    tiff = bytearray(data[start:end])
    end_mark = "<" if tiff[:2] == b"II" else ">"
    (ifd0,) = struct.unpack_from(end_mark + "I", tiff, 4)
    (n,) = struct.unpack_from(end_mark + "H", tiff, ifd0)
    for i in range(n):
        at = ifd0 + 2 + 12 * i
        if struct.unpack_from(end_mark + "H", tiff, at)[0] == piexif.ImageIFD.Make:
            struct.pack_into(end_mark + "HI", tiff, at + 2, 1, 0xFFFF_FFF0)  # BYTE x 4G
    path = tmp_path / "huge_count.jpg"
    path.write_bytes(data[:start] + bytes(tiff) + data[end:])
    meta = read_photo_meta(path)
    assert meta.make is None and any("Make is damaged" in w for w in meta.warnings)
    assert meta.lat_deg == pytest.approx(-33.9) and meta.time_source.startswith("DateTimeOriginal")


@pytest.mark.parametrize(
    ("name", "content"),
    [("empty.jpg", b""), ("random.jpg", bytes(range(256)) * 4), ("notes.jpg", b"# my notes\n"),
     ("truncated.jpg", b"\xff\xd8\xff\xe0\x00\x10JFIF"), ("half.png", b"\x89PNG\r\n\x1a\n\x00")],
)
def test_not_an_image_raises(tmp_path: Path, name: str, content: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(BadInputError) as err:
        read_photo_meta(path)
    message = str(err.value)
    assert "\n" not in message and name in message
    assert "remove it" in message  # says what to do
    assert isinstance(err.value, FusemapError)


def test_missing_file_raises(tmp_path: Path) -> None:
    with pytest.raises(BadInputError, match="nowhere.jpg"):
        read_photo_meta(tmp_path / "nowhere.jpg")
    with pytest.raises(BadInputError, match="not found"):
        list_photos(tmp_path / "no_such_dir")


def test_list_photos_reports_non_images(tmp_path: Path, rng: np.random.Generator) -> None:
    (tmp_path / "b_photo.jpg").write_bytes(jpeg_bytes(rng))
    (tmp_path / "a_photo.JPEG").write_bytes(jpeg_bytes(rng))
    (tmp_path / "README.txt").write_text("photos of the street\n")
    (tmp_path / "renamed.jpg").write_text("not really a jpeg\n")
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "masks").mkdir()
    photos, skipped = list_photos(tmp_path)
    assert [p.name for p in photos] == ["a_photo.JPEG", "b_photo.jpg"]
    assert [s.split(":")[0] for s in skipped] == ["README.txt", "empty.png", "masks",
                                                  "renamed.jpg"]
    assert "not a JPEG" in skipped[0] and "empty" in skipped[1]


# ----------------------------------------------------------------------------- fuzzing
def test_mutated_real_jpeg_returns_or_raises_bad_input(tmp_path: Path) -> None:
    data = lund_photo(LUND_PHOTOS[0]).read_bytes()
    path = tmp_path / "mutated.jpg"
    outcomes = {"returned": 0, "BadInputError": 0}

    @settings(max_examples=fuzz_examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(edits=st.lists(st.tuples(st.integers(0, 4095), st.integers(0, 255)), min_size=1,
                          max_size=12),
           cut=st.one_of(st.none(), st.integers(0, 4096)))
    def mutate_and_read(edits: list[tuple[int, int]], cut: int | None) -> None:
        mutated = bytearray(data)
        for at, value in edits:
            mutated[at] = value
        path.write_bytes(bytes(mutated if cut is None else mutated[:cut]))
        try:
            meta = read_photo_meta(path)
        except BadInputError as e:
            assert str(path) in str(e)
            outcomes["BadInputError"] += 1
        else:
            assert isinstance(meta, PhotoMeta) and meta.width and meta.height
            outcomes["returned"] += 1

    mutate_and_read()
    n = sum(outcomes.values())
    print(f"mutated-JPEG fuzzing: {n} examples, {outcomes}")
    assert n >= fuzz_min_examples_run
    assert outcomes["returned"] > 0 and outcomes["BadInputError"] > 0
