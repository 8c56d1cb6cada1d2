"""Photo metadata: writer/reader round trips, the real Lund iPhone photos, bad and damaged input,
DJI/Pix4D XMP, HEIC (pillow-heif) and its JPEG copy for SfM, the folder's notes summarised, and
the --timezone / [run] timezone option."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import struct
import zlib
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from zoneinfo import ZoneInfo

import cv2
import numpy as np
import piexif
import pillow_heif
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.errors import BadInputError, FusemapError
from pipeline.photos.exif import (
    PhotoMeta,
    heif_to_jpeg,
    is_heif,
    list_photos,
    parse_timezone,
    read_photo_meta,
    summarize_notes,
    write_photo_exif,
)

REPO_LUND = Path(__file__).resolve().parents[1] / "data" / "real" / "mapillary_lund"
LUND_PHOTOS = ("01.jpg", "12.jpg", "13.jpg")

latlon_atol_deg = 1e-7  # D/M/S with seconds to 1e-4" is 1.4e-8 deg
alt_atol_m = 1e-3
time_atol_s = 1e-3  # SubSecTimeOriginal is written in milliseconds
focal_atol_mm = 1e-3
accuracy_atol_m = 1e-3
compass_atol_deg = 0.01
lund_lat_deg, lund_lon_deg = 55.70, 13.19
lund_radius_deg = 0.05  # the walk is ~170 m long
lund_heading_disagreement_deg = 93.25  # TrueHeading - MagneticHeading in every Lund photo
fuzz_examples = 200
fuzz_min_examples_run = 150  # hypothesis may stop a little early if it runs out of new inputs


# ----------------------------------------------------------------------------- fixtures
def jpeg_bytes(rng: np.random.Generator, width: int = 64, height: int = 48) -> bytes:
    """A small JPEG of random texture, as OpenCV encodes it (JFIF, no EXIF)."""
    img = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def lund_photo(name: str) -> Path:
    path = REPO_LUND / name
    if not path.exists():
        pytest.skip(f"real sample {path} not available")
    return path


def app1_span(data: bytes) -> tuple[int, int]:
    """(start, end) of the EXIF APP1 payload (the TIFF structure) in a JPEG."""
    pos = 2
    while pos + 4 <= len(data):
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if data[pos + 1] == 0xE1 and data[pos + 4:pos + 10] == b"Exif\x00\x00":
            return pos + 10, pos + 2 + length
        pos += 2 + length
    raise AssertionError("no EXIF APP1 segment")


def rewrite_exif(path: Path, edit) -> None:
    """Load the EXIF of ``path`` with piexif, let ``edit`` change the dict, write it back."""
    exif = piexif.load(str(path))
    edit(exif)
    exif["thumbnail"] = None
    exif["1st"] = {}
    piexif.insert(piexif.dump(exif), str(path))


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


def test_time_zone_fallbacks(tmp_path: Path, rng: np.random.Generator) -> None:
    out = tmp_path / "naive.jpg"
    local = datetime(2014, 6, 7, 10, 24, 5, 656_000)  # a clock without a zone (old camera)
    expected_unix_s = datetime(2014, 6, 7, 8, 24, 5, 656_000, tzinfo=UTC).timestamp()
    write_photo_exif(jpeg_bytes(rng), out, lat_deg=55.7, lon_deg=13.2, capture_time=local)

    for tz in (2.0, ZoneInfo("Europe/Stockholm")):  # hours, or a zone that knows summer time
        meta = read_photo_meta(out, tz_offset_h=tz)
        assert abs(meta.time_unix_s - expected_unix_s) <= time_atol_s
        assert meta.time_source == "DateTimeOriginal+timezone option"
        # the note names the options a person can set, and the offset it gave
        assert any("--timezone or [run] timezone" in w and "+0200" in w for w in meta.warnings)
        assert not any("argument" in w for w in meta.warnings)

    meta = read_photo_meta(out)  # no zone anywhere: taken as UTC, loudly
    assert abs(meta.time_unix_s - (expected_unix_s + 7200)) <= time_atol_s
    assert meta.time_source == "DateTimeOriginal taken as UTC"
    assert any("taken as UTC" in w and "--timezone" in w for w in meta.warnings)

    def add_gps_time(exif: dict) -> None:  # the GPS fix 3 s before the shutter, in UTC
        exif["GPS"][piexif.GPSIFD.GPSDateStamp] = b"2014:06:07"
        exif["GPS"][piexif.GPSIFD.GPSTimeStamp] = ((8, 1), (24, 1), (2656, 1000))

    rewrite_exif(out, add_gps_time)
    meta = read_photo_meta(out)
    assert abs(meta.time_unix_s - expected_unix_s) <= time_atol_s
    assert meta.time_source == "DateTimeOriginal+offset from GPS time"
    # a given zone wins over the GPS time, and a GPS time that disagrees with it is reported
    meta = read_photo_meta(out, tz_offset_h=ZoneInfo("Europe/Stockholm"))
    assert meta.time_source == "DateTimeOriginal+timezone option"
    assert not any("disagrees" in w for w in meta.warnings)
    meta = read_photo_meta(out, tz_offset_h=ZoneInfo("Europe/London"))  # +01:00 in June
    assert abs(meta.time_unix_s - (expected_unix_s + 3600)) <= time_atol_s
    assert any("disagrees with the GPS time stamp" in w and "+0200" in w for w in meta.warnings)

    def drop_dates(exif: dict) -> None:
        for tag in (piexif.ExifIFD.DateTimeOriginal, piexif.ExifIFD.DateTimeDigitized):
            exif["Exif"].pop(tag, None)

    rewrite_exif(out, drop_dates)
    meta = read_photo_meta(out)
    assert abs(meta.time_unix_s - (expected_unix_s - 3.0)) <= time_atol_s
    assert meta.time_source == "GPSDateStamp+GPSTimeStamp"
    assert any(w.startswith("no DateTimeOriginal") for w in meta.warnings)

    with pytest.raises(ValueError, match="-14 <= tz_offset_h <= 14"):
        read_photo_meta(out, tz_offset_h=15)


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
    assert any(w.startswith("no usable DateTimeOriginal") for w in meta.warnings)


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
    assert any("no DateTimeOriginal" in w and "MAPCaptureTime" in w for w in meta.warnings)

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


# ----------------------------------------------------------------------------- XMP
XMP_APP1 = b"http://ns.adobe.com/xap/1.0/\x00"
RDF = 'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"'
DJI_NS = 'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"'
#: the values a DJI FC300S writes (explicit signs, two decimals)
DJI_VALUES = {"GimbalPitchDegree": "-89.90", "GimbalYawDegree": "+12.30",
              "GimbalRollDegree": "+0.00", "FlightPitchDegree": "+1.30",
              "FlightYawDegree": "-1.20", "FlightRollDegree": "+1.90",
              "RelativeAltitude": "+39.80", "AbsoluteAltitude": "+364.09"}
DJI_FIELDS = {"GimbalPitchDegree": "gimbal_pitch_deg", "GimbalYawDegree": "gimbal_yaw_deg",
              "GimbalRollDegree": "gimbal_roll_deg", "FlightPitchDegree": "flight_pitch_deg",
              "FlightYawDegree": "flight_yaw_deg", "FlightRollDegree": "flight_roll_deg",
              "RelativeAltitude": "relative_altitude_m", "AbsoluteAltitude": "absolute_altitude_m"}


def dji_packet_attributes(values: dict[str, str] = DJI_VALUES) -> bytes:
    """DJI's layout: the values as attributes of one rdf:Description, padded, with a trailer."""
    attrs = "\n".join(f'   drone-dji:{k}="{v}"' for k, v in values.items())
    return (f'<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>\n'
            f'<x:xmpmeta xmlns:x="adobe:ns:meta/">\n <rdf:RDF {RDF}>\n'
            f'  <rdf:Description rdf:about="DJI Meta Data" {DJI_NS}\n'
            f'   xmlns:tiff="http://ns.adobe.com/tiff/1.0/" tiff:Make="DJI"\n{attrs}>\n'
            f'  </rdf:Description>\n </rdf:RDF>\n</x:xmpmeta>\n' + " " * 2000
            + '\n<?xpacket end="w"?>').encode("utf-8")


