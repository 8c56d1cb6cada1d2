"""Photo metadata: what a phone or a drone writes into a JPEG or a HEIC (EXIF via piexif, XMP,
Mapillary-app JSON), read tolerantly, and a writer that writes EXIF the way a phone does.

`read_photo_meta` returns a `PhotoMeta` whose fields are ``None`` when the photo does not say, and
whose ``warnings`` name every fallback taken and every broken tag ignored (like OpenSfM's
``exif.py``; each is also logged, at DEBUG). A damaged EXIF segment costs only the damaged tags:
the TIFF structure is checked entry by entry before piexif sees it, and entries that point outside
the segment are dropped with a warning; a broken XMP packet costs only the XMP fields. Only a file
that is not an image at all (empty, garbage, a truncated header) raises `BadInputError`.

Conventions:

- ``width``/``height`` are the stored pixel grid (JPEG SOF / PNG IHDR / TIFF ImageWidth), before
  the EXIF ``orientation`` rotation is applied.
- ``lat_deg``/``lon_deg`` are WGS84 degrees, south and west negative; ``alt_m`` is metres as the
  phone wrote it (EXIF says "above sea level"; phones differ on geoid vs ellipsoid).
- ``time_unix_s`` is UTC seconds since 1970; ``time_source`` says where it came from and which
  time zone was applied.
- ``compass_deg`` is clockwise from north, ``compass_source`` says true or magnetic.
- ``accel_device_g`` is the Mapillary app's gravity vector in g, device frame.
- ``gimbal_*_deg``/``flight_*_deg`` are the camera's and the airframe's attitude as the drone
  writes them in XMP, degrees, unconverted: DJI (``drone-dji:GimbalPitchDegree`` ...) has pitch 0
  level and -90 nadir, yaw clockwise from north; Pix4D/Sentera ``Camera:Yaw/Pitch/Roll`` go to
  ``gimbal_*_deg`` in their writer's own convention. ``attitude_source`` says which
  (``"drone-dji XMP"``, ``"Camera XMP"``). ``relative_altitude_m`` is DJI's height above the
  take-off point, ``absolute_altitude_m`` its altitude (barometric/GNSS, m).
- HEIC/HEIF (iPhones since iOS 11) is read through pillow-heif: ``width``/``height`` are the
  pixel grid before the HEIF's rotation/mirroring (as for a JPEG, the grid the sensor wrote) and
  ``orientation`` the EXIF flag that turns it upright, so a HEIC and the JPEG of the same shot
  give the same `PhotoMeta`. pycolmap cannot read HEIC: `heif_to_jpeg` writes the JPEG copy SfM
  reads (that grid, with the EXIF and its Orientation).

Notes (``PhotoMeta.warnings``) are per photo; `summarize_notes` turns a folder's notes into one
line per kind, with a count and the first file, for the terminal and the run report.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import struct
import tempfile
import xml.etree.ElementTree as ET
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta, timezone, tzinfo
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import cv2
import numpy as np
import piexif

from pipeline.errors import BadInputError

__all__ = [
    "PhotoMeta",
    "heif_to_jpeg",
    "is_heif",
    "list_photos",
    "parse_timezone",
    "read_photo_meta",
    "summarize_notes",
    "write_photo_exif",
]

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: diagonal of a 36 x 24 mm frame, mm (the "35 mm equivalent" diagonal convention)
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
#: capture times outside [1980-01-01, 2100-01-01) UTC are rejected (as in pipeline.io.sensorlog)
MIN_UNIX_S = 315_532_800.0
MAX_UNIX_S = 4_102_444_800.0
#: a time-zone offset inferred from DateTimeOriginal - GPS time must round to a quarter hour
#: within this (GPS fixes can be a little stale)
TZ_INFER_TOLERANCE_S = 120.0
#: TrueHeading and MagneticHeading further apart than this cannot differ by declination alone
HEADING_DISAGREEMENT_DEG = 30.0
#: a Mapillary gravity vector longer than this (g) is refused, as accelerometer rows beyond
#: 1000 g are in pipeline.io.sensorlog
MAX_GRAVITY_G = 1000.0
#: bytes read before looking for the JPEG frame header (APP segments are at most 64 KiB each)
_HEAD_BYTES = 1 << 20

_MAGIC = {b"\xff\xd8\xff": "jpeg", b"\x89PNG\r\n\x1a\n": "png", b"II*\x00": "tiff",
          b"MM\x00*": "tiff"}
#: major brands of a HEIF still image's ``ftyp`` box (ISO/IEC 23008-12; AVIF is not read)
_HEIF_BRANDS = frozenset({b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"hevm", b"hevs",
                          b"mif1", b"msf1"})
#: bytes a file's kind is sniffed from (a HEIF ``ftyp`` box starts at byte 4)
_SNIFF_BYTES = 32
#: JPEG quality of the copy pycolmap reads of a HEIC photo, and the copy's format version (a
#: change of either invalidates the cached copies)
HEIF_JPEG_QUALITY = 95
HEIF_COPY_VERSION = 1
_FIX_NOT_IMAGE = "remove it from the images folder, or re-export it from the phone as JPEG"
_FIX_DAMAGED = "re-export or re-copy the photo from the phone, or remove it from the images folder"

# EXIF tag numbers used here (piexif.ImageIFD / ExifIFD / GPSIFD)
_IMG, _EXF, _GPS = piexif.ImageIFD, piexif.ExifIFD, piexif.GPSIFD
_POINTER_TAGS = {("0th", _IMG.ExifTag): "Exif", ("0th", _IMG.GPSTag): "GPS",
                 ("Exif", _EXF.InteroperabilityTag): "Interop"}
_TIFF_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_UNKNOWN_TAG = 0xFFFF  # a tag number piexif does not know: it skips such entries
_FOCAL_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}

# XMP (Adobe XMP spec part 3: the JPEG APP1 packet, PNG iTXt, TIFF tag 700)
_XMP_APP1 = b"http://ns.adobe.com/xap/1.0/\x00"
_XMP_EXTENSION_APP1 = b"http://ns.adobe.com/xmp/extension/\x00"
_RDF_NS = "http://www.w3.org/1999/02/22-rdf-syntax-ns#"
#: namespace URIs (without a trailing slash, lower case) -> the prefix the notes use
_XMP_NAMESPACES = {"http://www.dji.com/drone-dji/1.0": "drone-dji",
                   "http://pix4d.com/camera/1.0": "Camera"}
#: XMP attitude angles beyond this magnitude (deg) are refused
MAX_XMP_ANGLE_DEG = 360.0
#: XMP altitudes beyond this magnitude (m) are refused
MAX_XMP_ALTITUDE_M = 100_000.0
#: a kind of note with more distinct texts than this is summarised as one line
MAX_NOTE_VARIANTS = 3

_EXIF_DATETIME = re.compile(r"(\d{4})[:\-](\d\d)[:\-](\d\d)[ T](\d\d):(\d\d):(\d\d)(?:\.(\d+))?")
_UTC_OFFSET = re.compile(r"([+-])(\d\d):?(\d\d)")
_MAP_TIME = re.compile(r"(\d{4})_(\d\d)_(\d\d)_(\d\d)_(\d\d)_(\d\d)(?:_(\d{1,9}))?")


@dataclass(slots=True)
class PhotoMeta:
    """Metadata of one photo; every field is ``None`` (or ``""``) when the photo does not say."""

    path: str
    width: int | None = None  # stored pixel grid, px (before the orientation rotation)
    height: int | None = None
    make: str | None = None
    model: str | None = None
    orientation: int | None = None  # EXIF Orientation 1..8
    focal_length_mm: float | None = None
    focal_length_35mm: float | None = None  # 35 mm equivalent focal length, mm
    focal_px: float | None = None  # focal length in pixels of the stored grid
    lat_deg: float | None = None  # WGS84, south negative
    lon_deg: float | None = None  # WGS84, west negative
    alt_m: float | None = None  # as written by the phone ("above sea level"), below negative
    gps_accuracy_m: float | None = None  # horizontal 1-sigma-ish accuracy, m
    gps_accuracy_source: str = "none"  # GPSHPositioningError | MAPGPSAccuracyMeters | GPSDOP
    time_unix_s: float | None = None  # capture time, UTC seconds since 1970
    time_source: str = "none"  # e.g. "DateTimeOriginal+OffsetTimeOriginal"
    compass_deg: float | None = None  # heading, deg clockwise from north, [0, 360)
    compass_accuracy_deg: float | None = None
    compass_source: str = "none"  # e.g. "GPSImgDirection (true)", "MAPCompassHeading.TrueHeading"
    accel_device_g: tuple[float, float, float] | None = None  # gravity, g, device frame
    # attitude from XMP, degrees as written (DJI: pitch -90 = nadir, yaw clockwise from north)
    gimbal_pitch_deg: float | None = None
    gimbal_yaw_deg: float | None = None
    gimbal_roll_deg: float | None = None
    flight_pitch_deg: float | None = None
    flight_yaw_deg: float | None = None
    flight_roll_deg: float | None = None
    relative_altitude_m: float | None = None  # DJI: above the take-off point
    absolute_altitude_m: float | None = None  # DJI: the aircraft's altitude
    attitude_source: str = "none"  # "drone-dji XMP", "Camera XMP"
    file_format: str = ""  # "jpeg", "png", "tiff", "heif" (from the content)
    warnings: list[str] = field(default_factory=list)


class _Notes:
    """Collects a photo's warnings (fallbacks taken, broken tags ignored), each logged at DEBUG:
    a folder's notes reach the terminal and the run report once per kind, through
    `summarize_notes`, not once per photo."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.items: list[str] = []

    def fallback(self, message: str) -> None:
        self.items.append(message)
        logger.debug("%s: %s", self.path, message)

    def broken(self, message: str) -> None:
        self.items.append(message)
        logger.debug("%s: broken: %s", self.path, message)


