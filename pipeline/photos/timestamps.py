"""A photo's capture time in UTC: DateTimeOriginal and its offset, the fallbacks (DateTimeDigitized,
Mapillary's MAPCaptureTime, the GPS time stamp), and the camera clock's time zone when the
photo records none (given by ``--timezone`` / ``[run] timezone``, or inferred from the GPS
time)."""

from __future__ import annotations

import re
from collections.abc import Mapping
from datetime import UTC, datetime, timedelta, timezone, tzinfo
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import piexif

from pipeline.photos.meta import Notes
from pipeline.photos.tags import short_repr, tag_numbers, tag_text

__all__ = ["MAX_UNIX_S", "MIN_UNIX_S", "TIMEZONE_OPTION", "as_tzinfo", "parse_timezone",
           "read_capture_time"]

# EXIF tag numbers used here (piexif.ExifIFD / GPSIFD)
_EXF, _GPS = piexif.ExifIFD, piexif.GPSIFD
#: capture times outside [1980-01-01, 2100-01-01) UTC are rejected (as in pipeline.io.screening)
MIN_UNIX_S = 315_532_800.0
MAX_UNIX_S = 4_102_444_800.0
#: a time-zone offset inferred from DateTimeOriginal - GPS time must round to a quarter hour
#: within this (GPS fixes can be a little stale)
TZ_INFER_TOLERANCE_S = 120.0

_EXIF_DATETIME = re.compile(r"(\d{4})[:\-](\d\d)[:\-](\d\d)[ T](\d\d):(\d\d):(\d\d)(?:\.(\d+))?")
_UTC_OFFSET = re.compile(r"([+-])(\d\d):?(\d\d)")
_MAP_TIME = re.compile(r"(\d{4})_(\d\d)_(\d\d)_(\d\d)_(\d\d)_(\d\d)(?:_(\d{1,9}))?")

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


def as_tzinfo(tz: tzinfo | float | None) -> tzinfo | None:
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


def _gps_utc(gps: Mapping[int, Any], notes: Notes) -> float | None:
    """GPSDateStamp + GPSTimeStamp as UTC seconds, None if absent or broken."""
    if _GPS.GPSDateStamp not in gps or _GPS.GPSTimeStamp not in gps:
        return None
    date = tag_text(gps[_GPS.GPSDateStamp]) or ""
    hms = tag_numbers(gps[_GPS.GPSTimeStamp], 3)
    m = re.fullmatch(r"(\d{4})[:\-](\d\d)[:\-](\d\d)", date)
    day = _naive((m[1], m[2], m[3], "0", "0", "0")) if m else None
    if day is None or hms is None or not (0 <= hms[0] < 24 and 0 <= hms[1] < 60
                                          and 0 <= hms[2] < 61):
        notes.broken(f"EXIF GPSDateStamp/GPSTimeStamp = {date!r} "
                     f"{short_repr(gps[_GPS.GPSTimeStamp])} is unreadable: ignored")
        return None
    return day.replace(tzinfo=UTC).timestamp() + hms[0] * 3600 + hms[1] * 60 + hms[2]


def _in_range(t: float, label: str, notes: Notes) -> bool:
    if MIN_UNIX_S <= t < MAX_UNIX_S:
        return True
    year = 1970 + t / 31_556_952.0  # mean Gregorian year, s
    notes.broken(f"{label} gives the year {year:.0f}, outside 1980..2100: ignored")
    return False


def _exif_local_time(exif: Mapping[int, Any], which: str, notes: Notes
                     ) -> tuple[datetime, float, str | None, str] | None:
    """(naive local time, fraction of a second, offset text, offset tag) of
    DateTime{Original,Digitized}."""
    tags = {"Original": (_EXF.DateTimeOriginal, _EXF.SubSecTimeOriginal,
                         _EXF.OffsetTimeOriginal),
            "Digitized": (_EXF.DateTimeDigitized, _EXF.SubSecTimeDigitized,
                          _EXF.OffsetTimeDigitized)}[which]
    text = tag_text(exif.get(tags[0]))
    if text is None:
        return None
    m = _EXIF_DATETIME.fullmatch(text)
    naive = _naive(m.groups()) if m else None
    if naive is None or m is None:
        notes.broken(f"EXIF DateTime{which} = {text!r} is not a valid date/time: ignored")
        return None
    sub = tag_text(exif.get(tags[1]))
    frac = _fraction(m[7])
    if sub is not None:
        if re.fullmatch(r"[0-9]+", sub):
            frac = _fraction(sub)
        else:
            notes.broken(f"EXIF SubSecTime{which} = {sub!r} is not digits: ignored")
    offset, offset_tag = tag_text(exif.get(tags[2])), f"OffsetTime{which}"
    if offset is None and tag_text(exif.get(_EXF.OffsetTime)) is not None:
        offset, offset_tag = tag_text(exif.get(_EXF.OffsetTime)), "OffsetTime"
        notes.fallback(f"no OffsetTime{which}: using OffsetTime {offset}")
    return naive, frac, offset, offset_tag


def read_capture_time(exif: Mapping[int, Any], gps: Mapping[int, Any],
                      mapillary: Mapping[str, Any], tz: tzinfo | None, notes: Notes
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
                notes.clock(f"{label} has no time zone: UTC offset "
                            f"{naive.replace(tzinfo=zone):%z} inferred from the GPS time")
                t = as_utc - quarter
                return ((t, f"{label}+offset from GPS time") if _in_range(t, label, notes)
                        else (None, "none"))
        notes.clock(f"{label} has no time zone and no GPS time to infer one from: taken as UTC "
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
            notes.broken(f"MAPCaptureTime = {short_repr(text)} is not YYYY_MM_DD_hh_mm_ss_mmm: "
                         "ignored")
        else:
            zone_text = mapillary.get("MAPLocalTimeZone")
            zone = _parse_map_zone(zone_text) if isinstance(zone_text, str) else None
            if zone_text is not None and zone is None:
                notes.broken(f"MAPLocalTimeZone = {short_repr(zone_text)} is not understood: "
                             "ignored")
            label = "MAPCaptureTime" + ("+MAPLocalTimeZone" if zone is not None else "")
            t, source = resolve(map_naive, _fraction(m[7]), zone, label)
            if t is not None:
                # with its zone, Mapillary's capture time is as good as a zoned EXIF time
                (notes.info if zone is not None else notes.fallback)(
                    f"{missing}: time from {label}")
                return t, source

    if gps_t is not None and _in_range(gps_t, "GPSDateStamp+GPSTimeStamp", notes):
        notes.fallback(f"{missing}: time from GPSDateStamp+GPSTimeStamp (UTC, the GPS fix time)")
        return gps_t, "GPSDateStamp+GPSTimeStamp"
    notes.fallback(f"{missing} and no other capture time in the photo")
    return None, "none"
