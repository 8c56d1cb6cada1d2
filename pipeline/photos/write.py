"""JPEGs with EXIF written the way a phone writes them: `write_photo_exif` (the simulators' photos)
and `heif_to_jpeg`, the JPEG copy of a HEIC photo that pycolmap reads (it cannot read HEIC).
Both are written atomically (:func:`pipeline.project.atomic_write`)."""

from __future__ import annotations

import io
import json
import math
import os
import struct
from collections.abc import Mapping
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import piexif

from pipeline.errors import BadInputError
from pipeline.photos.exif import read_photo_meta
from pipeline.photos.files import scan_jpeg
from pipeline.photos.heic import open_heif, stored_from_display, tiff_from_heif_exif
from pipeline.photos.meta import FIX_DAMAGED, Notes, PhotoMeta
from pipeline.photos.tags import sanitize_tiff
from pipeline.project import atomic_write

__all__ = ["HEIF_COPY_VERSION", "HEIF_JPEG_QUALITY", "heif_stored_pixels", "heif_to_jpeg",
           "write_photo_exif"]

# EXIF tag numbers used here (piexif.ImageIFD / ExifIFD / GPSIFD)
_IMG, _EXF, _GPS = piexif.ImageIFD, piexif.ExifIFD, piexif.GPSIFD
#: JPEG quality of the copy pycolmap reads of a HEIC photo, and the copy's format version (a
#: change of either invalidates the cached copies)
HEIF_JPEG_QUALITY = 95
HEIF_COPY_VERSION = 1


# ----------------------------------------------------------------------------- HEIF -> JPEG


def _exif_for_copy(tiff: bytes | None, orientation: int | None) -> bytes | None:
    """EXIF for the JPEG copy of a HEIF: its tags (those piexif knows, without the maker note
    and the thumbnail) with ``Orientation`` set to ``orientation``; the tags COLMAP reads (make,
    model, focal lengths, GPS) alone when the whole does not fit a JPEG APP1 segment or does
    not dump; None when there is nothing to write."""
    ifds: dict[str, dict[int, Any]] = {"0th": {}, "Exif": {}, "GPS": {}}
    clean = sanitize_tiff(tiff, Notes("")) if tiff else None  # read_photo_meta reported it
    if clean is not None:
        try:
            loaded = piexif.load(b"Exif\x00\x00" + clean)
        except (struct.error, ValueError, IndexError, KeyError, TypeError):
            loaded = {}
        for name, table in (("0th", "Image"), ("Exif", "Exif"), ("GPS", "GPS")):
            known = piexif.TAGS[table]
            ifds[name] = {k: v for k, v in (loaded.get(name) or {}).items() if k in known}
    ifds["0th"].pop(_IMG.ExifTag, None)
    ifds["0th"].pop(_IMG.GPSTag, None)
    ifds["0th"].pop(_IMG.XMLPacket, None)
    ifds["Exif"].pop(_EXF.InteroperabilityTag, None)
    ifds["Exif"].pop(_EXF.MakerNote, None)
    ifds["0th"].pop(_IMG.Orientation, None)
    if orientation is not None:
        ifds["0th"][_IMG.Orientation] = orientation
    keep = {"0th": (_IMG.Make, _IMG.Model, _IMG.Orientation),
            "Exif": (_EXF.FocalLength, _EXF.FocalLengthIn35mmFilm, _EXF.DateTimeOriginal,
                     _EXF.SubSecTimeOriginal, _EXF.OffsetTimeOriginal,
                     _EXF.FocalPlaneXResolution, _EXF.FocalPlaneYResolution,
                     _EXF.FocalPlaneResolutionUnit)}
    minimal = {k: {t: v for t, v in ifd.items() if k == "GPS" or t in keep[k]}
               for k, ifd in ifds.items()}
    for attempt in (ifds, minimal):
        if not any(attempt.values()):
            return None
        try:
            out = piexif.dump({**attempt, "1st": {}, "thumbnail": None})
        except (struct.error, ValueError, KeyError, TypeError, AttributeError):
            continue
        if len(out) + 2 <= 0xFFFF:
            return out
    return None