def dji_packet_elements(values: dict[str, str] = DJI_VALUES) -> bytes:
    """The same values as child elements of rdf:Description, under another prefix (the
    namespace URI is what counts)."""
    body = "".join(f"<dji:{k}>{v}</dji:{k}>" for k, v in values.items())
    return (f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF {RDF}>'
            f'<rdf:Description rdf:about="" xmlns:dji="http://www.dji.com/drone-dji/1.0/">'
            f"{body}</rdf:Description></rdf:RDF></x:xmpmeta>").encode()


def camera_packet(yaw: str = "123.5", pitch: str = "4.25", roll: str = "-0.75") -> bytes:
    """Pix4D/Sentera's Camera namespace (no trailing slash in its URI)."""
    return (f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF {RDF}><rdf:Description '
            f'xmlns:Camera="http://pix4d.com/camera/1.0" Camera:Yaw="{yaw}" '
            f'Camera:Pitch="{pitch}"><Camera:Roll>{roll}</Camera:Roll>'
            f"</rdf:Description></rdf:RDF></x:xmpmeta>").encode()


def with_xmp(jpeg: bytes, packet: bytes) -> bytes:
    """``jpeg`` with an XMP APP1 segment after its SOI and leading APP segments."""
    pos = 2
    while jpeg[pos] == 0xFF and 0xE0 <= jpeg[pos + 1] <= 0xEF:
        pos += 2 + struct.unpack_from(">H", jpeg, pos + 2)[0]
    payload = XMP_APP1 + packet
    return jpeg[:pos] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[pos:]