# ----------------------------------------------------------------------------- file structure


def _sniff(head: bytes) -> str | None:
    """``"jpeg"``, ``"png"``, ``"tiff"``, ``"heif"`` from a file's first bytes, else None."""
    for magic, kind in _MAGIC.items():
        if head.startswith(magic):
            return kind
    if head[4:8] == b"ftyp" and head[8:12] in _HEIF_BRANDS:
        return "heif"
    return None


def is_heif(path: str | os.PathLike[str]) -> bool:
    """Whether the file is a HEIC/HEIF image, by content (False if it cannot be read)."""
    try:
        with open(path, "rb") as f:
            return _sniff(f.read(_SNIFF_BYTES)) == "heif"
    except OSError:
        return False


@dataclass(slots=True)
class _Scan:
    size: tuple[int, int] | None = None  # (width, height) from the file's own header
    tiff: bytes | None = None  # the EXIF TIFF structure (after "Exif\0\0")
    problem: str = ""  # why the structure walk stopped early, "" if it did not
    image_data_at: int = -1  # JPEG: where the first scan (the entropy-coded data) starts
    xmp: bytes | None = None  # the XMP packet (JPEG APP1, PNG iTXt, HEIF item)
    extended_xmp: bool = False  # JPEG: an extended XMP part (not read) is present
    heif_orientation: int | None = None  # HEIF: the EXIF flag its irot/imir amount to


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _scan_jpeg(data: bytes) -> _Scan:
    """Walk the JPEG marker segments up to the first scan: frame size and the EXIF payload."""
    scan = _Scan()
    pos = 2
    while True:
        if pos + 4 > len(data):
            scan.problem = f"file ends at byte {len(data)} before the image data"
            return scan
        if data[pos] != 0xFF:
            scan.problem = f"no JPEG marker at byte {pos}"
            return scan
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # segments without a length
            pos += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: the header is over
            if scan.size is None:
                scan.problem = "no frame header (SOF) before the image data"
            scan.image_data_at = pos
            return scan
        (length,) = struct.unpack_from(">H", data, pos + 2)
        end = pos + 2 + length
        if length < 2 or end > len(data):
            scan.problem = f"segment 0x{marker:02X} at byte {pos} runs past the end of the file"
            return scan
        payload = data[pos + 4:end]
        if marker == 0xE1 and payload.startswith(b"Exif\x00\x00") and scan.tiff is None:
            scan.tiff = payload[6:]
        elif marker == 0xE1 and payload.startswith(_XMP_APP1) and scan.xmp is None:
            scan.xmp = payload[len(_XMP_APP1):]
        elif marker == 0xE1 and payload.startswith(_XMP_EXTENSION_APP1):
            scan.extended_xmp = True
        elif marker in _SOF_MARKERS and len(payload) >= 5 and scan.size is None:
            height, width = struct.unpack_from(">HH", payload, 1)
            if width > 0 and height > 0:
                scan.size = (width, height)
        pos = end


def _scan_png(data: bytes) -> _Scan:
    """Walk the PNG chunks: IHDR size and an ``eXIf`` chunk (a TIFF structure), if any."""
    scan = _Scan()
    pos = 8
    while pos + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        body = data[pos + 8:pos + 8 + length]
        if len(body) < length:
            scan.problem = f"chunk {kind!r} at byte {pos} runs past the end of the file"
            return scan
        if kind == b"IHDR" and length >= 8:
            width, height = struct.unpack_from(">II", body)
            if width > 0 and height > 0:
                scan.size = (width, height)
        elif kind == b"eXIf" and scan.tiff is None:
            scan.tiff = body[6:] if body.startswith(b"Exif\x00\x00") else body
        elif kind == b"iTXt" and body.startswith(b"XML:com.adobe.xmp\x00") and scan.xmp is None:
            scan.xmp = _png_itxt_text(body)
        elif kind in (b"IDAT", b"IEND"):
            return scan
        pos += 12 + length
    scan.problem = "file ends before the image data"
    return scan


def _png_itxt_text(body: bytes) -> bytes:
    """The text of a PNG iTXt chunk (keyword, flags, language and translated keyword skipped;
    inflated when compressed); what cannot be unpacked is returned as is, for the XMP parser to
    report."""
    parts = body.split(b"\x00", 1)
    rest = parts[1] if len(parts) == 2 else b""
    if len(rest) < 2:
        return rest
    compressed, text = rest[0], rest[2:]
    fields = text.split(b"\x00", 2)  # language, translated keyword, text
    text = fields[2] if len(fields) == 3 else text
    if compressed:
        try:
            return zlib.decompressobj().decompress(text, 1 << 24)
        except zlib.error:
            return text
    return text


def _tiff_from_heif_exif(exif: bytes) -> bytes:
    """The TIFF structure in the EXIF bytes pillow-heif returns (``Exif\\0\\0`` + TIFF; some
    writers keep the HEIF item's 4-byte offset before it)."""
    if exif.startswith(b"Exif\x00\x00"):
        return exif[6:]
    for at in range(0, min(len(exif), 16)):
        if exif[at:at + 4] in (b"II*\x00", b"MM\x00*"):
            return exif[at:]
    return exif  # _sanitize_tiff reports that it has no TIFF header


def _display_transform(a: np.ndarray, orientation: int) -> np.ndarray:
    """The stored grid ``a`` as EXIF ``orientation`` says to show it (rows, columns first)."""
    return {1: lambda x: x, 2: lambda x: x[:, ::-1], 3: lambda x: x[::-1, ::-1],
            4: lambda x: x[::-1], 5: lambda x: np.swapaxes(x, 0, 1),
            6: lambda x: np.rot90(x, -1), 7: lambda x: np.rot90(x, -1)[::-1],
            8: lambda x: np.rot90(x, 1)}[orientation](a)


def _stored_from_display(a: np.ndarray, orientation: int) -> np.ndarray:
    """Undo `_display_transform`: the grid a sensor wrote, from the upright image."""
    inverse = {6: 8, 8: 6}.get(orientation, orientation)  # the others are their own inverse
    return _display_transform(a, inverse)


