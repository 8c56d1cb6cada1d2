"""Photo files: what kind a file is (by content, not name), which files of a folder are photos
(`list_photos`), and where a JPEG's or a PNG's size, EXIF and XMP are (its segment walk)."""

from __future__ import annotations

import logging
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import BadInputError

__all__ = ["SNIFF_BYTES", "Scan", "list_photos", "scan_jpeg", "scan_png", "sniff"]

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

_MAGIC = {b"\xff\xd8\xff": "jpeg", b"\x89PNG\r\n\x1a\n": "png", b"II*\x00": "tiff",
          b"MM\x00*": "tiff"}
#: major brands of a HEIF still image's ``ftyp`` box (ISO/IEC 23008-12; AVIF is not read)
_HEIF_BRANDS = frozenset({b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"hevm", b"hevs",
                          b"mif1", b"msf1"})
#: bytes a file's kind is sniffed from (a HEIF ``ftyp`` box starts at byte 4)
SNIFF_BYTES = 32
#: the APP1 signatures of a JPEG's XMP packet and of extended XMP (Adobe XMP spec part 3)
_XMP_APP1 = b"http://ns.adobe.com/xap/1.0/\x00"
_XMP_EXTENSION_APP1 = b"http://ns.adobe.com/xmp/extension/\x00"


def sniff(head: bytes) -> str | None:
    """``"jpeg"``, ``"png"``, ``"tiff"``, ``"heif"`` from a file's first bytes, else None."""
    for magic, kind in _MAGIC.items():
        if head.startswith(magic):
            return kind
    if head[4:8] == b"ftyp" and head[8:12] in _HEIF_BRANDS:
        return "heif"
    return None


@dataclass(slots=True)
class Scan:
    size: tuple[int, int] | None = None  # (width, height) from the file's own header
    tiff: bytes | None = None  # the EXIF TIFF structure (after "Exif\0\0")
    problem: str = ""  # why the structure walk stopped early, "" if it did not
    image_data_at: int = -1  # JPEG: where the first scan (the entropy-coded data) starts
    xmp: bytes | None = None  # the XMP packet (JPEG APP1, PNG iTXt, HEIF item)
    extended_xmp: bool = False  # JPEG: an extended XMP part (not read) is present
    heif_orientation: int | None = None  # HEIF: the EXIF flag its irot/imir amount to


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def scan_jpeg(data: bytes) -> Scan:
    """Walk the JPEG marker segments up to the first scan: frame size and the EXIF payload."""
    scan = Scan()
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


def scan_png(data: bytes) -> Scan:
    """Walk the PNG chunks: IHDR size and an ``eXIf`` chunk (a TIFF structure), if any."""
    scan = Scan()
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
                head = f.read(SNIFF_BYTES)
        except OSError as e:
            skipped.append(f"{name}: cannot read ({e.strerror or e})")
            continue
        if sniff(head) is not None:
            photos.append(entry)
        elif not head:
            skipped.append(f"{name}: empty file")
        else:
            skipped.append(f"{name}: not a JPEG, PNG or TIFF, nor HEIC/HEIF (starts with "
                           f"{head[:8]!r})")
    for line in skipped:
        logger.info("%s: skipped %s", root, line)
    return photos, skipped