def geotagged_jpeg(rng: np.random.Generator, path: Path, packet: bytes | None = None) -> Path:
    write_photo_exif(jpeg_bytes(rng), path, lat_deg=47.1, lon_deg=8.2, alt_m=420.0,
                     capture_time=datetime(2021, 5, 6, 7, 8, 9, tzinfo=UTC), make="DJI",
                     model="FC300S", focal_length_35mm=20, orientation=1)
    if packet is not None:
        path.write_bytes(with_xmp(path.read_bytes(), packet))
    return path


@pytest.mark.parametrize("layout", [dji_packet_attributes, dji_packet_elements])
def test_dji_xmp(tmp_path: Path, rng: np.random.Generator, layout) -> None:
    meta = read_photo_meta(geotagged_jpeg(rng, tmp_path / "DJI_0001.JPG", layout()))
    for name, attr in DJI_FIELDS.items():
        assert getattr(meta, attr) == float(DJI_VALUES[name]), attr
    assert meta.gimbal_pitch_deg == -89.9  # a nadir photo
    assert meta.attitude_source == "drone-dji XMP"
    assert meta.warnings == []  # EXIF and XMP as a drone writes them: nothing to say
    assert meta.lat_deg == pytest.approx(47.1) and meta.make == "DJI"  # the EXIF too


def test_camera_xmp_and_precedence(tmp_path: Path, rng: np.random.Generator) -> None:
    meta = read_photo_meta(geotagged_jpeg(rng, tmp_path / "sentera.jpg", camera_packet()))
    assert (meta.gimbal_yaw_deg, meta.gimbal_pitch_deg, meta.gimbal_roll_deg) == (
        123.5, 4.25, -0.75)
    assert meta.flight_yaw_deg is None and meta.relative_altitude_m is None
    assert meta.attitude_source == "Camera XMP"
    # both: DJI's gimbal angles win, and the note says the Camera ones were not used
    both = dji_packet_attributes().replace(
        b'tiff:Make="DJI"', b'tiff:Make="DJI" xmlns:Camera="http://pix4d.com/camera/1.0/" '
                            b'Camera:Yaw="1.0"')
    meta = read_photo_meta(geotagged_jpeg(rng, tmp_path / "both.jpg", both))
    assert meta.gimbal_yaw_deg == 12.3 and meta.attitude_source == "drone-dji XMP"
    assert any("using drone-dji's" in w for w in meta.warnings)
    # a photo without XMP: nothing read, nothing said about XMP
    meta = read_photo_meta(geotagged_jpeg(rng, tmp_path / "plain.jpg"))
    assert meta.attitude_source == "none" and meta.gimbal_pitch_deg is None
    assert not any("XMP" in w for w in meta.warnings)