def _heif_orientation(transformations: Any) -> int | None:
    """The EXIF orientation that a HEIF image's transformations (pillow-heif's tuple of
    ``("irot", ccw_deg)``, ``("imir", axis)``, ``("clap", ...)``, applied in order) amount to, or
    None when they are not known."""
    if not isinstance(transformations, tuple):
        return None
    probe = np.arange(6).reshape(2, 3)
    out = probe
    for t in transformations:
        if not isinstance(t, tuple) or not t:
            return None
        if t[0] == "clap":  # a crop keeps the orientation
            continue
        if t[0] == "irot" and len(t) == 2 and isinstance(t[1], int) and t[1] % 90 == 0:
            out = np.rot90(out, t[1] // 90)  # counter-clockwise
        elif t[0] == "imir" and len(t) == 2 and t[1] in (0, 1):
            out = out[:, ::-1] if t[1] == 1 else out[::-1]  # 1: left-right, 0: top-bottom
        else:
            return None
    for orientation in range(1, 9):
        shown = _display_transform(probe, orientation)
        if shown.shape == out.shape and np.array_equal(shown, out):
            return orientation
    return None  # pragma: no cover - the eight cover every rotation and mirroring


def _open_heif(path: str | os.PathLike[str], p: str) -> Any:
    """pillow-heif's HeifFile (lazy: the pixels are decoded when used); BadInputError when
    pillow-heif is missing or libheif cannot parse the container."""
    try:
        import pillow_heif
    except ImportError as e:  # pragma: no cover - pillow-heif is a dependency
        raise BadInputError("a HEIC/HEIF photo, and pillow-heif (which reads them) is not "
                            "installed", path=p, fix="pip install pillow-heif, or export the "
                            "photos from the phone as JPEG") from e
    try:
        heif = pillow_heif.open_heif(path, convert_hdr_to_8bit=True)
        if len(heif) == 0:
            raise ValueError("no image in the file")
        return heif
    except (ValueError, RuntimeError, EOFError, SyntaxError, OSError, IndexError) as e:
        raise BadInputError(f"HEIC/HEIF container is damaged or unsupported (libheif: "
                            f"{str(e).strip() or type(e).__name__})", path=p,
                            fix=_FIX_DAMAGED) from None


def _heif_boxes_problem(path: str | os.PathLike[str]) -> str:
    """Why the top-level ISO-BMFF boxes of a HEIF do not tile the file ("" when they do): a
    box running past the end is a truncated file, whose pixels will not decode (libheif reads
    them lazily, so the header alone does not tell)."""
    try:
        with open(path, "rb") as f:
            end = os.fstat(f.fileno()).st_size
            pos = 0
            while pos + 8 <= end:
                f.seek(pos)
                size, kind = struct.unpack(">I4s", f.read(8))
                label = kind.decode("latin-1")
                if size == 1:  # a 64-bit size follows
                    raw = f.read(8)
                    if len(raw) < 8:
                        return f"box {label!r} at byte {pos} is cut short"
                    (size,) = struct.unpack(">Q", raw)
                elif size == 0:  # the box runs to the end of the file
                    return ""
                if size < 8:
                    return f"box {label!r} at byte {pos} has an invalid size {size}"
                if pos + size > end:
                    return (f"box {label!r} at byte {pos} runs past the end of the file: the "
                            "file is truncated, its pixels will not decode")
                pos += size
            return "" if pos == end else f"{end - pos} stray bytes at the end of the file"
    except OSError as e:  # pragma: no cover - it was just read
        return f"cannot be read again ({e.strerror or e})"


def _scan_heif(path: str | os.PathLike[str], p: str) -> _Scan:
    """Display size, EXIF, XMP and the rotation/mirroring of a HEIF's primary image."""
    heif = _open_heif(path, p)
    scan = _Scan()
    scan.problem = _heif_boxes_problem(path)
    info = heif.info
    w, h = heif.size
    if w > 0 and h > 0:
        scan.size = (int(w), int(h))  # upright: after the HEIF's transformations
    exif = info.get("exif")
    if isinstance(exif, bytes | bytearray) and exif:
        scan.tiff = _tiff_from_heif_exif(bytes(exif))
    xmp = info.get("xmp")
    if isinstance(xmp, bytes | bytearray) and xmp:
        scan.xmp = bytes(xmp)
    try:  # pillow-heif keeps the transformations on its C image (not a public attribute)
        primary = heif[heif.primary_index]
        scan.heif_orientation = _heif_orientation(primary._c_image.transformations)
    except (AttributeError, IndexError, TypeError):
        scan.heif_orientation = None
    return scan


def _sanitize_tiff(tiff: bytes, notes: _Notes) -> bytes | None:
    """A copy of an EXIF TIFF structure that piexif can load without raising or blowing up.

    piexif trusts every count and offset (a flipped count byte makes it build a gigabyte format
    string), so each IFD entry is checked here: an entry whose type is unknown, whose data lies
    outside the segment, or a pointer tag that points nowhere, is renamed to an unknown tag number
    (piexif skips those) and reported. Only the 0th, Exif, GPS and Interop IFDs are kept.
    """
    if len(tiff) < 8 or tiff[:4] not in (b"II*\x00", b"MM\x00*"):
        notes.broken("EXIF segment has no valid TIFF header: EXIF ignored")
        return None
    end = "<" if tiff[:2] == b"II" else ">"
    buf = bytearray(tiff)
    (ifd0,) = struct.unpack_from(end + "I", buf, 4)
    todo = [("0th", ifd0)]
    seen: set[int] = set()
    ok = False
    while todo:
        name, start = todo.pop()
        if start in seen:
            continue
        seen.add(start)
        if start + 2 > len(buf):
            notes.broken(f"EXIF {name} IFD offset {start} is outside the segment: IFD ignored")
            continue
        (count,) = struct.unpack_from(end + "H", buf, start)
        fits = (len(buf) - start - 2) // 12
        if count > fits:
            notes.broken(f"EXIF {name} IFD lists {count} entries but only {fits} fit: "
                         "the rest ignored")
            count = fits
            struct.pack_into(end + "H", buf, start, count)
        ok = ok or name == "0th"
        for i in range(count):
            at = start + 2 + 12 * i
            tag, typ, n, value = struct.unpack_from(end + "HHII", buf, at)
            if ((name, tag) in _POINTER_TAGS and typ in (4, 13) and n == 1
                    and value + 2 <= len(buf)):
                struct.pack_into(end + "H", buf, at + 2, 4)  # IFD type 13 -> LONG for piexif
                todo.append((_POINTER_TAGS[name, tag], value))
                continue
            size = _TIFF_TYPE_SIZE.get(typ, 0) * n
            damaged = (typ not in _TIFF_TYPE_SIZE or n == 0 or (name, tag) in _POINTER_TAGS
                       or (size > 4 and value + size > len(buf)))
            if damaged:
                label = piexif.TAGS.get("Image" if name == "0th" else name, {}).get(
                    tag, {"name": f"tag {tag}"})["name"]
                notes.broken(f"EXIF {name} {label} is damaged (type {typ}, count {n}, "
                             f"offset {value}): ignored")
                struct.pack_into(end + "H", buf, at, _UNKNOWN_TAG)
        if name == "0th":  # drop the 1st IFD (thumbnail): never needed, one more thing to break
            next_at = start + 2 + 12 * count
            if next_at + 4 <= len(buf):
                struct.pack_into(end + "I", buf, next_at, 0)
            else:
                buf.extend(b"\x00" * (next_at + 4 - len(buf)))
    return bytes(buf) if ok else None


def _load_exif(tiff: bytes | None, notes: _Notes) -> dict[str, dict[int, Any]]:
    """piexif's dict of IFDs (``"0th"``, ``"Exif"``, ``"GPS"``), empty IFDs when unreadable."""
    empty: dict[str, dict[int, Any]] = {"0th": {}, "Exif": {}, "GPS": {}}
    if tiff is None:
        notes.fallback("no EXIF in the file: all EXIF fields unknown")
        return empty
    clean = _sanitize_tiff(tiff, notes)
    if clean is None:
        return empty
    try:
        loaded = piexif.load(b"Exif\x00\x00" + clean)
    except (struct.error, ValueError, IndexError, KeyError, TypeError) as e:
        # _sanitize_tiff should leave nothing for piexif to trip on; if it does, say what it was
        notes.broken(f"EXIF unreadable by piexif ({type(e).__name__}: {e}): EXIF ignored")
        return empty
    return {k: loaded.get(k) or {} for k in empty}


# ----------------------------------------------------------------------------- tag values


def _ascii(value: Any) -> str | None:
    """A tag's text (up to its NUL), None when absent, blank or not UTF-8."""
    if isinstance(value, bytes):
        try:
            value = value.split(b"\x00", 1)[0].decode("utf-8")
        except UnicodeDecodeError:
            return None
    if not isinstance(value, str):
        return None
    value = value.strip()
    return value or None


def _number(value: Any) -> float | None:
    """A finite float from an EXIF rational ``(num, den)``, an integer or a float."""
    if isinstance(value, tuple) and len(value) == 1:
        value = value[0]
    if (isinstance(value, tuple) and len(value) == 2
            and all(isinstance(v, int) for v in value)):
        return value[0] / value[1] if value[1] != 0 else None
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def _numbers(value: Any, count: int) -> list[float] | None:
    if not isinstance(value, tuple) or len(value) != count:
        return None
    out = [_number(v) for v in value]
    return None if any(v is None for v in out) else out  # type: ignore[return-value]


def _integer(value: Any) -> int | None:
    if isinstance(value, tuple) and len(value) == 1:
        value = value[0]
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _tag(ifd: Mapping[int, Any], tag: int, convert: Callable[[Any], Any], label: str,
         notes: _Notes) -> Any:
    """``convert(ifd[tag])``, None when absent; an unreadable value is reported and ignored."""
    if tag not in ifd:
        return None
    value = convert(ifd[tag])
    if value is None:
        notes.broken(f"EXIF {label} = {_short(ifd[tag])} is unreadable: ignored")
    return value


def _map_number(value: Any) -> float | None:
    """A finite float from a Mapillary JSON value (the app writes numbers as strings)."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def _mapillary(description: str | None, notes: _Notes) -> dict[str, Any]:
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
                    hemispheres: str, limit_deg: float, notes: _Notes) -> float | None:
    """Signed degrees from D/M/S rationals and a N/S or E/W ref (``hemispheres`` = "NS"/"EW")."""
    if tag not in gps:
        return None
    dms = _numbers(gps[tag], 3)
    if dms is None:
        notes.broken(f"EXIF {label} = {_short(gps[tag])} is not degrees/minutes/seconds: ignored")
        return None
    d, m, s = dms
    if d < 0 or not 0 <= m < 60 or not 0 <= s <= 60:
        notes.broken(f"EXIF {label} = {d:g} deg {m:g}' {s:g}\" is out of range: ignored")
        return None
    deg = d + m / 60.0 + s / 3600.0
    ref = _ascii(gps.get(ref_tag))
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


def _position(gps: Mapping[int, Any], mapillary: Mapping[str, Any], notes: _Notes
              ) -> tuple[float | None, float | None, float | None]:
    """(lat_deg, lon_deg, alt_m) from the GPS IFD, else from the Mapillary JSON."""
    lat = _gps_coordinate(gps, _GPS.GPSLatitude, _GPS.GPSLatitudeRef, "GPSLatitude", "NS",
                          90.0, notes)
    lon = _gps_coordinate(gps, _GPS.GPSLongitude, _GPS.GPSLongitudeRef, "GPSLongitude", "EW",
                          180.0, notes)
    alt = _tag(gps, _GPS.GPSAltitude, _number, "GPSAltitude", notes)
    if alt is not None:
        ref = _integer(gps.get(_GPS.GPSAltitudeRef))
        if ref == 1:
            alt = -alt
        elif ref is None:
            notes.fallback("no GPSAltitudeRef: altitude taken as above sea level")
        elif ref != 0:
            notes.broken(f"EXIF GPSAltitudeRef = {ref} is not 0 or 1: taken as above sea level")
    if (lat is None or lon is None) and mapillary:
        map_lat = _map_number(mapillary.get("MAPLatitude"))
        map_lon = _map_number(mapillary.get("MAPLongitude"))
        if (map_lat is not None and map_lon is not None and abs(map_lat) <= 90
                and abs(map_lon) <= 180):
            lat, lon = map_lat, map_lon
            notes.fallback("no usable EXIF GPSLatitude/Longitude: position from "
                           "MAPLatitude/MAPLongitude")
            if alt is None:
                alt = _map_number(mapillary.get("MAPAltitude"))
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
              notes: _Notes) -> tuple[float | None, str]:
    """Horizontal accuracy, m: GPSHPositioningError, MAPGPSAccuracyMeters, GPSDOP * dop_to_m."""
    value = _tag(gps, _GPS.GPSHPositioningError, _number, "GPSHPositioningError", notes)
    if value is not None and value > 0:
        return value, "GPSHPositioningError"
    if value is not None:
        notes.broken(f"EXIF GPSHPositioningError = {value:g} is not a positive number: ignored")
    if "MAPGPSAccuracyMeters" in mapillary:
        value = _map_number(mapillary["MAPGPSAccuracyMeters"])
        if value is not None and value > 0:
            return value, "MAPGPSAccuracyMeters"
        notes.broken(f"MAPGPSAccuracyMeters = {_short(mapillary['MAPGPSAccuracyMeters'])} "
                     "is not a positive number: ignored")
    dop = _tag(gps, _GPS.GPSDOP, _number, "GPSDOP", notes)
    if dop is not None and dop > 0:
        notes.fallback(f"no GPSHPositioningError: accuracy = GPSDOP {dop:g} x {dop_to_m:g} m")
        return dop * dop_to_m, "GPSDOP"
    if dop is not None:
        notes.broken(f"EXIF GPSDOP = {dop:g} is not a positive number: ignored")
    return None, "none"


def _heading(value: Any) -> float | None:
    deg = _number(value) if not isinstance(value, str) else _map_number(value)
    if deg is None or not 0.0 <= deg <= 360.0:
        return None
    return deg % 360.0


def _compass(gps: Mapping[int, Any], mapillary: Mapping[str, Any], notes: _Notes
             ) -> tuple[float | None, float | None, str]:
    """(compass_deg, compass_accuracy_deg, source); a true heading is preferred to magnetic."""
    exif_deg = _tag(gps, _GPS.GPSImgDirection, _heading, "GPSImgDirection", notes)
    exif_ref = (_ascii(gps.get(_GPS.GPSImgDirectionRef)) or "").upper()
    heading = mapillary.get("MAPCompassHeading")
    heading = heading if isinstance(heading, dict) else {}
    if "MAPCompassHeading" in mapillary and not heading:
        notes.broken("MAPCompassHeading is not an object: ignored")
    map_true = _heading(heading.get("TrueHeading"))
    map_mag = _heading(heading.get("MagneticHeading"))
    accuracy = _map_number(heading.get("AccuracyDegrees"))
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


def _gravity(mapillary: Mapping[str, Any], notes: _Notes) -> tuple[float, float, float] | None:
    if "MAPAccelerometerVector" not in mapillary:
        return None
    vec = mapillary["MAPAccelerometerVector"]
    xyz = [_map_number(vec.get(k)) for k in "xyz"] if isinstance(vec, dict) else [None]
    if any(v is None for v in xyz):
        notes.broken(f"MAPAccelerometerVector = {_short(vec)} is not {{x, y, z}} numbers: ignored")
        return None
    norm = math.hypot(*xyz)
    if not norm <= MAX_GRAVITY_G:
        notes.broken(f"MAPAccelerometerVector |a| = {norm:.3g} g is beyond {MAX_GRAVITY_G:g} g: "
                     "ignored")
        return None
    return (xyz[0], xyz[1], xyz[2])  # type: ignore[return-value]


def _focal_px(meta: PhotoMeta, exif: Mapping[int, Any], sensor_width_mm: float | None,
              notes: _Notes) -> float | None:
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
    res = _number(exif.get(_EXF.FocalPlaneXResolution))
    unit_mm = _FOCAL_PLANE_UNIT_MM.get(_integer(exif.get(_EXF.FocalPlaneResolutionUnit)) or 2)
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


# ----------------------------------------------------------------------------- XMP

#: (XMP property, PhotoMeta field, limit, unit) read from DJI's drone-dji namespace
_DJI_XMP = (("GimbalPitchDegree", "gimbal_pitch_deg", MAX_XMP_ANGLE_DEG, "deg"),
            ("GimbalYawDegree", "gimbal_yaw_deg", MAX_XMP_ANGLE_DEG, "deg"),
            ("GimbalRollDegree", "gimbal_roll_deg", MAX_XMP_ANGLE_DEG, "deg"),
            ("FlightPitchDegree", "flight_pitch_deg", MAX_XMP_ANGLE_DEG, "deg"),
            ("FlightYawDegree", "flight_yaw_deg", MAX_XMP_ANGLE_DEG, "deg"),
            ("FlightRollDegree", "flight_roll_deg", MAX_XMP_ANGLE_DEG, "deg"),
            ("RelativeAltitude", "relative_altitude_m", MAX_XMP_ALTITUDE_M, "m"),
            ("AbsoluteAltitude", "absolute_altitude_m", MAX_XMP_ALTITUDE_M, "m"))
#: Pix4D/Sentera Camera namespace: the camera's attitude, into the gimbal fields
_CAMERA_XMP = (("Pitch", "gimbal_pitch_deg"), ("Yaw", "gimbal_yaw_deg"),
               ("Roll", "gimbal_roll_deg"))
_BOMS = ((b"\x00\x00\xfe\xff", "utf-32-be"), (b"\xff\xfe\x00\x00", "utf-32-le"),
         (b"\xef\xbb\xbf", "utf-8"), (b"\xfe\xff", "utf-16-be"), (b"\xff\xfe", "utf-16-le"))
_XML_DECLARATION = re.compile(r"\s*<\?xml\b[^>]*\?>")


def _xmp_text(packet: bytes, notes: _Notes) -> str | None:
    """An XMP packet as text: UTF-8, or UTF-16/32 by a byte-order mark (the encodings XMP
    allows); the padding after it (spaces, NULs) and an XML declaration are cut."""
    codec = "utf-8"
    for bom, name in _BOMS:
        if packet.startswith(bom):
            codec, packet = name, packet[len(bom):]
            break
    else:
        if packet[:2] == b"<\x00":
            codec = "utf-16-le"
        elif packet[:2] == b"\x00<":
            codec = "utf-16-be"
    try:
        text = packet.decode(codec)
    except UnicodeDecodeError as e:
        notes.broken(f"XMP packet is not {codec.upper()} text (byte {e.start}): XMP ignored")
        return None
    return _XML_DECLARATION.sub("", text.rstrip("\x00 \t\r\n"), count=1)


def _xmp_properties(packet: bytes, notes: _Notes) -> dict[tuple[str, str], str]:
    """``{(prefix, name): text}`` of the simple properties in the namespaces of
    `_XMP_NAMESPACES` (matched by URI, not by prefix) of every ``rdf:Description``, written as
    attributes or as child elements. A packet that does not parse is reported and gives ``{}``."""
    text = _xmp_text(packet, notes)
    if text is None:
        return {}
    if "<!DOCTYPE" in text or "<!ENTITY" in text:
        notes.broken("XMP packet has a DTD (<!DOCTYPE or <!ENTITY, never part of XMP): "
                     "XMP ignored")
        return {}
    try:
        root = ET.fromstring(text)
    except (ET.ParseError, ValueError) as e:
        notes.broken(f"XMP packet is not well-formed XML ({e}): XMP ignored, EXIF kept")
        return {}
    props: dict[tuple[str, str], str] = {}

    def add(tag: str, value: str | None) -> None:
        if value is None or not tag.startswith("{"):
            return
        uri, _, name = tag[1:].partition("}")
        prefix = _XMP_NAMESPACES.get(uri.rstrip("/").lower())
        if prefix is not None and (prefix, name) not in props:
            props[prefix, name] = value

    for desc in root.iter(f"{{{_RDF_NS}}}Description"):
        for tag, value in desc.attrib.items():
            add(tag, value)
        for child in desc:
            if len(child) == 0:
                add(child.tag, child.text)
    return props


def _xmp_number(props: Mapping[tuple[str, str], str], prefix: str, name: str, limit: float,
                unit: str, notes: _Notes) -> float | None:
    """A property's value (``"+39.80"``, ``"-89.90"``), None when absent; an unreadable or
    out-of-range value is reported and ignored."""
    if (prefix, name) not in props:
        return None
    text = props[prefix, name].strip()
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        notes.broken(f"XMP {prefix}:{name} = {_short(text)} is not a number: ignored")
        return None
    if abs(value) > limit:
        notes.broken(f"XMP {prefix}:{name} = {value:g} {unit} is beyond +-{limit:g} {unit}: "
                     "ignored")
        return None
    return value


def _xmp_attitude(meta: PhotoMeta, packet: bytes | None, notes: _Notes) -> None:
    """The gimbal/flight attitude and altitudes from DJI's XMP, else the camera attitude from
    Pix4D/Sentera's Camera namespace, into ``meta``."""
    if packet is None:
        return
    props = _xmp_properties(packet, notes)
    if not props:
        return
    sources = []
    for name, attr, limit, unit in _DJI_XMP:
        setattr(meta, attr, _xmp_number(props, "drone-dji", name, limit, unit, notes))
    if any(getattr(meta, attr) is not None for _, attr, _, unit in _DJI_XMP if unit == "deg"):
        sources.append("drone-dji XMP")
    camera = {attr: _xmp_number(props, "Camera", name, MAX_XMP_ANGLE_DEG, "deg", notes)
              for name, attr in _CAMERA_XMP}
    if any(v is not None for v in camera.values()):
        if any(getattr(meta, attr) is not None for attr in camera):
            notes.fallback("XMP has drone-dji gimbal angles and Camera:Yaw/Pitch/Roll: "
                           "using drone-dji's")
        else:
            for attr, value in camera.items():
                setattr(meta, attr, value)
            sources.append("Camera XMP")
    meta.attitude_source = " + ".join(sources) or "none"


# ----------------------------------------------------------------------------- time


#: what the notes call the option that sets the camera clock's zone (``fusemap run``)
TIMEZONE_OPTION = "--timezone or [run] timezone"
_TIMEZONE_OFFSET = re.compile(r"(?:UTC|GMT)?([+-])(\d{1,2})(?::?(\d\d))?", re.IGNORECASE)


def parse_timezone(text: str) -> tzinfo:
    """A camera clock's time zone from ``--timezone`` / ``[run] timezone``: an IANA name
    (``"Europe/Berlin"``, daylight saving applied per photo), ``"UTC"``/``"Z"``, or a fixed UTC
    offset (``"+02:00"``, ``"-0700"``, ``"+5:45"``, ``"UTC+2"``).

    Raises
    ------
    ValueError
        Anything else; the message (one line, to follow the value: ``"is not an IANA time zone
        name ..."``) says what is accepted.
    """
    value = text.strip() if isinstance(text, str) else ""
    accepted = "an IANA time zone name (e.g. Europe/Berlin) or a UTC offset (e.g. +02:00)"
    if not value:
        raise ValueError(f"is empty: give {accepted}")
    if value.upper() in ("UTC", "Z", "GMT"):
        return UTC
    m = _TIMEZONE_OFFSET.fullmatch(value)
    if m is not None:
        hours, minutes = int(m[2]), int(m[3] or 0)
        if hours * 60 + minutes > 14 * 60 or minutes > 59:
            raise ValueError("is beyond the UTC offsets -14:00..+14:00")
        total = hours * 60 + minutes
        return timezone(timedelta(minutes=-total if m[1] == "-" else total))
    try:
        return ZoneInfo(value)
    except (ZoneInfoNotFoundError, ValueError, OSError):
        raise ValueError(f"is not {accepted}") from None


def _zone_label(tz: tzinfo) -> str:
    """``Europe/Berlin`` for a named zone, ``+02:00`` for a fixed offset."""
    key = getattr(tz, "key", None)
    if isinstance(key, str):
        return key
    offset = tz.utcoffset(None)
    if offset is None:  # pragma: no cover - a tzinfo without a fixed offset and no name
        return str(tz)
    minutes = round(offset.total_seconds() / 60)
    return f"{'-' if minutes < 0 else '+'}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d}"


def _as_tzinfo(tz: tzinfo | float | None) -> tzinfo | None:
    if tz is None or isinstance(tz, tzinfo):
        return tz
    hours = float(tz)
    if not -14.0 <= hours <= 14.0:
        raise ValueError(f"tz_offset_h must satisfy -14 <= tz_offset_h <= 14 hours, got {tz}")
    return timezone(timedelta(hours=hours))


def _parse_offset(text: str | None) -> tzinfo | None:
    """``"+02:00"``, ``"-0700"``, ``"Z"`` -> a fixed-offset tzinfo, else None."""
    if text is None:
        return None
    if text.upper() == "Z":
        return UTC
    m = _UTC_OFFSET.fullmatch(text)
    if m is None or int(m[2]) > 14 or int(m[3]) > 59:
        return None
    minutes = int(m[2]) * 60 + int(m[3])
    return timezone(timedelta(minutes=-minutes if m[1] == "-" else minutes))


def _parse_map_zone(text: str) -> tzinfo | None:
    """Mapillary's MAPLocalTimeZone: iOS ``"Europe/Stockholm (GMT+2) offset 7200 (Daylight)"``,
    Android ``"+0200"``, or a bare zone name."""
    m = re.search(r"offset (-?[0-9]{1,6})\b", text)
    if m and abs(int(m[1])) <= 14 * 3600:
        return timezone(timedelta(seconds=int(m[1])))
    fixed = _parse_offset(text.strip())
    if fixed is not None:
        return fixed
    m = re.search(r"GMT([+-])(\d{1,2})(?::?(\d\d))?", text)
    if m and int(m[2]) <= 14:
        minutes = int(m[2]) * 60 + int(m[3] or 0)
        return timezone(timedelta(minutes=-minutes if m[1] == "-" else minutes))
    name = text.split(" ", 1)[0]
    if re.fullmatch(r"[A-Za-z_]+(/[A-Za-z0-9_+\-]+)+", name):
        try:
            return ZoneInfo(name)
        except (ZoneInfoNotFoundError, ValueError):
            return None
    return None


def _fraction(digits: str | None) -> float:
    """``"123"`` -> 0.123; digits past the ninth (below a nanosecond) are dropped."""
    digits = (digits or "")[:9]
    return int(digits) / 10 ** len(digits) if digits else 0.0


def _naive(parts: tuple[str | Any, ...]) -> datetime | None:
    """A naive datetime from (year, month, day, hour, minute, second) digit strings."""
    y, mo, d, h, mi, sec = (int(p) for p in parts[:6])
    try:
        return datetime(y, mo, d, h, mi, sec)
    except ValueError:
        return None


def _gps_utc(gps: Mapping[int, Any], notes: _Notes) -> float | None:
    """GPSDateStamp + GPSTimeStamp as UTC seconds, None if absent or broken."""
    if _GPS.GPSDateStamp not in gps or _GPS.GPSTimeStamp not in gps:
        return None
    date = _ascii(gps[_GPS.GPSDateStamp]) or ""
    hms = _numbers(gps[_GPS.GPSTimeStamp], 3)
    m = re.fullmatch(r"(\d{4})[:\-](\d\d)[:\-](\d\d)", date)
    day = _naive((m[1], m[2], m[3], "0", "0", "0")) if m else None
    if day is None or hms is None or not (0 <= hms[0] < 24 and 0 <= hms[1] < 60
                                          and 0 <= hms[2] < 61):
        notes.broken(f"EXIF GPSDateStamp/GPSTimeStamp = {date!r} {_short(gps[_GPS.GPSTimeStamp])} "
                     "is unreadable: ignored")
        return None
    return day.replace(tzinfo=UTC).timestamp() + hms[0] * 3600 + hms[1] * 60 + hms[2]


def _in_range(t: float, label: str, notes: _Notes) -> bool:
    if MIN_UNIX_S <= t < MAX_UNIX_S:
        return True
    year = 1970 + t / 31_556_952.0  # mean Gregorian year, s
    notes.broken(f"{label} gives the year {year:.0f}, outside 1980..2100: ignored")
    return False


def _exif_local_time(exif: Mapping[int, Any], which: str, notes: _Notes
                     ) -> tuple[datetime, float, str | None, str] | None:
    """(naive local time, fraction of a second, offset text, offset tag) of
    DateTime{Original,Digitized}."""
    tags = {"Original": (_EXF.DateTimeOriginal, _EXF.SubSecTimeOriginal,
                         _EXF.OffsetTimeOriginal),
            "Digitized": (_EXF.DateTimeDigitized, _EXF.SubSecTimeDigitized,
                          _EXF.OffsetTimeDigitized)}[which]
    text = _ascii(exif.get(tags[0]))
    if text is None:
        return None
    m = _EXIF_DATETIME.fullmatch(text)
    naive = _naive(m.groups()) if m else None
    if naive is None or m is None:
        notes.broken(f"EXIF DateTime{which} = {text!r} is not a valid date/time: ignored")
        return None
    sub = _ascii(exif.get(tags[1]))
    frac = _fraction(m[7])
    if sub is not None:
        if re.fullmatch(r"[0-9]+", sub):
            frac = _fraction(sub)
        else:
            notes.broken(f"EXIF SubSecTime{which} = {sub!r} is not digits: ignored")
    offset, offset_tag = _ascii(exif.get(tags[2])), f"OffsetTime{which}"
    if offset is None and _ascii(exif.get(_EXF.OffsetTime)) is not None:
        offset, offset_tag = _ascii(exif.get(_EXF.OffsetTime)), "OffsetTime"
        notes.fallback(f"no OffsetTime{which}: using OffsetTime {offset}")
    return naive, frac, offset, offset_tag


def _capture_time(exif: Mapping[int, Any], gps: Mapping[int, Any],
                  mapillary: Mapping[str, Any], tz: tzinfo | None, notes: _Notes
                  ) -> tuple[float | None, str]:
    """UTC capture time and where it came from (see `read_photo_meta`)."""
    gps_t = _gps_utc(gps, notes)

    def resolve(naive: datetime, frac: float, zone: tzinfo | None, label: str
                ) -> tuple[float | None, str]:
        if zone is not None:
            t = naive.replace(tzinfo=zone).timestamp() + frac
            return (t, label) if _in_range(t, label, notes) else (None, "none")
        as_utc = naive.replace(tzinfo=UTC).timestamp() + frac
        if tz is not None:
            t = naive.replace(tzinfo=tz).timestamp() + frac
            given = naive.replace(tzinfo=tz)
            notes.fallback(f"{label} has no time zone: used the given timezone "
                           f"{_zone_label(tz)} ({TIMEZONE_OPTION}), UTC offset {given:%z}")
            if gps_t is not None:
                quarter = round((as_utc - gps_t) / 900.0) * 900.0
                implied = naive.replace(tzinfo=timezone(timedelta(seconds=quarter)))
                if (abs(as_utc - gps_t - quarter) <= TZ_INFER_TOLERANCE_S
                        and abs(quarter) <= 14 * 3600 and abs(as_utc - t - quarter) > 1.0):
                    notes.broken(f"{label}: the given timezone {_zone_label(tz)} (UTC offset "
                                 f"{given:%z}) disagrees with the GPS time stamp, which implies "
                                 f"UTC offset {implied:%z}: check {TIMEZONE_OPTION}")
            return ((t, f"{label}+timezone option") if _in_range(t, label, notes)
                    else (None, "none"))
        if gps_t is not None:
            delta = as_utc - gps_t
            quarter = round(delta / 900.0) * 900.0
            if abs(delta - quarter) <= TZ_INFER_TOLERANCE_S and abs(quarter) <= 14 * 3600:
                zone = timezone(timedelta(seconds=quarter))
                notes.fallback(f"{label} has no time zone: UTC offset "
                               f"{naive.replace(tzinfo=zone):%z} inferred from the GPS time")
                t = as_utc - quarter
                return ((t, f"{label}+offset from GPS time") if _in_range(t, label, notes)
                        else (None, "none"))
        notes.broken(f"{label} has no time zone and no GPS time to infer one from: taken as UTC "
                     f"(may be off by hours; give the camera's zone with {TIMEZONE_OPTION}, e.g. "
                     "Europe/Berlin or +02:00)")
        return (as_utc, f"{label} taken as UTC") if _in_range(as_utc, label, notes) else (
            None, "none")

    missing = "no DateTimeOriginal"
    for which in ("Original", "Digitized"):
        local = _exif_local_time(exif, which, notes)
        if local is None:
            if which == "Original" and _EXF.DateTimeOriginal in exif:
                missing = "no usable DateTimeOriginal"
            continue
        naive, frac, offset_text, offset_tag = local
        zone = _parse_offset(offset_text)
        if offset_text is not None and zone is None:
            notes.broken(f"EXIF {offset_tag} = {offset_text!r} is not +HH:MM: ignored")
        label = f"DateTime{which}" + (f"+{offset_tag}" if zone is not None else "")
        t, source = resolve(naive, frac, zone, label)
        if t is not None:
            if which == "Digitized":
                notes.fallback(f"{missing}: time from {label}")
            return t, source
        missing = "no usable DateTimeOriginal"

    text = mapillary.get("MAPCaptureTime")
    if text is not None:
        m = _MAP_TIME.fullmatch(text) if isinstance(text, str) else None
        map_naive = _naive(m.groups()) if m else None
        if m is None or map_naive is None:
            notes.broken(f"MAPCaptureTime = {_short(text)} is not YYYY_MM_DD_hh_mm_ss_mmm: "
                         "ignored")
        else:
            zone_text = mapillary.get("MAPLocalTimeZone")
            zone = _parse_map_zone(zone_text) if isinstance(zone_text, str) else None
            if zone_text is not None and zone is None:
                notes.broken(f"MAPLocalTimeZone = {_short(zone_text)} is not understood: ignored")
            label = "MAPCaptureTime" + ("+MAPLocalTimeZone" if zone is not None else "")
            t, source = resolve(map_naive, _fraction(m[7]), zone, label)
            if t is not None:
                notes.fallback(f"{missing}: time from {label}")
                return t, source

    if gps_t is not None and _in_range(gps_t, "GPSDateStamp+GPSTimeStamp", notes):
        notes.fallback(f"{missing}: time from GPSDateStamp+GPSTimeStamp (UTC, the GPS fix time)")
        return gps_t, "GPSDateStamp+GPSTimeStamp"
    notes.fallback(f"{missing} and no other capture time in the photo")
    return None, "none"


# ----------------------------------------------------------------------------- public API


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
        raise BadInputError("empty file, not an image", path=p, fix=_FIX_NOT_IMAGE)
    kind = _sniff(data)
    if kind is None:
        raise BadInputError(f"not a JPEG, PNG or TIFF image, nor HEIC/HEIF (starts with "
                            f"{data[:8]!r})", path=p, fix=_FIX_NOT_IMAGE)
    if not complete and kind not in ("jpeg", "heif"):
        data = Path(path).read_bytes()
        complete = True
    notes = _Notes(p)

    scan = _Scan()
    if kind == "heif":
        scan = _scan_heif(path, p)
    elif kind == "jpeg":
        scan = _scan_jpeg(data)
        if scan.size is None and not complete:
            data = Path(path).read_bytes()
            complete = True
            scan = _scan_jpeg(data)
    elif kind == "png":
        scan = _scan_png(data)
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

    ifds = _load_exif(scan.tiff, notes)
    zeroth, exif, gps = ifds["0th"], ifds["Exif"], ifds["GPS"]

    size = scan.size
    if size is None and kind == "heif":
        raise BadInputError("HEIC/HEIF primary image has no size", path=p, fix=_FIX_DAMAGED)
    if size is None and kind == "tiff":
        w = _integer(zeroth.get(_IMG.ImageWidth))
        h = _integer(zeroth.get(_IMG.ImageLength))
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
                                path=p, fix=_FIX_DAMAGED)
        size = (int(decoded.shape[1]), int(decoded.shape[0]))
        notes.broken(f"image size not in the {kind.upper()} header: taken from decoding it")

    orientation = _tag(zeroth, _IMG.Orientation, _integer, "Orientation", notes)
    if orientation is not None and not 1 <= orientation <= 8:
        notes.broken(f"EXIF Orientation = {orientation} is not 1..8: ignored")
        orientation = None
    if kind == "heif":
        orientation, size = _heif_grid(scan, size, orientation, notes)
    if orientation is None and _IMG.Orientation not in zeroth:
        notes.fallback("no EXIF Orientation: caller should assume 1 (upright)")

    meta = PhotoMeta(path=p, width=size[0], height=size[1], file_format=kind)
    meta.orientation = orientation
    exif_w = _tag(exif, _EXF.PixelXDimension, _integer, "PixelXDimension", notes)
    exif_h = _tag(exif, _EXF.PixelYDimension, _integer, "PixelYDimension", notes)
    if exif_w is not None and exif_h is not None and (exif_w, exif_h) != size:
        notes.broken(f"EXIF PixelX/YDimension {exif_w}x{exif_h} differ from the image's "
                     f"{size[0]}x{size[1]}: using the image's")

    description = _tag(zeroth, _IMG.ImageDescription, _ascii, "ImageDescription", notes)
    mapillary = _mapillary(description, notes)

    meta.make = _tag(zeroth, _IMG.Make, _ascii, "Make", notes)
    meta.model = _tag(zeroth, _IMG.Model, _ascii, "Model", notes)
    for attr, key in (("make", "MAPDeviceMake"), ("model", "MAPDeviceModel")):
        value = mapillary.get(key)
        if getattr(meta, attr) is None and isinstance(value, str) and value.strip():
            setattr(meta, attr, value.strip())
            notes.fallback(f"no EXIF {attr.capitalize()}: using {key}")

    focal = _tag(exif, _EXF.FocalLength, _number, "FocalLength", notes)
    meta.focal_length_mm = focal if focal is not None and focal > 0 else None
    f35 = _tag(exif, _EXF.FocalLengthIn35mmFilm, _integer, "FocalLengthIn35mmFilm", notes)
    meta.focal_length_35mm = float(f35) if f35 else None  # 0 means "unknown" in EXIF
    meta.focal_px = _focal_px(meta, exif, sensor_width_mm, notes)

    meta.lat_deg, meta.lon_deg, meta.alt_m = _position(gps, mapillary, notes)
    meta.gps_accuracy_m, meta.gps_accuracy_source = _accuracy(gps, mapillary, default_dop_to_m,
                                                              notes)
    meta.time_unix_s, meta.time_source = _capture_time(exif, gps, mapillary,
                                                       _as_tzinfo(tz_offset_h), notes)
    meta.compass_deg, meta.compass_accuracy_deg, meta.compass_source = _compass(gps, mapillary,
                                                                                notes)
    meta.accel_device_g = _gravity(mapillary, notes)
    xmp = scan.xmp
    if xmp is None and _IMG.XMLPacket in zeroth:  # TIFF (and some JPEGs): XMP in IFD0 tag 700
        packet = zeroth[_IMG.XMLPacket]
        xmp = bytes(packet) if isinstance(packet, bytes | tuple) else None
    try:
        _xmp_attitude(meta, xmp, notes)
    except (ValueError, TypeError, OverflowError) as e:  # a value the parser let through
        notes.broken(f"XMP unreadable ({type(e).__name__}: {e}): XMP ignored")
    meta.warnings = notes.items
    return meta


