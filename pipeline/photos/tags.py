"""EXIF tags as piexif reads them: the TIFF structure checked entry by entry before piexif sees
it (a damaged segment costs only the damaged tags), and tag values converted tolerantly (an
unreadable value is a note, not an error)."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from typing import Any

import piexif

from pipeline.photos.meta import Notes

__all__ = ["load_exif", "map_number", "read_tag", "sanitize_tiff", "short_repr", "tag_integer",
           "tag_number", "tag_numbers", "tag_text"]

# EXIF tag numbers used here (piexif.ImageIFD / ExifIFD)
_IMG, _EXF = piexif.ImageIFD, piexif.ExifIFD
_POINTER_TAGS = {("0th", _IMG.ExifTag): "Exif", ("0th", _IMG.GPSTag): "GPS",
                 ("Exif", _EXF.InteroperabilityTag): "Interop"}
_TIFF_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_UNKNOWN_TAG = 0xFFFF  # a tag number piexif does not know: it skips such entries


def sanitize_tiff(tiff: bytes, notes: Notes) -> bytes | None:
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


def load_exif(tiff: bytes | None, notes: Notes) -> dict[str, dict[int, Any]]:
    """piexif's dict of IFDs (``"0th"``, ``"Exif"``, ``"GPS"``), empty IFDs when unreadable."""
    empty: dict[str, dict[int, Any]] = {"0th": {}, "Exif": {}, "GPS": {}}
    if tiff is None:
        notes.fallback("no EXIF in the file: all EXIF fields unknown")
        return empty
    clean = sanitize_tiff(tiff, notes)
    if clean is None:
        return empty
    try:
        loaded = piexif.load(b"Exif\x00\x00" + clean)
    except (struct.error, ValueError, IndexError, KeyError, TypeError) as e:
        # sanitize_tiff should leave nothing for piexif to trip on; if it does, say what it was
        notes.broken(f"EXIF unreadable by piexif ({type(e).__name__}: {e}): EXIF ignored")
        return empty
    return {k: loaded.get(k) or {} for k in empty}


# ----------------------------------------------------------------------------- tag values


def tag_text(value: Any) -> str | None:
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


def tag_number(value: Any) -> float | None:
    """A finite float from an EXIF rational ``(num, den)``, an integer or a float."""
    if isinstance(value, tuple) and len(value) == 1:
        value = value[0]
    if (isinstance(value, tuple) and len(value) == 2
            and all(isinstance(v, int) for v in value)):
        return value[0] / value[1] if value[1] != 0 else None
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def tag_numbers(value: Any, count: int) -> list[float] | None:
    if not isinstance(value, tuple) or len(value) != count:
        return None
    out = [tag_number(v) for v in value]
    return None if any(v is None for v in out) else out  # type: ignore[return-value]


def tag_integer(value: Any) -> int | None:
    if isinstance(value, tuple) and len(value) == 1:
        value = value[0]
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def short_repr(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def read_tag(ifd: Mapping[int, Any], tag: int, convert: Callable[[Any], Any], label: str,
             notes: Notes) -> Any:
    """``convert(ifd[tag])``, None when absent; an unreadable value is reported and ignored."""
    if tag not in ifd:
        return None
    value = convert(ifd[tag])
    if value is None:
        notes.broken(f"EXIF {label} = {short_repr(ifd[tag])} is unreadable: ignored")
    return value


def map_number(value: Any) -> float | None:
    """A finite float from a Mapillary JSON value (the app writes numbers as strings)."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None