@pytest.mark.parametrize(
    ("packet", "match"),
    [(dji_packet_attributes()[:300], "XMP packet is not well-formed XML"),  # truncated
     (dji_packet_attributes().replace(b"xmlns:drone-dji", b"xmlns:other"),
      "XMP packet is not well-formed XML .*unbound prefix"),  # undeclared prefix
     (b'<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaa">]><x:xmpmeta '
      b'xmlns:x="adobe:ns:meta/">&a;</x:xmpmeta>', "XMP packet has a DTD"),
     (b"\xff\xff\xfe<x:xmpmeta/>", "XMP packet is not UTF-8 text"),
     (b"\x00" * 64, "XMP packet is not well-formed XML")],
    ids=["truncated", "unbound-prefix", "dtd", "not-utf8", "nuls"])
def test_broken_xmp_packet_is_a_warning(tmp_path: Path, rng: np.random.Generator,
                                        packet: bytes, match: str) -> None:
    meta = read_photo_meta(geotagged_jpeg(rng, tmp_path / "broken.jpg", packet))
    hits = [w for w in meta.warnings if re.search(match, w)]
    assert len(hits) == 1 and "\n" not in hits[0], meta.warnings
    assert meta.attitude_source == "none" and meta.gimbal_pitch_deg is None
    # the photo is kept, with its EXIF
    assert (meta.width, meta.height) == (64, 48)
    assert meta.lat_deg == pytest.approx(47.1)
    assert meta.time_source == "DateTimeOriginal+OffsetTimeOriginal"


def test_bad_xmp_values_are_reported(tmp_path: Path, rng: np.random.Generator) -> None:
    values = {**DJI_VALUES, "GimbalPitchDegree": "down", "GimbalYawDegree": "nan",
              "RelativeAltitude": "+1e9"}
    meta = read_photo_meta(geotagged_jpeg(rng, tmp_path / "odd.jpg",
                                          dji_packet_attributes(values)))
    assert meta.gimbal_pitch_deg is None and meta.gimbal_yaw_deg is None
    assert meta.relative_altitude_m is None
    assert meta.flight_yaw_deg == -1.2 and meta.attitude_source == "drone-dji XMP"
    assert any("drone-dji:GimbalPitchDegree = 'down' is not a number" in w
               for w in meta.warnings)
    assert any("drone-dji:GimbalYawDegree" in w for w in meta.warnings)
    assert any("drone-dji:RelativeAltitude = 1e+09 m is beyond" in w for w in meta.warnings)


def test_xmp_in_png(tmp_path: Path, rng: np.random.Generator) -> None:
    ok, buf = cv2.imencode(".png", rng.integers(0, 256, (20, 30, 3), dtype=np.uint8))
    assert ok
    data = buf.tobytes()
    for compressed in (0, 1):
        text = zlib.compress(dji_packet_elements()) if compressed else dji_packet_elements()
        body = b"XML:com.adobe.xmp\x00" + bytes([compressed, 0]) + b"\x00\x00" + text
        chunk = (struct.pack(">I", len(body)) + b"iTXt" + body
                 + struct.pack(">I", zlib.crc32(b"iTXt" + body)))
        path = tmp_path / f"xmp{compressed}.png"
        path.write_bytes(data[:33] + chunk + data[33:])  # after the IHDR chunk
        meta = read_photo_meta(path)
        assert meta.gimbal_pitch_deg == -89.9 and meta.attitude_source == "drone-dji XMP"


# ----------------------------------------------------------------------------- HEIC
#: HEVC at this quality changes a pixel by a few levels on average
heic_pixel_atol = 6.0
WALK = Path(__file__).resolve().parents[2] / "sample_projects" / "walk" / "images"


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