def _heif_grid(scan: _Scan, size: tuple[int, int], exif_orientation: int | None,
               notes: _Notes) -> tuple[int | None, tuple[int, int]]:
    """(orientation, stored grid size) of a HEIF whose ``size`` is the upright (displayed)
    one: libheif applies the HEIF's own rotation/mirroring (irot/imir), which is what viewers
    show, so that wins over a disagreeing EXIF Orientation."""
    heif = scan.heif_orientation
    if heif is None:  # not known (another pillow-heif): Apple writes both alike
        orientation = exif_orientation
        if (exif_orientation or 1) != 1:
            notes.fallback("the HEIF's own rotation is not known to this pillow-heif: taken "
                           f"to be the EXIF Orientation {exif_orientation}")
    elif exif_orientation is None:
        orientation = heif if heif != 1 else None
        if heif != 1:
            notes.fallback(f"no EXIF Orientation: {heif} from the HEIF's own rotation/mirroring")
    elif exif_orientation != heif:
        notes.broken(f"EXIF Orientation {exif_orientation} disagrees with the HEIF's own "
                     f"rotation/mirroring ({heif}), which viewers apply: using {heif}")
        orientation = heif
    else:
        orientation = heif
    w, h = size
    return orientation, ((h, w) if (orientation or 1) >= 5 else (w, h))


