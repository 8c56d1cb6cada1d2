"""HEIC/HEIF photos (iPhones since iOS 11) through pillow-heif: the container opened and checked,
its size, EXIF and XMP, and its own rotation/mirroring as the EXIF orientation flag that turns
the stored grid upright (so a HEIC and the JPEG of the same shot give the same `PhotoMeta`)."""

from __future__ import annotations

import os
import struct
from typing import Any

import numpy as np

from pipeline.errors import BadInputError
from pipeline.photos.files import SNIFF_BYTES, Scan, sniff
from pipeline.photos.meta import FIX_DAMAGED, Notes

__all__ = ["heif_grid", "is_heif", "open_heif", "scan_heif", "stored_from_display",
           "tiff_from_heif_exif"]


def is_heif(path: str | os.PathLike[str]) -> bool:
    """Whether the file is a HEIC/HEIF image, by content (False if it cannot be read)."""
    try:
        with open(path, "rb") as f:
            return sniff(f.read(SNIFF_BYTES)) == "heif"
    except OSError:
        return False


def tiff_from_heif_exif(exif: bytes) -> bytes:
    """The TIFF structure in the EXIF bytes pillow-heif returns (``Exif\\0\\0`` + TIFF; some
    writers keep the HEIF item's 4-byte offset before it)."""
    if exif.startswith(b"Exif\x00\x00"):
        return exif[6:]
    for at in range(0, min(len(exif), 16)):
        if exif[at:at + 4] in (b"II*\x00", b"MM\x00*"):
            return exif[at:]
    return exif  # sanitize_tiff reports that it has no TIFF header


def _display_transform(a: np.ndarray, orientation: int) -> np.ndarray:
    """The stored grid ``a`` as EXIF ``orientation`` says to show it (rows, columns first)."""
    return {1: lambda x: x, 2: lambda x: x[:, ::-1], 3: lambda x: x[::-1, ::-1],
            4: lambda x: x[::-1], 5: lambda x: np.swapaxes(x, 0, 1),
            6: lambda x: np.rot90(x, -1), 7: lambda x: np.rot90(x, -1)[::-1],
            8: lambda x: np.rot90(x, 1)}[orientation](a)


def stored_from_display(a: np.ndarray, orientation: int) -> np.ndarray:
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


def open_heif(path: str | os.PathLike[str], p: str) -> Any:
    """pillow-heif's HeifFile (lazy: the pixels are decoded when used); BadInputError when
    pillow-heif is missing or libheif cannot parse the container."""
    try:  # pillow-heif (libheif) is heavy: imported for HEIC photos only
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
                            fix=FIX_DAMAGED) from None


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


def scan_heif(path: str | os.PathLike[str], p: str) -> Scan:
    """Display size, EXIF, XMP and the rotation/mirroring of a HEIF's primary image."""
    heif = open_heif(path, p)
    scan = Scan()
    scan.problem = _heif_boxes_problem(path)
    info = heif.info
    w, h = heif.size
    if w > 0 and h > 0:
        scan.size = (int(w), int(h))  # upright: after the HEIF's transformations
    exif = info.get("exif")
    if isinstance(exif, bytes | bytearray) and exif:
        scan.tiff = tiff_from_heif_exif(bytes(exif))
    xmp = info.get("xmp")
    if isinstance(xmp, bytes | bytearray) and xmp:
        scan.xmp = bytes(xmp)
    try:  # pillow-heif keeps the transformations on its C image (not a public attribute)
        primary = heif[heif.primary_index]
        scan.heif_orientation = _heif_orientation(primary._c_image.transformations)
    except (AttributeError, IndexError, TypeError):
        scan.heif_orientation = None
    return scan


def heif_grid(scan: Scan, size: tuple[int, int], exif_orientation: int | None,
              notes: Notes) -> tuple[int | None, tuple[int, int]]:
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