def heif_stored_pixels(src: str | os.PathLike[str]) -> tuple[np.ndarray, PhotoMeta, Any]:
    """A HEIC/HEIF photo's pixels in its stored grid (before its rotation: the grid
    `read_photo_meta` reports as ``width`` x ``height``), uint8 RGB or grey, with its
    `PhotoMeta` and pillow-heif's file.

    Raises
    ------
    BadInputError
        ``src`` is not a HEIC/HEIF photo, or libheif cannot decode its pixels.
    """
    p = str(src)
    meta = read_photo_meta(src)
    if meta.file_format != "heif":
        raise BadInputError(f"not a HEIC/HEIF photo but {meta.file_format.upper()}", path=p,
                            fix="convert only HEIC/HEIF photos")
    heif = open_heif(src, p)
    try:
        pixels = np.asarray(heif[heif.primary_index])  # decoded, upright
    except (ValueError, RuntimeError, EOFError, SyntaxError, OSError, TypeError) as e:
        raise BadInputError(f"HEIC/HEIF image data cannot be decoded (libheif: "
                            f"{str(e).strip() or type(e).__name__})", path=p,
                            fix=FIX_DAMAGED) from None
    if pixels.dtype == np.uint16:  # HDR that pillow-heif did not reduce (scaled to 16 bits)
        pixels = (pixels >> 8).astype(np.uint8)
    elif pixels.dtype != np.uint8:
        raise BadInputError(f"HEIC/HEIF pixels of type {pixels.dtype} are not supported",
                            path=p, fix="export the photo from the phone as JPEG")
    if pixels.ndim == 3 and pixels.shape[2] in (2, 4):  # an alpha channel: dropped
        pixels = pixels[..., :-1]
    stored = np.ascontiguousarray(stored_from_display(pixels, meta.orientation or 1))
    return stored, meta, heif