def list_photos(images_dir: str | os.PathLike[str]) -> tuple[list[Path], list[str]]:
    """The JPEG/PNG/TIFF/HEIC/HEIF files directly in ``images_dir``, recognised by content
    (a HEIF by its ``ftyp`` brand), sorted by name.

    Returns ``(photos, skipped)``: ``skipped`` has one line per other entry (text files, empty
    files, folders, unreadable files) saying why; they are not an error.

    Raises
    ------
    BadInputError
        ``images_dir`` does not exist or is not a folder.
    """
    root = Path(images_dir)
    if not root.is_dir():
        raise BadInputError("images folder not found" if not root.exists() else "not a folder",
                            path=str(root), fix="point the project at the folder of photos")
    photos: list[Path] = []
    skipped: list[str] = []
    for entry in sorted(root.iterdir(), key=lambda q: q.name):
        # a name that is not UTF-8 (Latin-1 from an old camera or a zip) is shown escaped
        name = os.fsencode(entry.name).decode("utf-8", errors="backslashreplace")
        if entry.is_dir():
            skipped.append(f"{name}: a folder, not searched")
            continue
        try:
            with open(entry, "rb") as f:
                head = f.read(_SNIFF_BYTES)
        except OSError as e:
            skipped.append(f"{name}: cannot read ({e.strerror or e})")
            continue
        if _sniff(head) is not None:
            photos.append(entry)
        elif not head:
            skipped.append(f"{name}: empty file")
        else:
            skipped.append(f"{name}: not a JPEG, PNG or TIFF, nor HEIC/HEIF (starts with "
                           f"{head[:8]!r})")
    for line in skipped:
        logger.info("%s: skipped %s", root, line)
    return photos, skipped


