"""XMP (Adobe XMP spec: the JPEG APP1 packet, PNG iTXt, TIFF tag 700, the HEIF's XMP item): the
drone attitude and altitudes, from DJI's ``drone-dji:`` namespace or Pix4D/Sentera's
``Camera:``. A packet that does not parse is a note, and costs only the XMP fields."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping

from pipeline.photos.meta import Notes, PhotoMeta
from pipeline.photos.tags import short_repr

__all__ = ["MAX_XMP_ALTITUDE_M", "MAX_XMP_ANGLE_DEG", "xmp_attitude"]

_RDF_NS = "http://www.w3.org/1999/02/22-rdf-syntax-ns#"
#: namespace URIs (without a trailing slash, lower case) -> the prefix the notes use
_XMP_NAMESPACES = {"http://www.dji.com/drone-dji/1.0": "drone-dji",
                   "http://pix4d.com/camera/1.0": "Camera"}
#: XMP attitude angles beyond this magnitude (deg) are refused
MAX_XMP_ANGLE_DEG = 360.0
#: XMP altitudes beyond this magnitude (m) are refused
MAX_XMP_ALTITUDE_M = 100_000.0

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


def _xmp_text(packet: bytes, notes: Notes) -> str | None:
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


def _xmp_properties(packet: bytes, notes: Notes) -> dict[tuple[str, str], str]:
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
                unit: str, notes: Notes) -> float | None:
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
        notes.broken(f"XMP {prefix}:{name} = {short_repr(text)} is not a number: ignored")
        return None
    if abs(value) > limit:
        notes.broken(f"XMP {prefix}:{name} = {value:g} {unit} is beyond +-{limit:g} {unit}: "
                     "ignored")
        return None
    return value


def xmp_attitude(meta: PhotoMeta, packet: bytes | None, notes: Notes) -> None:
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
