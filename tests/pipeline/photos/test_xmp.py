"""DJI drone-dji: and Pix4D Camera: XMP (pipeline.photos.xmp): attributes and elements, the
precedence of the two, broken packets and values, XMP in a PNG."""

from __future__ import annotations

import re
import struct
import zlib
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pytest
from photo_samples import (
    DJI_VALUES,
    RDF,
    dji_packet_attributes,
    jpeg_bytes,
)

from pipeline.photos import (
    read_photo_meta,
    write_photo_exif,
)

XMP_APP1 = b"http://ns.adobe.com/xap/1.0/\x00"
DJI_FIELDS = {"GimbalPitchDegree": "gimbal_pitch_deg", "GimbalYawDegree": "gimbal_yaw_deg",
              "GimbalRollDegree": "gimbal_roll_deg", "FlightPitchDegree": "flight_pitch_deg",
              "FlightYawDegree": "flight_yaw_deg", "FlightRollDegree": "flight_roll_deg",
              "RelativeAltitude": "relative_altitude_m", "AbsoluteAltitude": "absolute_altitude_m"}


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