# ----------------------------------------------------------------------------- notes

_NOTE_VALUE = re.compile(r"b?'[^']*'|\"[^\"]*\"|[-+]?\d+(?:[.:x]\d+)*(?:e[-+]?\d+)?")


def _note_kind(note: str) -> str:
    """A note with its values (numbers, quoted text) masked: notes of one kind share it."""
    return _NOTE_VALUE.sub("#", note)


def summarize_notes(notes_by_file: Mapping[str, Sequence[str]]) -> list[str]:
    """One line per kind of note over a folder of photos, in the order they first appear.

    ``notes_by_file`` maps a file name to its `PhotoMeta.warnings` (in the folder's order). A note
    that only one photo has is ``"IMG_0007.jpg: <note>"``; one that several have is
    ``"23 photos: <note> (first: IMG_0001.jpg)"``. Notes of one kind whose values differ (UTC
    offsets, sizes) get a line per distinct text while there are at most `MAX_NOTE_VARIANTS` of
    them, else one line for the kind, naming the first photo's values.
    """
    kinds: dict[str, dict[str, list[str]]] = {}
    for name, notes in notes_by_file.items():
        for note in dict.fromkeys(notes):  # a photo counts once per note
            kinds.setdefault(_note_kind(note), {}).setdefault(note, []).append(name)

    def line(text: str, files: list[str], varied: bool = False) -> str:
        if len(files) == 1:
            return f"{files[0]}: {text}"
        more = "; the values differ from photo to photo: each photo's notes are under " \
               "photos.notes in report.json" if varied else ""
        return f"{len(files)} photos: {text} (first: {files[0]}{more})"

    out: list[str] = []
    for texts in kinds.values():
        if len(texts) <= MAX_NOTE_VARIANTS:
            out.extend(line(text, files) for text, files in texts.items())
        else:
            files = list(dict.fromkeys(f for fs in texts.values() for f in fs))
            order = {name: i for i, name in enumerate(notes_by_file)}
            files.sort(key=order.__getitem__)
            first = next(t for t, fs in texts.items() if files[0] in fs)
            out.append(line(first, files, varied=True))
    return out


