"""Ground control points: surveyed points marked in the photos.

Two formats, the ones surveyors' photogrammetry tools read:

* OpenDroneMap's ``gcp_list.txt``: the first line is the coordinates' CRS (``EPSG:32633``, a
  PROJ string such as ``+proj=utm +zone=33 +datum=WGS84``, or ODM's ``WGS84 UTM 33N``); then one
  line per mark, ``geo_x geo_y geo_z im_x im_y image_name [gcp_name] [extra ...]``, separated
  by spaces or tabs.  Marks of one point share its name (or, unnamed, its coordinates); a row
  that places a named point elsewhere than its first row is skipped and counted.  The pixel
  coordinates are the photo's as displayed (its EXIF orientation applied, as SfM sees
  it), from the top-left corner of the image.  In a geographic CRS ``geo_x`` is the longitude.
* OpenSfM's ``ground_control_points.json``: ``{"points": [{"id", "position": {"latitude",
  "longitude", "altitude"}, "observations": [{"shot_id", "projection": [x, y]}]}]}`` with
  OpenSfM's normalised image coordinates (origin at the image centre, the larger side 1).

The heights are taken as the photos' own (WGS84 ellipsoidal: fusemap's ENU frame is built on
them), and a 2-D CRS's ``geo_z`` as an ellipsoidal height too.  Points without a position are
listed as skipped; a row that cannot be read is skipped and counted, never the whole file.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pyproj

from pipeline.errors import BadInputError
from pipeline.outputs.atomic import atomic_write

#: rows of one named point further apart than this are a mistake: the later ones are skipped
SAME_POINT_TOLERANCE_M = 0.01
#: the file names looked for in a project folder, in this order
PROJECT_FILE_NAMES = ("gcp_list.txt", "ground_control_points.json")

_FIX_HEADER = ('start the file with the CRS of its coordinates, e.g. "EPSG:32633" or '
               '"WGS84 UTM 33N"')
_ODM_UTM = re.compile(r"^\s*WGS84\s+UTM\s+(\d{1,2})\s*([NS])\s*$", re.IGNORECASE)


@dataclass
class ControlMark:
    """One point's mark in one photo: COLMAP pixel coordinates (x right, y down, the image's
    top-left corner at 0, 0) or, when ``normalized``, OpenSfM's normalised ones."""

    image: str
    x: float
    y: float
    normalized: bool = False

    def pixel(self, width: int, height: int) -> tuple[float, float]:
        """The mark in COLMAP pixels of an image ``width`` x ``height`` (OpenSfM's pixel
        centres are at integers, COLMAP's at half integers)."""
        if not self.normalized:
            return self.x, self.y
        size = max(width, height)
        return self.x * size + width / 2.0, self.y * size + height / 2.0