# ----------------------------------------------------------------------------- notes, timezone
def test_summarize_notes() -> None:
    same = "DateTimeOriginal has no time zone: UTC offset -0700 inferred from the GPS time"
    notes = {f"IMG_{i:04d}.jpg": [same] for i in range(1, 24)}
    notes["IMG_0003.jpg"] = [same, "EXIF Make is damaged (type 1, count 9, offset 9): ignored"]
    notes["IMG_0030.jpg"] = ["EXIF PixelX/YDimension 10x20 differ from the image's 64x48: "
                             "using the image's"]
    for i, (w, h) in enumerate([(11, 21), (12, 22), (13, 23), (14, 24)]):
        notes[f"IMG_004{i}.jpg"] = [f"EXIF PixelX/YDimension {w}x{h} differ from the image's "
                                    f"64x48: using the image's"]
    lines = summarize_notes(notes)
    assert lines[0] == f"23 photos: {same} (first: IMG_0001.jpg)"
    assert lines[1] == "IMG_0003.jpg: EXIF Make is damaged (type 1, count 9, offset 9): ignored"
    # five photos whose values differ: one line, the first photo's text
    assert lines[2].startswith("5 photos: EXIF PixelX/YDimension 10x20 differ")
    assert "(first: IMG_0030.jpg; the values differ" in lines[2] and "photos.notes" in lines[2]
    assert len(lines) == 3
    # two zones on one trip: a line each
    two = {"a.jpg": [same], "b.jpg": [same.replace("-0700", "+0200")], "c.jpg": [same]}
    assert summarize_notes(two) == [f"2 photos: {same} (first: a.jpg)",
                                    f"b.jpg: {same.replace('-0700', '+0200')}"]
    assert summarize_notes({}) == []


def naive_photos(folder: Path, rng: np.random.Generator, n: int) -> None:
    """``n`` photos as an older iPhone writes them: DateTimeOriginal without an offset, GPS time
    in UTC (the camera in California, -07:00 in summer)."""
    folder.mkdir(parents=True)
    for i in range(n):
        local = datetime(2016, 8, 1, 10, 0, 2 * i)
        path = folder / f"IMG_{i + 1:04d}.jpg"
        write_photo_exif(jpeg_bytes(rng), path, lat_deg=37.77, lon_deg=-122.42,
                         capture_time=local, focal_length_35mm=29, orientation=1)
        utc = local + timedelta(hours=7)

        def gps_time(exif: dict, utc: datetime = utc) -> None:
            exif["GPS"][piexif.GPSIFD.GPSDateStamp] = utc.strftime("%Y:%m:%d").encode()
            exif["GPS"][piexif.GPSIFD.GPSTimeStamp] = ((utc.hour, 1), (utc.minute, 1),
                                                      (utc.second, 1))
        rewrite_exif(path, gps_time)


def test_run_reports_each_kind_of_note_once(tmp_path: Path, rng: np.random.Generator) -> None:
    from pipeline.project import Project
    from pipeline.run import _photo_notes, _photos

    n = 23
    project = Project(tmp_path / "proj")
    naive_photos(project.images_dir, rng, n)
    (project.images_dir / "notes.txt").write_text("not a photo\n")
    paths, metas, warnings = _photos(project)
    note = "DateTimeOriginal has no time zone: UTC offset -0700 inferred from the GPS time"
    assert warnings == ["skipped notes.txt: not a JPEG, PNG or TIFF, nor HEIC/HEIF (starts with "
                        "b'not a ph')",
                        f"{n} photos: {note} (first: IMG_0001.jpg)"]
    assert all(m.time_source == "DateTimeOriginal+offset from GPS time" for m in metas)
    # report.json keeps each photo's notes
    notes = _photo_notes(paths, metas)
    assert sorted(notes) == [f"IMG_{i + 1:04d}.jpg" for i in range(n)]
    assert all(v == [note] for v in notes.values())

    # the camera's zone given: used, said once, and no inference
    paths, metas, warnings = _photos(project, "America/Los_Angeles")
    expected = datetime(2016, 8, 1, 17, 0, 0, tzinfo=UTC).timestamp()
    assert metas[0].time_unix_s == pytest.approx(expected, abs=time_atol_s)
    assert all(m.time_source == "DateTimeOriginal+timezone option" for m in metas)
    assert warnings[1] == (f"{n} photos: DateTimeOriginal has no time zone: used the given "
                           "timezone America/Los_Angeles (--timezone or [run] timezone), UTC "
                           "offset -0700 (first: IMG_0001.jpg)")
    assert len(warnings) == 2
    # a fixed offset that the GPS time contradicts: counted once too
    _, metas, warnings = _photos(project, "+02:00")
    assert metas[0].time_unix_s == pytest.approx(expected - 9 * 3600, abs=time_atol_s)
    assert any(w.startswith(f"{n} photos: DateTimeOriginal: the given timezone +02:00")
               and "implies UTC offset -0700" in w for w in warnings)
    with pytest.raises(BadInputError, match="timezone 'Mars/Olympus' is not an IANA"):
        _photos(project, "Mars/Olympus")


