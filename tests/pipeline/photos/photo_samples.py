"""Photos the photo tests share: small JPEGs, the real Lund iPhone photos, EXIF rewritten in
place, a DJI XMP packet."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import piexif
import pytest

REPO_LUND = Path(__file__).resolve().parents[2] / "data" / "real" / "mapillary_lund"
LUND_PHOTOS = ("01.jpg", "12.jpg", "13.jpg")
time_atol_s = 1e-3  # SubSecTimeOriginal is written in milliseconds


def jpeg_bytes(rng: np.random.Generator, width: int = 64, height: int = 48) -> bytes:
    """A small JPEG of random texture, as OpenCV encodes it (JFIF, no EXIF)."""
    img = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def lund_photo(name: str) -> Path:
    path = REPO_LUND / name
    if not path.exists():
        pytest.skip(f"real sample {path} not available")
    return path


def rewrite_exif(path: Path, edit) -> None:
    """Load the EXIF of ``path`` with piexif, let ``edit`` change the dict, write it back."""
    exif = piexif.load(str(path))
    edit(exif)
    exif["thumbnail"] = None
    exif["1st"] = {}
    piexif.insert(piexif.dump(exif), str(path))


RDF = 'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"'
DJI_NS = 'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"'
#: the values a DJI FC300S writes (explicit signs, two decimals)
DJI_VALUES = {"GimbalPitchDegree": "-89.90", "GimbalYawDegree": "+12.30",
              "GimbalRollDegree": "+0.00", "FlightPitchDegree": "+1.30",
              "FlightYawDegree": "-1.20", "FlightRollDegree": "+1.90",
              "RelativeAltitude": "+39.80", "AbsoluteAltitude": "+364.09"}


def dji_packet_attributes(values: dict[str, str] = DJI_VALUES) -> bytes:
    """DJI's layout: the values as attributes of one rdf:Description, padded, with a trailer."""
    attrs = "\n".join(f'   drone-dji:{k}="{v}"' for k, v in values.items())
    return (f'<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>\n'
            f'<x:xmpmeta xmlns:x="adobe:ns:meta/">\n <rdf:RDF {RDF}>\n'
            f'  <rdf:Description rdf:about="DJI Meta Data" {DJI_NS}\n'
            f'   xmlns:tiff="http://ns.adobe.com/tiff/1.0/" tiff:Make="DJI"\n{attrs}>\n'
            f'  </rdf:Description>\n </rdf:RDF>\n</x:xmpmeta>\n' + " " * 2000
            + '\n<?xpacket end="w"?>').encode("utf-8")

