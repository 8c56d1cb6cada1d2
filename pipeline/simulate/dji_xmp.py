"""DJI's XMP packet, written as a DJI Phantom 3 (camera FC300S) writes it, and its JPEG APP1
segment (:func:`pipeline.photos.xmp.xmp_attitude` reads it back)."""

from __future__ import annotations

import datetime as dt

#: the camera the packet names (tiff:Make / tiff:Model)
DJI_MAKE = "DJI"
DJI_MODEL = "FC300S"
DJI_NAMESPACE = "http://www.dji.com/drone-dji/1.0/"
XMP_APP1_HEADER = b"http://ns.adobe.com/xap/1.0/\x00"


def _signed(value: float, decimals: int = 2) -> str:
    """DJI's number format: an explicit sign and fixed decimals ("+39.80", "-89.90")."""
    text = f"{value:+.{decimals}f}"
    return "+0." + "0" * decimals if text == "-0." + "0" * decimals else text


def dji_xmp_packet(*, gimbal_deg: tuple[float, float, float],
                   flight_deg: tuple[float, float, float], relative_altitude_m: float,
                   absolute_altitude_m: float, date: dt.date, make: str = DJI_MAKE,
                   model: str = DJI_MODEL) -> bytes:
    """The XMP packet of a DJI photo, laid out as the FC300S writes it: one
    ``rdf:Description rdf:about="DJI Meta Data"`` whose attributes carry the values, the
    ``drone-dji`` namespace ``http://www.dji.com/drone-dji/1.0/``, numbers with an explicit
    sign and two decimals, whitespace padding and a writable packet trailer.  Angles are
    (yaw, pitch, roll) in degrees."""
    gy, gp, gr = gimbal_deg
    fy, fp, fr = flight_deg
    day = date.isoformat()
    lines = [
        '<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>',
        '<x:xmpmeta xmlns:x="adobe:ns:meta/">',
        ' <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">',
        '  <rdf:Description rdf:about="DJI Meta Data"',
        '    xmlns:tiff="http://ns.adobe.com/tiff/1.0/"',
        '    xmlns:exif="http://ns.adobe.com/exif/1.0/"',
        '    xmlns:xmp="http://ns.adobe.com/xap/1.0/"',
        '    xmlns:xmpMM="http://ns.adobe.com/xap/1.0/mm/"',
        '    xmlns:dc="http://purl.org/dc/elements/1.1/"',
        '    xmlns:crs="http://ns.adobe.com/camera-raw-settings/1.0/"',
        f'    xmlns:drone-dji="{DJI_NAMESPACE}"',
        f'   xmp:ModifyDate="{day}"',
        f'   xmp:CreateDate="{day}"',
        f'   tiff:Make="{make}"',
        f'   tiff:Model="{model}"',
        '   dc:format="image/jpeg"',
        f'   drone-dji:AbsoluteAltitude="{_signed(absolute_altitude_m)}"',
        f'   drone-dji:RelativeAltitude="{_signed(relative_altitude_m)}"',
        f'   drone-dji:GimbalRollDegree="{_signed(gr)}"',
        f'   drone-dji:GimbalYawDegree="{_signed(gy)}"',
        f'   drone-dji:GimbalPitchDegree="{_signed(gp)}"',
        f'   drone-dji:FlightRollDegree="{_signed(fr)}"',
        f'   drone-dji:FlightYawDegree="{_signed(fy)}"',
        f'   drone-dji:FlightPitchDegree="{_signed(fp)}"',
        '   crs:Version="7.0"',
        '   crs:HasSettings="False"',
        '   crs:HasCrop="False"',
        '   crs:AlreadyApplied="False">',
        '  </rdf:Description>',
        ' </rdf:RDF>',
        '</x:xmpmeta>',
    ]
    padding = [" " * 99] * 20  # room for an editor to grow the packet in place
    return ("\n".join(lines + padding) + '\n<?xpacket end="w"?>').encode("utf-8")


def insert_xmp(jpeg: bytes, packet: bytes | None) -> bytes:
    """``jpeg`` with an XMP APP1 segment (``http://ns.adobe.com/xap/1.0/\\0`` + packet) put
    after its leading APP segments (after the EXIF APP1, where DJI puts it); an XMP segment
    it already has is replaced.  ``packet=None`` removes the XMP."""
    if not jpeg.startswith(b"\xff\xd8"):
        raise ValueError("not a JPEG (no SOI marker)")
    payload = XMP_APP1_HEADER + (packet or b"")
    if len(payload) + 2 > 0xFFFF:
        raise ValueError(f"XMP packet of {len(payload)} bytes does not fit one APP1 segment")
    pos = 2
    head = [jpeg[:2]]
    while pos + 4 <= len(jpeg) and jpeg[pos] == 0xFF and 0xE0 <= jpeg[pos + 1] <= 0xEF:
        size = int.from_bytes(jpeg[pos + 2:pos + 4], "big")
        seg = jpeg[pos:pos + 2 + size]
        if not (jpeg[pos + 1] == 0xE1 and seg[4:4 + len(XMP_APP1_HEADER)] == XMP_APP1_HEADER):
            head.append(seg)
        pos += 2 + size
    segment = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    if packet is None:
        segment = b""
    return b"".join(head) + segment + jpeg[pos:]