@pytest.mark.parametrize(("text", "offset_h"), [
    ("+02:00", 2.0), ("-0700", -7.0), ("+5:45", 5.75), ("UTC+2", 2.0), ("-03", -3.0),
    ("UTC", 0.0), ("Z", 0.0)])
def test_parse_timezone_offsets(text: str, offset_h: float) -> None:
    assert parse_timezone(text).utcoffset(None) == timedelta(hours=offset_h)


def test_parse_timezone_names_and_errors() -> None:
    berlin = parse_timezone(" Europe/Berlin ")
    assert datetime(2024, 7, 1, tzinfo=berlin).utcoffset() == timedelta(hours=2)  # summer
    assert datetime(2024, 1, 1, tzinfo=berlin).utcoffset() == timedelta(hours=1)
    for bad in ("Mars/Olympus", "Europe", "../etc/passwd", "+15:00", "+02:75", "", "2"):
        with pytest.raises(ValueError) as err:
            parse_timezone(bad)
        assert "\n" not in str(err.value)


def test_timezone_option_in_fusemap_toml(tmp_path: Path) -> None:
    from pipeline.options import apply_section
    from pipeline.run import RunOptions

    path = tmp_path / "fusemap.toml"
    opts = apply_section(RunOptions(), {"timezone": "Europe/Berlin"}, path, "run")
    assert opts.timezone == "Europe/Berlin"
    assert apply_section(RunOptions(), {"timezone": ""}, path, "run").timezone == ""
    with pytest.raises(BadInputError) as err:
        apply_section(RunOptions(), {"timezone": "Berlin"}, path, "run")
    text = str(err.value)
    assert "\n" not in text and "[run] timezone = 'Berlin' is not an IANA time zone" in text
    assert str(path) in text and 'e.g. timezone = "Europe/Berlin"' in text


def test_timezone_option_on_the_command_line(tmp_path: Path, rng: np.random.Generator,
                                             capsys, monkeypatch) -> None:
    from cli.main import EXIT_FAILED, EXIT_USAGE, main
    from pipeline import run as run_stage

    project = tmp_path / "proj"
    naive_photos(project / "images", rng, 2)
    assert main(["--quiet", "run", str(project), "--timezone", "Mars/Olympus"]) == EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert err == ("fusemap run: --timezone 'Mars/Olympus' is not an IANA time zone name "
                   "(e.g. Europe/Berlin) or a UTC offset (e.g. +02:00)")
    seen = []

    def fake_run(project, options, **kwargs):
        seen.append(options.timezone)
        raise FusemapError("stopped by the test")

    monkeypatch.setattr(run_stage, "run", fake_run)
    (project / "fusemap.toml").write_text('[run]\ntimezone = "+02:00"\n')
    assert main(["--quiet", "run", str(project)]) == EXIT_FAILED
    assert main(["--quiet", "run", str(project), "--timezone", "America/Denver"]) == EXIT_FAILED
    assert seen == ["+02:00", "America/Denver"]  # the command line wins over the file