@dataclass
class ControlPoint:
    id: str
    lat_deg: float | None
    lon_deg: float | None
    h_m: float | None
    marks: list[ControlMark] = field(default_factory=list)

    @property
    def has_position(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None and self.h_m is not None


@dataclass
class ControlPoints:
    path: Path
    crs: str
    points: list[ControlPoint]
    #: rows that could not be read: (row number, why)
    bad_rows: list[tuple[int, str]] = field(default_factory=list)

    def summary(self) -> dict[str, object]:
        return {"file": self.path.name, "crs": self.crs, "points": len(self.points),
                "marks": sum(len(p.marks) for p in self.points), "bad_rows": len(self.bad_rows)}


def find_in(folder: Path) -> Path | None:
    """The project's control point file (:data:`PROJECT_FILE_NAMES`), or None."""
    for name in PROJECT_FILE_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def read(path: Path) -> ControlPoints:
    """Read either format (by the file's suffix: ``.json`` is OpenSfM's, anything else ODM's)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise BadInputError(f"cannot read the control points ({e.__class__.__name__})",
                            path=str(path), fix="give a readable UTF-8 text file") from e
    if path.suffix.lower() == ".json":
        return _read_opensfm(path, text)
    return _read_odm(path, text)


def _read_opensfm(path: Path, text: str) -> ControlPoints:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise BadInputError(f"not JSON ({e.msg}, line {e.lineno})", path=str(path),
                            fix="fix the file or give OpenDroneMap's gcp_list.txt") from e
    raw = doc.get("points") if isinstance(doc, dict) else None
    if not isinstance(raw, list):
        raise BadInputError('no "points" list (OpenSfM\'s ground_control_points.json)',
                            path=str(path), fix="fix the file or give ODM's gcp_list.txt")
    points: list[ControlPoint] = []
    bad: list[tuple[int, str]] = []
    for k, p in enumerate(raw):
        try:
            pos = p.get("position")
            lat = lon = h = None
            if pos is not None:
                lat, lon = float(pos["latitude"]), float(pos["longitude"])
                h = float(pos.get("altitude", math.nan))
                if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not math.isfinite(h):
                    raise ValueError(f"position {lat}, {lon}, {h} out of range")
            marks = [ControlMark(str(o["shot_id"]), float(o["projection"][0]),
                                 float(o["projection"][1]), normalized=True)
                     for o in p.get("observations", [])]
            points.append(ControlPoint(str(p.get("id", k)), lat, lon, h, marks))
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            bad.append((k + 1, f"point {k + 1}: {e}"))
    return ControlPoints(path, "EPSG:4979", points, bad)


def _crs(header: str, path: Path) -> Any:
    m = _ODM_UTM.match(header)
    text = (f"+proj=utm +zone={int(m.group(1))} {'+south ' if m.group(2).upper() == 'S' else ''}"
            "+datum=WGS84 +units=m +no_defs") if m else header.strip()
    try:
        return pyproj.CRS.from_user_input(text)
    except pyproj.exceptions.CRSError as e:
        raise BadInputError(f"first line {header.strip()!r} is not a CRS", path=str(path),
                            row=1, fix=_FIX_HEADER) from e


def _read_odm(path: Path, text: str) -> ControlPoints:
    lines = [(k + 1, ln.strip()) for k, ln in enumerate(text.splitlines())]
    lines = [(k, ln) for k, ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise BadInputError("empty control point file", path=str(path), fix=_FIX_HEADER)
    row0, header = lines[0]
    crs = _crs(header, path)
    to_geo = pyproj.Transformer.from_crs(crs, pyproj.CRS.from_epsg(4979), always_xy=True)
    points: dict[str, ControlPoint] = {}
    first_row: dict[str, int] = {}
    bad: list[tuple[int, str]] = []
    for row, ln in lines[1:]:
        f = ln.split()
        try:
            if len(f) < 6:
                raise ValueError(f"{len(f)} fields, need geo_x geo_y geo_z im_x im_y image")
            x, y, z, u, v = (float(s) for s in f[:5])
            if not all(math.isfinite(a) for a in (x, y, z, u, v)):
                raise ValueError("a coordinate is not a number")
            lon, lat, h = to_geo.transform(x, y, z)
            if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90):
                raise ValueError(f"({x}, {y}) is not a place in {crs.name}")
        except ValueError as e:
            bad.append((row, str(e)))
            continue
        name = f[6] if len(f) > 6 else f"{x:.3f},{y:.3f},{z:.3f}"
        pt = points.setdefault(name, ControlPoint(name, float(lat), float(lon), float(h)))
        if pt.marks:  # a named point met before: the same place, or the row is a mistake
            d = float(np.linalg.norm(pymap3d.geodetic2enu(lat, lon, h, pt.lat_deg, pt.lon_deg,
                                                          pt.h_m)))
            if d > SAME_POINT_TOLERANCE_M:
                bad.append((row, f"point {name} placed {d:.2f} m from its row "
                                 f"{first_row[name]}"))
                continue
        first_row.setdefault(name, row)
        pt.marks.append(ControlMark(f[5], u, v))
    return ControlPoints(path, crs.to_string(), list(points.values()), bad)


def write_odm(path: Path, points: list[ControlPoint], crs: str = "EPSG:4326") -> None:
    """Write ``points`` (with positions, COLMAP-pixel marks) as an OpenDroneMap
    ``gcp_list.txt`` in ``crs`` (``geo_x`` east / longitude first)."""
    target = pyproj.CRS.from_user_input(crs)
    to_crs = pyproj.Transformer.from_crs(pyproj.CRS.from_epsg(4979), target, always_xy=True)
    xy = 10 if target.is_geographic else 4  # decimals: 1e-10 deg or 0.1 mm
    rows = [crs]
    for p in points:
        if not p.has_position:
            raise ValueError(f"control point {p.id} has no position")
        x, y, z = to_crs.transform(p.lon_deg, p.lat_deg, p.h_m)
        rows += [f"{x:.{xy}f} {y:.{xy}f} {z:.4f} {m.x:.3f} {m.y:.3f} {m.image} {p.id}"
                 for m in p.marks]
    atomic_write(path, ("\n".join(rows) + "\n").encode())