def heif_to_jpeg(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
                 quality: int = HEIF_JPEG_QUALITY) -> PhotoMeta:
    """Write a HEIC/HEIF photo as the JPEG pycolmap reads in its place (atomically).

    The JPEG holds the pixel grid before the HEIF's rotation (the grid `read_photo_meta`
    reports as ``width`` x ``height``) and the photo's EXIF with ``Orientation`` = its
    ``orientation``, so COLMAP rotates it and sets its gravity prior as for a phone's JPEG, and
    reads the same focal length and GPS. Returns the photo's `PhotoMeta`; a note is added when
    the EXIF could not be carried over.

    Raises
    ------
    BadInputError
        ``src`` is not a HEIC/HEIF photo, or libheif cannot decode its pixels.
    """
    p = str(src)
    stored, meta, heif = heif_stored_pixels(src)
    if stored.ndim == 3 and stored.shape[2] == 3:
        stored = cv2.cvtColor(stored, cv2.COLOR_RGB2BGR)
    elif stored.ndim == 3:
        stored = stored[..., 0]
    ok, buf = cv2.imencode(".jpg", stored, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 grid
        raise BadInputError("HEIC/HEIF pixels cannot be written as JPEG", path=p,
                            fix=FIX_DAMAGED)
    jpeg = buf.tobytes()
    exif = heif.info.get("exif")
    exif_bytes = _exif_for_copy(tiff_from_heif_exif(bytes(exif)) if exif else None,
                                meta.orientation)
    if exif_bytes is not None:
        out = io.BytesIO()
        piexif.insert(exif_bytes, jpeg, out)
        jpeg = out.getvalue()
    elif exif:
        meta.warnings.append("EXIF not carried into the JPEG copy SfM reads: SfM assumes a "
                             "default focal length and no orientation")
    atomic_write(Path(dst), jpeg)
    return meta


# ----------------------------------------------------------------------------- writer


def _rational(value: float, denominator: int) -> tuple[int, int]:
    return (round(value * denominator), denominator)


def _dms(deg: float) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """|deg| as degrees, minutes, seconds/10000 rationals (exact integer split, 1.4e-8 deg)."""
    units = round(abs(deg) * 3600 * 10_000)
    d, rest = divmod(units, 3600 * 10_000)
    m, s = divmod(rest, 60 * 10_000)
    return ((d, 1), (m, 1), (s, 10_000))


def _check(name: str, value: float | None, lo: float, hi: float) -> None:
    if value is not None and not (math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f"{name} must satisfy {lo:g} <= {name} <= {hi:g}, got {value}")


def write_photo_exif(jpeg: bytes | str | os.PathLike[str], out_path: str | os.PathLike[str], *,
                     lat_deg: float | None = None, lon_deg: float | None = None,
                     alt_m: float | None = None, gps_accuracy_m: float | None = None,
                     gps_dop: float | None = None, capture_time: datetime | None = None,
                     gps_time: bool = True, orientation: int | None = None,
                     focal_length_mm: float | None = None,
                     focal_length_35mm: float | None = None, make: str | None = None,
                     model: str | None = None, compass_deg: float | None = None,
                     compass_ref: str = "T",
                     image_description: str | Mapping[str, Any] | None = None,
                     width: int | None = None, height: int | None = None) -> None:
    """Write ``jpeg`` to ``out_path`` with fresh EXIF, as a phone writes it; atomic.

    Parameters
    ----------
    jpeg
        JPEG bytes or the path of a JPEG; any EXIF it has is replaced.
    out_path
        Output file; written to a temporary file beside it, then moved into place.
    lat_deg, lon_deg
        WGS84 degrees, -90..90 and -180..180; written as D/M/S rationals (seconds to 1e-4") with
        N/S, E/W refs. Both or neither.
    alt_m
        Metres above sea level (negative below: GPSAltitudeRef 1), written to the millimetre.
    gps_accuracy_m
        Horizontal accuracy, m (GPSHPositioningError, EXIF 2.31).
    gps_dop
        GPSDOP, unitless.
    capture_time
        Capture time. Aware: DateTimeOriginal/Digitized/DateTime in that zone, SubSecTime* in
        milliseconds, OffsetTime* as ``+HH:MM``, and (with ``gps_time`` and a position)
        GPSDateStamp/GPSTimeStamp in UTC. Naive: the local clock only, no offset (as old cameras).
        For UTC seconds ``t`` and offset ``h`` hours use
        ``datetime.fromtimestamp(t, timezone(timedelta(hours=h)))``.
    orientation
        EXIF Orientation 1..8.
    focal_length_mm, focal_length_35mm
        FocalLength (mm, to 1e-3) and FocalLengthIn35mmFilm (mm, rounded to an integer).
    make, model, image_description
        Make, Model, ImageDescription (a mapping is written as JSON, like the Mapillary app).
    compass_deg, compass_ref
        GPSImgDirection, deg 0..360, and its ref ``"T"`` (true) or ``"M"`` (magnetic).
    width, height
        PixelX/YDimension; default: the JPEG's own frame size.

    Raises
    ------
    BadInputError
        ``jpeg`` is not a readable JPEG.
    ValueError
        A value is out of range (the message gives the range), or the EXIF exceeds 64 KiB.
    """
    label = "<bytes>" if isinstance(jpeg, bytes) else str(jpeg)
    if isinstance(jpeg, bytes):
        data = jpeg
    else:
        try:
            data = Path(jpeg).read_bytes()
        except OSError as e:
            raise BadInputError(f"cannot read JPEG: {e.strerror or e}", path=label,
                                fix="check the path") from e
    scan = scan_jpeg(data) if data.startswith(b"\xff\xd8\xff") else None
    if scan is None or scan.size is None or scan.problem:
        why = "not a JPEG" if scan is None else f"damaged JPEG ({scan.problem})"
        raise BadInputError(why, path=label, fix="pass a JPEG encoded by OpenCV or a camera")

    if (lat_deg is None) != (lon_deg is None):
        raise ValueError("give both lat_deg and lon_deg, or neither")
    _check("lat_deg", lat_deg, -90.0, 90.0)
    _check("lon_deg", lon_deg, -180.0, 180.0)
    _check("alt_m", alt_m, -1e6, 1e6)
    _check("gps_accuracy_m", gps_accuracy_m, 0.0, 1e7)
    _check("gps_dop", gps_dop, 0.0, 1e4)
    _check("orientation", orientation, 1, 8)
    _check("focal_length_mm", focal_length_mm, 0.0, 1e4)
    _check("focal_length_35mm", focal_length_35mm, 1.0, 65535.0)
    _check("compass_deg", compass_deg, 0.0, 360.0)
    if compass_ref not in ("T", "M"):
        raise ValueError(f"compass_ref must be 'T' or 'M', got {compass_ref!r}")

    zeroth: dict[int, Any] = {_IMG.XResolution: (72, 1), _IMG.YResolution: (72, 1),
                              _IMG.ResolutionUnit: 2}
    exif: dict[int, Any] = {_EXF.ExifVersion: b"0231",
                            _EXF.PixelXDimension: width or scan.size[0],
                            _EXF.PixelYDimension: height or scan.size[1]}
    gps: dict[int, Any] = {}
    if make is not None:
        zeroth[_IMG.Make] = make.encode("utf-8")
    if model is not None:
        zeroth[_IMG.Model] = model.encode("utf-8")
    if orientation is not None:
        zeroth[_IMG.Orientation] = int(orientation)
    if image_description is not None:
        text = (image_description if isinstance(image_description, str)
                else json.dumps(dict(image_description)))
        zeroth[_IMG.ImageDescription] = text.encode("utf-8")
    if focal_length_mm is not None:
        exif[_EXF.FocalLength] = _rational(focal_length_mm, 1000)
    if focal_length_35mm is not None:
        exif[_EXF.FocalLengthIn35mmFilm] = round(focal_length_35mm)

    if capture_time is not None:
        if capture_time.microsecond % 1000:
            capture_time += timedelta(microseconds=round(capture_time.microsecond, -3)
                                      - capture_time.microsecond)
        stamp = capture_time.strftime("%Y:%m:%d %H:%M:%S")
        sub = f"{capture_time.microsecond // 1000:03d}"
        zeroth[_IMG.DateTime] = stamp
        exif.update({_EXF.DateTimeOriginal: stamp, _EXF.DateTimeDigitized: stamp,
                     _EXF.SubSecTime: sub, _EXF.SubSecTimeOriginal: sub,
                     _EXF.SubSecTimeDigitized: sub})
        offset = capture_time.utcoffset()
        if offset is not None:
            minutes = round(offset.total_seconds() / 60)
            text = f"{'-' if minutes < 0 else '+'}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d}"
            exif.update({_EXF.OffsetTime: text, _EXF.OffsetTimeOriginal: text,
                         _EXF.OffsetTimeDigitized: text})

    if lat_deg is not None and lon_deg is not None:
        gps.update({_GPS.GPSVersionID: (2, 3, 0, 0),
                    _GPS.GPSLatitudeRef: "S" if lat_deg < 0 else "N",
                    _GPS.GPSLatitude: _dms(lat_deg),
                    _GPS.GPSLongitudeRef: "W" if lon_deg < 0 else "E",
                    _GPS.GPSLongitude: _dms(lon_deg)})
        if capture_time is not None and capture_time.utcoffset() is not None and gps_time:
            utc = capture_time.astimezone(UTC)
            gps[_GPS.GPSDateStamp] = utc.strftime("%Y:%m:%d")
            gps[_GPS.GPSTimeStamp] = ((utc.hour, 1), (utc.minute, 1),
                                      (utc.second * 1000 + utc.microsecond // 1000, 1000))
    if alt_m is not None:
        gps[_GPS.GPSAltitudeRef] = 1 if alt_m < 0 else 0
        gps[_GPS.GPSAltitude] = _rational(abs(alt_m), 1000)
    if gps_accuracy_m is not None:
        gps[_GPS.GPSHPositioningError] = _rational(gps_accuracy_m, 1000)
    if gps_dop is not None:
        gps[_GPS.GPSDOP] = _rational(gps_dop, 1000)
    if compass_deg is not None:
        gps[_GPS.GPSImgDirectionRef] = compass_ref
        gps[_GPS.GPSImgDirection] = _rational(compass_deg % 360.0, 100)

    exif_bytes = piexif.dump({"0th": zeroth, "Exif": exif, "GPS": gps, "1st": {},
                              "thumbnail": None})
    if len(exif_bytes) + 2 > 0xFFFF:
        raise ValueError(f"EXIF is {len(exif_bytes)} bytes, more than a JPEG APP1 segment holds "
                         "(65533): shorten image_description")
    stripped = data
    for _ in range(64):  # piexif.remove drops one EXIF segment; phones may write two
        scan = scan_jpeg(stripped)
        if scan.tiff is None:
            break
        buf = io.BytesIO()
        piexif.remove(stripped, buf)
        stripped = buf.getvalue()
    out = io.BytesIO()
    piexif.insert(exif_bytes, stripped, out)
    atomic_write(Path(out_path), out.getvalue())
