"""Photo metadata: what a phone or a drone writes into a JPEG or a HEIC (EXIF via piexif, XMP,
Mapillary-app JSON), read tolerantly into a `PhotoMeta` (:mod:`pipeline.photos.meta`, which
states the fields' conventions): the geotag, its accuracy, the compass, the gravity vector,
the orientation flag and the focal length here, the capture time in
:mod:`pipeline.photos.timestamps`, the drone attitude in :mod:`pipeline.photos.xmp`.

`read_photo_meta` returns a `PhotoMeta` whose fields are ``None`` when the photo does not say, and
whose ``warnings`` name every fallback taken and every broken tag ignored (like OpenSfM's
``exif.py``; each is also logged, at DEBUG). A damaged EXIF segment costs only the damaged tags:
the TIFF structure is checked entry by entry before piexif sees it, and entries that point outside
the segment are dropped with a warning; a broken XMP packet costs only the XMP fields. Only a file
that is not an image at all (empty, garbage, a truncated header) raises `BadInputError`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from datetime import tzinfo
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import piexif

from pipeline.errors import BadInputError
from pipeline.photos.files import Scan, scan_jpeg, scan_png, sniff
from pipeline.photos.heic import heif_grid, scan_heif
from pipeline.photos.meta import FIX_DAMAGED, FIX_NOT_IMAGE, Notes, PhotoMeta
from pipeline.photos.tags import (
    load_exif,
    map_number,
    read_tag,
    short_repr,
    tag_integer,
    tag_number,
    tag_numbers,
    tag_text,
)
from pipeline.photos.timestamps import as_tzinfo, read_capture_time
from pipeline.photos.xmp import xmp_attitude

__all__ = ["MAX_GRAVITY_G", "read_photo_meta"]

#: diagonal of a 36 x 24 mm frame, mm (the "35 mm equivalent" diagonal convention)
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
#: TrueHeading and MagneticHeading further apart than this cannot differ by declination alone
HEADING_DISAGREEMENT_DEG = 30.0
#: a Mapillary gravity vector longer than this (g) is refused, as accelerometer rows beyond
#: 1000 g are in pipeline.io.screening
MAX_GRAVITY_G = 1000.0
#: bytes read before looking for the JPEG frame header (APP segments are at most 64 KiB each)
_HEAD_BYTES = 1 << 20

# EXIF tag numbers used here (piexif.ImageIFD / ExifIFD / GPSIFD)
_IMG, _EXF, _GPS = piexif.ImageIFD, piexif.ExifIFD, piexif.GPSIFD
_FOCAL_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}


def _mapillary(description: str | None, notes: Notes) -> dict[str, Any]:
    """The Mapillary-app JSON held in ImageDescription, ``{}`` if there is none or it is broken."""
    if description is None or not description.lstrip().startswith("{"):
        return {}
    try:
        doc = json.loads(description)
    except ValueError as e:  # JSONDecodeError is a ValueError
        notes.broken(f"ImageDescription looks like Mapillary JSON but does not parse ({e}): "
                     "ignored, other EXIF kept")
        return {}
    if not isinstance(doc, dict):
        notes.broken("ImageDescription JSON is not an object: ignored")
        return {}
    return doc


# ----------------------------------------------------------------------------- fields


def _gps_coordinate(gps: Mapping[int, Any], tag: int, ref_tag: int, label: str,
                    hemispheres: str, limit_deg: float, notes: Notes) -> float | None:
    """Signed degrees from D/M/S rationals and a N/S or E/W ref (``hemispheres`` = "NS"/"EW")."""
    if tag not in gps:
        return None
    dms = tag_numbers(gps[tag], 3)
    if dms is None:
        notes.broken(f"EXIF {label} = {short_repr(gps[tag])} is not degrees/minutes/seconds: "
                     "ignored")
        return None
    d, m, s = dms
    if d < 0 or not 0 <= m < 60 or not 0 <= s <= 60:
        notes.broken(f"EXIF {label} = {d:g} deg {m:g}' {s:g}\" is out of range: ignored")
        return None
    deg = d + m / 60.0 + s / 3600.0
    ref = tag_text(gps.get(ref_tag))
    if ref is None:
        notes.fallback(f"no {label}Ref: taken as {hemispheres[0]}")
    elif ref.upper() == hemispheres[1]:
        deg = -deg
    elif ref.upper() != hemispheres[0]:
        notes.broken(f"EXIF {label}Ref = {ref!r} is not {hemispheres[0]} or {hemispheres[1]}: "
                     f"{label} ignored")
        return None
    if abs(deg) > limit_deg:
        notes.broken(f"EXIF {label} = {deg:g} deg is outside -{limit_deg:g}..{limit_deg:g}: "
                     "ignored")
        return None
    return deg


def _position(gps: Mapping[int, Any], mapillary: Mapping[str, Any], notes: Notes
              ) -> tuple[float | None, float | None, float | None]:
    """(lat_deg, lon_deg, alt_m) from the GPS IFD, else from the Mapillary JSON."""
    lat = _gps_coordinate(gps, _GPS.GPSLatitude, _GPS.GPSLatitudeRef, "GPSLatitude", "NS",
                          90.0, notes)
    lon = _gps_coordinate(gps, _GPS.GPSLongitude, _GPS.GPSLongitudeRef, "GPSLongitude", "EW",
                          180.0, notes)
    alt = read_tag(gps, _GPS.GPSAltitude, tag_number, "GPSAltitude", notes)
    if alt is not None:
        ref = tag_integer(gps.get(_GPS.GPSAltitudeRef))
        if ref == 1:
            alt = -alt
        elif ref is None:
            # EXIF 2.3: GPSAltitudeRef defaults to 0 (above sea level)
            notes.info("no GPSAltitudeRef: altitude taken as above sea level (EXIF's default)")
        elif ref != 0:
            notes.broken(f"EXIF GPSAltitudeRef = {ref} is not 0 or 1: taken as above sea level")
    if (lat is None or lon is None) and mapillary:
        map_lat = map_number(mapillary.get("MAPLatitude"))
        map_lon = map_number(mapillary.get("MAPLongitude"))
        if (map_lat is not None and map_lon is not None and abs(map_lat) <= 90
                and abs(map_lon) <= 180):
            lat, lon = map_lat, map_lon
            notes.fallback("no usable EXIF GPSLatitude/Longitude: position from "
                           "MAPLatitude/MAPLongitude")
            if alt is None:
                alt = map_number(mapillary.get("MAPAltitude"))
    if (lat is None) != (lon is None):
        notes.broken("only one of latitude/longitude is readable: position ignored")
        lat = lon = None
    if lat == 0.0 and lon == 0.0:
        notes.broken("GPS position is (0, 0), a placeholder phones write without a fix: ignored")
        lat = lon = None
    if lat is None:
        notes.fallback("no usable GPS position in the photo")
    return lat, lon, alt


def _accuracy(gps: Mapping[int, Any], mapillary: Mapping[str, Any], dop_to_m: float,
              notes: Notes) -> tuple[float | None, str]:
    """Horizontal accuracy, m: GPSHPositioningError, MAPGPSAccuracyMeters, GPSDOP * dop_to_m."""
    value = read_tag(gps, _GPS.GPSHPositioningError, tag_number, "GPSHPositioningError", notes)
    if value is not None and value > 0:
        return value, "GPSHPositioningError"
    if value is not None:
        notes.broken(f"EXIF GPSHPositioningError = {value:g} is not a positive number: ignored")
    if "MAPGPSAccuracyMeters" in mapillary:
        value = map_number(mapillary["MAPGPSAccuracyMeters"])
        if value is not None and value > 0:
            return value, "MAPGPSAccuracyMeters"
        notes.broken(f"MAPGPSAccuracyMeters = {short_repr(mapillary['MAPGPSAccuracyMeters'])} "
                     "is not a positive number: ignored")
    dop = read_tag(gps, _GPS.GPSDOP, tag_number, "GPSDOP", notes)
    if dop is not None and dop > 0:
        notes.fallback(f"no GPSHPositioningError: accuracy = GPSDOP {dop:g} x {dop_to_m:g} m")
        return dop * dop_to_m, "GPSDOP"
    if dop is not None:
        notes.broken(f"EXIF GPSDOP = {dop:g} is not a positive number: ignored")
    return None, "none"


def _heading(value: Any) -> float | None:
    deg = tag_number(value) if not isinstance(value, str) else map_number(value)
    if deg is None or not 0.0 <= deg <= 360.0:
        return None
    return deg % 360.0


def _compass(gps: Mapping[int, Any], mapillary: Mapping[str, Any], notes: Notes
             ) -> tuple[float | None, float | None, str]:
    """(compass_deg, compass_accuracy_deg, source); a true heading is preferred to magnetic."""
    exif_deg = read_tag(gps, _GPS.GPSImgDirection, _heading, "GPSImgDirection", notes)
    exif_ref = (tag_text(gps.get(_GPS.GPSImgDirectionRef)) or "").upper()
    heading = mapillary.get("MAPCompassHeading")
    heading = heading if isinstance(heading, dict) else {}
    if "MAPCompassHeading" in mapillary and not heading:
        notes.broken("MAPCompassHeading is not an object: ignored")
    map_true = _heading(heading.get("TrueHeading"))
    map_mag = _heading(heading.get("MagneticHeading"))
    accuracy = map_number(heading.get("AccuracyDegrees"))
    if accuracy is not None and accuracy < 0:  # iOS: negative headingAccuracy = invalid heading
        notes.broken(f"MAPCompassHeading AccuracyDegrees = {accuracy:g}: heading invalid")
        map_true = map_mag = accuracy = None
    if map_true is not None and map_mag is not None:
        diff = abs((map_true - map_mag + 180.0) % 360.0 - 180.0)
        if diff > HEADING_DISAGREEMENT_DEG:
            notes.broken(f"MAPCompassHeading TrueHeading {map_true:.1f} and MagneticHeading "
                         f"{map_mag:.1f} differ by {diff:.0f} deg, far more than a declination: "
                         "the heading may refer to another device axis")
    if exif_deg is not None and exif_ref == "T":
        return exif_deg, accuracy, "GPSImgDirection (true)"
    if map_true is not None:
        return map_true, accuracy, "MAPCompassHeading.TrueHeading"
    if exif_deg is not None:
        if exif_ref == "M":
            notes.fallback("compass is magnetic (GPSImgDirectionRef M): declination not applied")
            return exif_deg, accuracy, "GPSImgDirection (magnetic)"
        notes.fallback(f"GPSImgDirectionRef is {exif_ref or 'missing'}: heading taken as true")
        return exif_deg, accuracy, "GPSImgDirection (true assumed)"
    if map_mag is not None:
        notes.fallback("compass from MAPCompassHeading.MagneticHeading: declination not applied")
        return map_mag, accuracy, "MAPCompassHeading.MagneticHeading"
    return None, None, "none"


def _gravity(mapillary: Mapping[str, Any], notes: Notes) -> tuple[float, float, float] | None:
    if "MAPAccelerometerVector" not in mapillary:
        return None
    vec = mapillary["MAPAccelerometerVector"]
    xyz = [map_number(vec.get(k)) for k in "xyz"] if isinstance(vec, dict) else [None]
    if any(v is None for v in xyz):
        notes.broken(f"MAPAccelerometerVector = {short_repr(vec)} is not {{x, y, z}} numbers: "
                     "ignored")
        return None
    norm = math.hypot(*xyz)
    if not norm <= MAX_GRAVITY_G:
        notes.broken(f"MAPAccelerometerVector |a| = {norm:.3g} g is beyond {MAX_GRAVITY_G:g} g: "
                     "ignored")
        return None
    return (xyz[0], xyz[1], xyz[2])  # type: ignore[return-value]


def _focal_px(meta: PhotoMeta, exif: Mapping[int, Any], sensor_width_mm: float | None,
              notes: Notes) -> float | None:
    """Focal length in pixels of the stored grid.

    From the 35 mm equivalent by the diagonal convention, f_px = f35 / hypot(36, 24) * hypot(w, h);
    else f_mm * FocalPlaneXResolution (px per mm); else f_mm / sensor_width_mm * max(w, h).
    """
    w, h = meta.width, meta.height
    if w is None or h is None:
        return None
    if meta.focal_length_35mm is not None:
        return meta.focal_length_35mm / FULL_FRAME_DIAGONAL_MM * math.hypot(w, h)
    if meta.focal_length_mm is None:
        notes.fallback("no focal length in EXIF: focal_px unknown")
        return None
    res = tag_number(exif.get(_EXF.FocalPlaneXResolution))
    unit_mm = _FOCAL_PLANE_UNIT_MM.get(tag_integer(exif.get(_EXF.FocalPlaneResolutionUnit)) or 2)
    if res is not None and res > 0 and unit_mm is not None:
        notes.fallback("no FocalLengthIn35mmFilm: focal_px from FocalLength x "
                       "FocalPlaneXResolution")
        return meta.focal_length_mm * res / unit_mm
    if sensor_width_mm is not None:
        notes.fallback(f"no FocalLengthIn35mmFilm: focal_px from FocalLength and a "
                       f"{sensor_width_mm:g} mm sensor width")
        return meta.focal_length_mm / sensor_width_mm * max(w, h)
    notes.fallback("no FocalLengthIn35mmFilm and no sensor width: focal_px unknown")
    return None


# ----------------------------------------------------------------------------- the reader


def read_photo_meta(path: str | os.PathLike[str], *, tz_offset_h: tzinfo | float | None = None,
                    default_dop_to_m: float = 1.0, sensor_width_mm: float | None = None
                    ) -> PhotoMeta:
    """Read a photo's metadata; fields the photo does not give are None, and ``warnings`` say why.

    Parameters
    ----------
    path
        A JPEG, PNG, TIFF or HEIC/HEIF file (recognised by content, not name).
    tz_offset_h
        Time zone of the camera clock when the photo records none: hours east of UTC
        (-14..14) or a `tzinfo` (``ZoneInfo("Europe/Stockholm")`` gets daylight saving right;
        `parse_timezone` reads ``--timezone``). Used only when neither OffsetTimeOriginal nor
        MAPLocalTimeZone is present; a GPS time stamp that implies another offset is reported.
    default_dop_to_m
        Metres per unit of GPSDOP, used only when neither GPSHPositioningError nor
        MAPGPSAccuracyMeters is present. A DOP has no unit (accuracy ~ DOP x ~5 m UERE), but
        phone apps commonly store their accuracy in metres in GPSDOP (the Mapillary iOS app does:
        5 or 10), hence the default 1.0; the source is then recorded as ``"GPSDOP"``.
    sensor_width_mm
        Sensor width (long side), mm, used for ``focal_px`` only when the photo has no
        FocalLengthIn35mmFilm and no FocalPlaneXResolution.

    Capture time, first that works: DateTimeOriginal (+ SubSecTimeOriginal, + OffsetTimeOriginal
    or OffsetTime), DateTimeDigitized likewise, Mapillary MAPCaptureTime (local) +
    MAPLocalTimeZone, GPSDateStamp + GPSTimeStamp (UTC). A local time without a zone uses
    `tz_offset_h`, else an offset inferred from the GPS time stamp, else is taken as UTC with a
    warning. DateTime (IFD0) is not used: editors rewrite it.

    XMP (the JPEG APP1 packet, PNG iTXt, TIFF XMLPacket, the HEIF's XMP item) gives the drone
    attitude fields; a packet that does not parse is a warning, and the EXIF is still read.

    Raises
    ------
    BadInputError
        The file cannot be read, is empty, is not a JPEG/PNG/TIFF/HEIF, its header is truncated
        or damaged so that not even its size can be read, or libheif cannot parse a HEIF.
    """
    p = str(path)
    try:
        with open(path, "rb") as f:
            data = f.read(_HEAD_BYTES)
            complete = len(data) < _HEAD_BYTES or not f.read(1)
    except OSError as e:
        raise BadInputError(f"cannot read photo: {e.strerror or e}", path=p,
                            fix="check the path and the file's permissions") from e
    if not data:
        raise BadInputError("empty file, not an image", path=p, fix=FIX_NOT_IMAGE)
    kind = sniff(data)
    if kind is None:
        raise BadInputError(f"not a JPEG, PNG or TIFF image, nor HEIC/HEIF (starts with "
                            f"{data[:8]!r})", path=p, fix=FIX_NOT_IMAGE)
    if not complete and kind not in ("jpeg", "heif"):
        data = Path(path).read_bytes()
        complete = True
    notes = Notes(p)

    scan = Scan()
    if kind == "heif":
        scan = scan_heif(path, p)
    elif kind == "jpeg":
        scan = scan_jpeg(data)
        if scan.size is None and not complete:
            data = Path(path).read_bytes()
            complete = True
            scan = scan_jpeg(data)
    elif kind == "png":
        scan = scan_png(data)
    else:
        scan.tiff = data
    if scan.extended_xmp:
        notes.fallback("extended XMP (a second packet beyond 64 KB) is not read: main packet only")
    if scan.problem:
        notes.broken(f"{kind.upper()} structure: {scan.problem}")
    elif kind == "jpeg" and scan.image_data_at >= 0:
        if not complete:
            data = Path(path).read_bytes()
            complete = True
        # the scan data escapes every 0xFF, so FF D9 after it is the end-of-image marker (motion
        # photos append a video after it)
        if b"\xff\xd9" not in data[scan.image_data_at:]:
            notes.broken("JPEG has no end-of-image marker: the file is truncated, the image "
                         "may be partly grey")
    elif kind == "png" and b"IEND" not in data:
        notes.broken("PNG has no IEND chunk: the file is truncated, the image may be incomplete")

    ifds = load_exif(scan.tiff, notes)
    zeroth, exif, gps = ifds["0th"], ifds["Exif"], ifds["GPS"]

    size = scan.size
    if size is None and kind == "heif":
        raise BadInputError("HEIC/HEIF primary image has no size", path=p, fix=FIX_DAMAGED)
    if size is None and kind == "tiff":
        w = tag_integer(zeroth.get(_IMG.ImageWidth))
        h = tag_integer(zeroth.get(_IMG.ImageLength))
        size = (w, h) if w and h else None
    if size is None:
        if not complete:
            data = Path(path).read_bytes()
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # its TIFF/PNG errors:
        try:  # the BadInputError below says it better
            decoded = cv2.imdecode(np.frombuffer(data, np.uint8),
                                   cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if decoded is None:
            raise BadInputError(f"{kind.upper()} header is truncated or damaged "
                                f"({scan.problem or 'no image size'}) and OpenCV cannot decode it",
                                path=p, fix=FIX_DAMAGED)
        size = (int(decoded.shape[1]), int(decoded.shape[0]))
        notes.broken(f"image size not in the {kind.upper()} header: taken from decoding it")

    orientation = read_tag(zeroth, _IMG.Orientation, tag_integer, "Orientation", notes)
    if orientation is not None and not 1 <= orientation <= 8:
        notes.broken(f"EXIF Orientation = {orientation} is not 1..8: ignored")
        orientation = None
    if kind == "heif":
        orientation, size = heif_grid(scan, size, orientation, notes)
    if orientation is None and _IMG.Orientation not in zeroth:
        notes.fallback("no EXIF Orientation: caller should assume 1 (upright)")

    meta = PhotoMeta(path=p, width=size[0], height=size[1], file_format=kind)
    meta.orientation = orientation
    exif_w = read_tag(exif, _EXF.PixelXDimension, tag_integer, "PixelXDimension", notes)
    exif_h = read_tag(exif, _EXF.PixelYDimension, tag_integer, "PixelYDimension", notes)
    if exif_w is not None and exif_h is not None and (exif_w, exif_h) != size:
        notes.broken(f"EXIF PixelX/YDimension {exif_w}x{exif_h} differ from the image's "
                     f"{size[0]}x{size[1]}: using the image's")

    description = read_tag(zeroth, _IMG.ImageDescription, tag_text, "ImageDescription", notes)
    mapillary = _mapillary(description, notes)

    meta.make = read_tag(zeroth, _IMG.Make, tag_text, "Make", notes)
    meta.model = read_tag(zeroth, _IMG.Model, tag_text, "Model", notes)
    for attr, key in (("make", "MAPDeviceMake"), ("model", "MAPDeviceModel")):
        value = mapillary.get(key)
        if getattr(meta, attr) is None and isinstance(value, str) and value.strip():
            setattr(meta, attr, value.strip())
            notes.info(f"no EXIF {attr.capitalize()}: using {key}")

    focal = read_tag(exif, _EXF.FocalLength, tag_number, "FocalLength", notes)
    meta.focal_length_mm = focal if focal is not None and focal > 0 else None
    f35 = read_tag(exif, _EXF.FocalLengthIn35mmFilm, tag_integer, "FocalLengthIn35mmFilm", notes)
    meta.focal_length_35mm = float(f35) if f35 else None  # 0 means "unknown" in EXIF
    meta.focal_px = _focal_px(meta, exif, sensor_width_mm, notes)

    meta.lat_deg, meta.lon_deg, meta.alt_m = _position(gps, mapillary, notes)
    meta.gps_accuracy_m, meta.gps_accuracy_source = _accuracy(gps, mapillary, default_dop_to_m,
                                                              notes)
    meta.time_unix_s, meta.time_source = read_capture_time(exif, gps, mapillary,
                                                           as_tzinfo(tz_offset_h), notes)
    meta.compass_deg, meta.compass_accuracy_deg, meta.compass_source = _compass(gps, mapillary,
                                                                                notes)
    meta.accel_device_g = _gravity(mapillary, notes)
    xmp = scan.xmp
    if xmp is None and _IMG.XMLPacket in zeroth:  # TIFF (and some JPEGs): XMP in IFD0 tag 700
        packet = zeroth[_IMG.XMLPacket]
        xmp = bytes(packet) if isinstance(packet, bytes | tuple) else None
    try:
        xmp_attitude(meta, xmp, notes)
    except (ValueError, TypeError, OverflowError) as e:  # a value the parser let through
        notes.broken(f"XMP unreadable ({type(e).__name__}: {e}): XMP ignored")
    meta.warnings = notes.items
    meta.info = notes.info_items
    meta.clock = notes.clock_items
    return meta