# ----------------------------------------------------------------------------- HEIF -> JPEG


def _exif_for_copy(tiff: bytes | None, orientation: int | None) -> bytes | None:
    """EXIF for the JPEG copy of a HEIF: its tags (those piexif knows, without the maker note
    and the thumbnail) with ``Orientation`` set to ``orientation``; the tags COLMAP reads (make,
    model, focal lengths, GPS) alone when the whole does not fit a JPEG APP1 segment or does
    not dump; None when there is nothing to write."""
    ifds: dict[str, dict[int, Any]] = {"0th": {}, "Exif": {}, "GPS": {}}
    clean = _sanitize_tiff(tiff, _Notes("")) if tiff else None  # read_photo_meta reported it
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
    meta = read_photo_meta(src)
    if meta.file_format != "heif":
        raise BadInputError(f"not a HEIC/HEIF photo but {meta.file_format.upper()}", path=p,
                            fix="convert only HEIC/HEIF photos")
    heif = _open_heif(src, p)
    try:
        pixels = np.asarray(heif[heif.primary_index])  # decoded, upright
    except (ValueError, RuntimeError, EOFError, SyntaxError, OSError, TypeError) as e:
        raise BadInputError(f"HEIC/HEIF image data cannot be decoded (libheif: "
                            f"{str(e).strip() or type(e).__name__})", path=p,
                            fix=_FIX_DAMAGED) from None
    if pixels.dtype == np.uint16:  # HDR that pillow-heif did not reduce (scaled to 16 bits)
        pixels = (pixels >> 8).astype(np.uint8)
    elif pixels.dtype != np.uint8:
        raise BadInputError(f"HEIC/HEIF pixels of type {pixels.dtype} are not supported",
                            path=p, fix="export the photo from the phone as JPEG")
    if pixels.ndim == 3 and pixels.shape[2] in (2, 4):  # an alpha channel: dropped
        pixels = pixels[..., :-1]
    stored = np.ascontiguousarray(_stored_from_display(pixels, meta.orientation or 1))
    if stored.ndim == 3 and stored.shape[2] == 3:
        stored = cv2.cvtColor(stored, cv2.COLOR_RGB2BGR)
    elif stored.ndim == 3:
        stored = stored[..., 0]
    ok, buf = cv2.imencode(".jpg", stored, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 grid
        raise BadInputError("HEIC/HEIF pixels cannot be written as JPEG", path=p,
                            fix=_FIX_DAMAGED)
    jpeg = buf.tobytes()
    exif = heif.info.get("exif")
    exif_bytes = _exif_for_copy(_tiff_from_heif_exif(bytes(exif)) if exif else None,
                                meta.orientation)
    if exif_bytes is not None:
        out = io.BytesIO()
        piexif.insert(exif_bytes, jpeg, out)
        jpeg = out.getvalue()
    elif exif:
        meta.warnings.append("EXIF not carried into the JPEG copy SfM reads: SfM assumes a "
                             "default focal length and no orientation")
    target = Path(dst)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(jpeg)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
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
    scan = _scan_jpeg(data) if data.startswith(b"\xff\xd8\xff") else None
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
        scan = _scan_jpeg(stripped)
        if scan.tiff is None:
            break
        buf = io.BytesIO()
        piexif.remove(stripped, buf)
        stripped = buf.getvalue()
    out = io.BytesIO()
    piexif.insert(exif_bytes, stripped, out)

    target = Path(out_path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(out.getvalue())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
