"""Point-cloud and camera outputs (DESIGN "Outputs"): ``cloud.ply``, ``cloud.las`` (or
``cloud.laz``), ``cameras.geojson``.

Frames and units:

* ``xyz_enu_m``: east, north, up metres about ``origin`` (``{"lat_deg", "lon_deg", "h_m"}``,
  WGS84, ellipsoidal height), the same local frame as ``trajectory.csv``.
* ``cloud.ply`` keeps that frame in float64 and records the origin in a header comment
  ``comment enu_origin lat=<deg> lon=<deg> h=<m>``; open3d reads float64 PLY as is.
* ``cloud.las`` / ``cloud.laz`` (LAZ: the same file compressed by laspy's lazrs backend) is a
  LAS 1.4 point-format-7 file in WGS84 / UTM (EPSG 326xx north, 327xx south).  As LAS 1.4 R15
  requires of formats 6-10, the CRS is an OGC WKT1 VLR (PROJ's WKT1_GDAL, as PDAL writes it)
  with the header's global-encoding WKT bit set, and no GeoTIFF keys.  The CRS states the
  heights itself (`las_crs_wkt`):

  - ``heights="ellipsoidal"`` (default): Z = WGS84 ellipsoidal height.  The CRS is the UTM
    zone made 3-D (easting, northing, ellipsoidal height).  WKT1 has no 3-D projected CRS, so
    it is written as GDAL and PDAL write one: ``COMPD_CS["WGS 84 / UTM zone 33N + Ellipsoid
    (metre)", PROJCS[...], VERT_CS["Ellipsoid (metre)", VERT_DATUM["Ellipsoid",2002], ...]]``
    (2002 is WKT1's ellipsoidal datum type); PROJ, and so GDAL, PDAL and QGIS, read that back
    as the 3-D projected CRS.
  - ``heights="egm2008"``: Z = EGM2008 orthometric height, h - N with the geoid undulation N
    from PROJ's grid ``us_nga_egm08_25.tif``, used only when it is on this machine (never
    downloaded; see `egm2008_transformer`).  The CRS is the compound EPSG:326xx+3855.

  QGIS needs the WKT bit (QGIS#51862) and reads compound WKT1 reliably from 3.36 on
  (QGIS#55173).  The header's system identifier and a ``fusemap`` VLR repeat what Z is.
* ``cameras.geojson`` holds one Point ``[lon, lat, h]`` per photo (RFC 7946: heights above the
  WGS84 ellipsoid) with the ``world_from_camera`` quaternion (ENU world, COLMAP camera axes:
  x right, y down, z forward) and the 1-sigma position uncertainty.

Every writer goes through a temporary file beside the target and renames it into place, so a
failure leaves the previous file (or none), never half of one.
"""

from __future__ import annotations

import datetime
import functools
import json
import logging
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import laspy
import numpy as np
import pymap3d
import pyproj
import pyproj.network
from laspy.vlrs.known import WktCoordinateSystemVlr
from numpy.typing import ArrayLike, NDArray
from pyproj.enums import WktVersion
from pyproj.transformer import TransformerGroup

from fusion_core.rotation import quat_from_matrix
from pipeline.errors import BadInputError, FusemapError
from pipeline.project import atomic_open

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: LAS coordinate resolution, metres
LAS_SCALE_M = 0.001
#: quantised LAS coordinates are int32: a cloud wider than this (per axis) does not fit at 1 mm
LAS_MAX_EXTENT_M = 2.0e6
#: tolerance on world_from_camera being a rotation (|R'R - I|, max abs element)
ROTATION_TOL = 1e-6
#: what Z is (``[run] las_heights``): WGS84 ellipsoidal h, or EGM2008 orthometric H = h - N
LAS_HEIGHTS = ("ellipsoidal", "egm2008")
#: ``[run] las_format``: the file is ``cloud.las``, or ``cloud.laz`` (LAZ through lazrs)
LAS_FORMATS = ("las", "laz")
#: the LAS header's 32-character system identifier, by heights: what Z is
LAS_SYSTEM_IDENTIFIERS = {"ellipsoidal": "fusemap: Z = WGS84 ellipsoidal h",
                          "egm2008": "fusemap: Z = EGM2008 height H"}
LAS_SYSTEM_IDENTIFIER = LAS_SYSTEM_IDENTIFIERS["ellipsoidal"]
LAS_GENERATING_SOFTWARE = "fusemap"
#: also a VLR of its own (user "fusemap", record 1), for readers that skip the identifier
LAS_HEIGHT_NOTES = {"ellipsoidal": "Z: WGS84 ellipsoidal height, m",
                    "egm2008": "Z: EGM2008 height (EPSG:3855), m"}
LAS_HEIGHT_NOTE = LAS_HEIGHT_NOTES["ellipsoidal"]
#: EPSG code of the EGM2008 height (vertical CRS)
EGM2008_HEIGHT_EPSG = 3855
#: PROJ's EGM2008 geoid grid (PROJ-data; PROJ also finds it under its old name egm08_25.gtx)
EGM2008_GRID = "us_nga_egm08_25.tif"
#: the WKT1 vertical part GDAL and PDAL write for an ellipsoidal height (PROJ's export option
#: ALLOW_ELLIPSOIDAL_HEIGHT_AS_VERTICAL_CRS, which pyproj does not expose); 2002 = ellipsoidal
_WKT1_ELLIPSOIDAL_VERT_CS = ('VERT_CS["Ellipsoid (metre)",VERT_DATUM["Ellipsoid",2002],'
                             'UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
                             'AXIS["ellipsoidal height",UP]]')

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_ORIGIN_TAG = "enu_origin"


# --- atomic output -------------------------------------------------------------------------------

# --- argument checks -----------------------------------------------------------------------------

def _check_origin(origin: dict[str, float]) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, h_m) of an ENU origin dict, range-checked."""
    try:
        lat, lon, h = (float(origin[k]) for k in ("lat_deg", "lon_deg", "h_m"))
    except (KeyError, TypeError) as e:
        raise ValueError(f"origin must be a dict with lat_deg, lon_deg, h_m; got {origin!r}") from e
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"origin latitude {lat} out of range: -90 <= lat_deg <= 90")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"origin longitude {lon} out of range: -180 <= lon_deg <= 180")
    if not math.isfinite(h):
        raise ValueError(f"origin height {h} must be finite")
    return lat, lon, h


def _check_cloud(xyz_enu_m: ArrayLike, rgb: ArrayLike | None
                 ) -> tuple[NDArray[np.float64], NDArray[np.uint8] | None]:
    xyz = np.asarray(xyz_enu_m, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz_enu_m must have shape (n, 3); got {xyz.shape}")
    if not np.all(np.isfinite(xyz)):
        raise ValueError("xyz_enu_m contains NaN or inf; drop those points first")
    if rgb is None:
        return xyz, None
    c = np.asarray(rgb)
    if c.shape != xyz.shape:
        raise ValueError(f"rgb must have shape {xyz.shape} like xyz_enu_m; got {c.shape}")
    if c.dtype != np.uint8:
        if np.any(c < 0) or np.any(c > 255) or np.any(c != np.round(c)):
            raise ValueError("rgb must be integers 0..255 (uint8)")
        c = c.astype(np.uint8)
    return xyz, c


# --- PLY -----------------------------------------------------------------------------------------

def _ply_dtype(with_rgb: bool) -> np.dtype:
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if with_rgb:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


def _ply_header(n: int, with_rgb: bool, origin: tuple[float, float, float]) -> bytes:
    lat, lon, h = origin
    lines = ["ply", "format binary_little_endian 1.0",
             "comment fusemap cloud: x, y, z = east, north, up metres about enu_origin",
             "comment origin line below: WGS84 lat, lon in degrees, ellipsoidal height h in m",
             f"comment {_PLY_ORIGIN_TAG} lat={lat!r} lon={lon!r} h={h!r}",
             f"element vertex {n}",
             "property double x", "property double y", "property double z"]
    if with_rgb:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _vertex_records(xyz: NDArray[np.float64], rgb: NDArray[np.uint8] | None) -> np.ndarray:
    """The PLY body as one structured array (written through its buffer, without a copy)."""
    v = np.empty(xyz.shape[0], dtype=_ply_dtype(rgb is not None))
    v["x"], v["y"], v["z"] = xyz.T
    if rgb is not None:
        v["red"], v["green"], v["blue"] = rgb.T
    return v


def write_ply(path: Path | str, xyz_enu_m: ArrayLike, rgb: ArrayLike | None,
              origin: dict[str, float]) -> None:
    """Write a binary little-endian PLY: float64 ``x, y, z`` and, if given, uchar
    ``red, green, blue``; the origin goes in a ``comment enu_origin lat=.. lon=.. h=..`` line.

    Args:
        path: output file (written atomically).
        xyz_enu_m: (n, 3) east, north, up in metres about ``origin``.
        rgb: (n, 3) colours 0..255, or None for an uncoloured cloud.
        origin: ``{"lat_deg": -90..90, "lon_deg": -180..180, "h_m": ellipsoidal height m}``.
    """
    o = _check_origin(origin)
    xyz, c = _check_cloud(xyz_enu_m, rgb)
    with atomic_open(Path(path)) as f:
        f.write(_ply_header(xyz.shape[0], c is not None, o))
        f.write(_vertex_records(xyz, c).data)


def _parse_origin_comment(text: str, path: Path) -> dict[str, float]:
    fields = dict(kv.split("=", 1) for kv in text.split() if "=" in kv)
    try:
        return {"lat_deg": float(fields["lat"]), "lon_deg": float(fields["lon"]),
                "h_m": float(fields["h"])}
    except (KeyError, ValueError) as e:
        raise BadInputError(f"unreadable '{_PLY_ORIGIN_TAG}' comment {text!r}", path=str(path),
                            fix="write it as 'comment enu_origin lat=<deg> lon=<deg> h=<m>'"
                            ) from e


def read_ply(path: Path | str) -> tuple[NDArray[np.float64], NDArray[np.uint8] | None,
                                        dict[str, float] | None]:
    """Read a binary PLY's vertices: ``(xyz (n, 3) float64, rgb (n, 3) uint8 or None,
    origin dict or None)``; ``origin`` comes from the ``enu_origin`` comment ``write_ply``
    writes. The vertex element must come first and hold no list properties (true of point
    clouds from fusemap, open3d, COLMAP and CloudCompare); other elements are ignored."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise BadInputError("not a PLY file (first line is not 'ply')", path=str(path),
                                fix="pass a .ply point cloud")
        fmt: str | None = None
        origin: dict[str, float] | None = None
        elements: list[tuple[str, int, list[tuple[str, str]]]] = []  # name, count, properties
        while True:
            raw = f.readline()
            if not raw:
                raise BadInputError("PLY header has no end_header line", path=str(path),
                                    fix="the file is truncated; write it again")
            words = raw.decode("ascii", errors="replace").split()
            if not words:
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1] if len(words) > 1 else None
            elif words[0] == "comment" and len(words) > 1 and words[1] == _PLY_ORIGIN_TAG:
                origin = _parse_origin_comment(" ".join(words[2:]), path)
            elif words[0] == "element" and len(words) == 3:
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and elements:
                if words[1] == "list":
                    elements[-1][2].append((words[-1], "list"))
                else:
                    elements[-1][2].append((words[2], words[1]))
        order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt or "")
        if order is None:
            raise BadInputError(f"PLY format {fmt!r} is not supported", path=str(path),
                                fix="convert it to binary PLY (e.g. open3d write_point_cloud)")
        if not elements or elements[0][0] != "vertex":
            raise BadInputError("PLY has no leading 'vertex' element", path=str(path),
                                fix="write the vertices as the first element")
        _, n, props = elements[0]
        try:
            dtype = np.dtype([(name, order + _PLY_TYPES[t]) for name, t in props])
        except KeyError as e:
            raise BadInputError(f"PLY vertex property type {e.args[0]!r} is not supported",
                                path=str(path), fix="use scalar vertex properties") from e
        data = np.fromfile(f, dtype=dtype, count=n)
    if data.shape[0] != n:
        raise BadInputError(f"PLY declares {n} vertices but holds {data.shape[0]}",
                            path=str(path), fix="the file is truncated; write it again")
    names = set(dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise BadInputError("PLY vertices lack x, y, z", path=str(path),
                            fix="write x, y, z vertex properties")
    xyz = np.column_stack([data["x"], data["y"], data["z"]]).astype(np.float64)
    rgb = None
    if {"red", "green", "blue"} <= names:
        rgb = np.column_stack([data["red"], data["green"], data["blue"]]).astype(np.uint8)
    return xyz, rgb, origin


# --- LAS -----------------------------------------------------------------------------------------

def utm_epsg(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS84 UTM zone holding a point: 326zz north of the equator (lat >= 0),
    327zz south of it, zz = floor((lon + 180) / 6) + 1 (lon = 180 is zone 60).

    Plain 6-degree zones, as the EPSG areas of use (and pyproj's ``query_utm_crs_info``) define
    them: the Norway / Svalbard exceptions of the military grid are not applied.

    Args:
        lat_deg: latitude in degrees, -80 <= lat_deg <= 84 (UTM's range; the poles need UPS).
        lon_deg: longitude in degrees, -180 <= lon_deg <= 180.
    """
    lat, lon = float(lat_deg), float(lon_deg)
    if not -80.0 <= lat <= 84.0:
        raise ValueError(f"latitude {lat} outside UTM: -80 <= lat_deg <= 84")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"longitude {lon} out of range: -180 <= lon_deg <= 180")
    zone = min(int(math.floor((lon + 180.0) / 6.0)) + 1, 60)
    return (32600 if lat >= 0.0 else 32700) + zone


def enu_to_utm(xyz_enu_m: ArrayLike, origin: dict[str, float], epsg: int | None = None, *,
               heights: str = "ellipsoidal") -> tuple[NDArray[np.float64], int]:
    """ENU metres about ``origin`` -> (n, 3) UTM easting, northing (m) and height (m): WGS84
    ellipsoidal, or with ``heights="egm2008"`` EGM2008 (`egm2008_transformer`); and the EPSG code
    used (the origin's zone unless ``epsg`` is given)."""
    _check_heights(heights)
    lat0, lon0, h0 = _check_origin(origin)
    xyz = np.asarray(xyz_enu_m, dtype=np.float64).reshape(-1, 3)
    if epsg is None:
        epsg = utm_epsg(lat0, lon0)
    lat, lon, h = pymap3d.enu2geodetic(xyz[:, 0], xyz[:, 1], xyz[:, 2], lat0, lon0, h0)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    east, north = to_utm.transform(np.asarray(lon), np.asarray(lat))
    z = np.asarray(h, dtype=np.float64)
    if heights == "egm2008" and z.size:
        _, _, z = egm2008_transformer().transform(np.asarray(lon), np.asarray(lat), z)
        z = np.asarray(z, dtype=np.float64)
        if not np.all(np.isfinite(z)):
            raise FusemapError(f"the EGM2008 grid {EGM2008_GRID} gave no height for "
                               f"{int(np.sum(~np.isfinite(z)))} points (outside the grid?)")
    return np.column_stack([east, north, z]), epsg


def _check_heights(heights: str) -> None:
    if heights not in LAS_HEIGHTS:
        raise ValueError(f"heights {heights!r} is not one of {', '.join(LAS_HEIGHTS)}")


def las_file_name(las_format: str = "las") -> str:
    """The point cloud's file name for ``[run] las_format``: ``cloud.las`` or ``cloud.laz``."""
    if las_format not in LAS_FORMATS:
        raise ValueError(f"las_format {las_format!r} is not one of {', '.join(LAS_FORMATS)}")
    return f"cloud.{las_format}"


def egm2008_transformer() -> pyproj.Transformer:
    """(lon deg, lat deg, WGS84 ellipsoidal h m) -> (lon, lat, EGM2008 height H = h - N), by
    EPSG's "WGS 84 to EGM2008 height (1)" through PROJ's geoid grid ``us_nga_egm08_25.tif``.

    The grid is used only when it is on this machine (PROJ's data folders, ``PROJ_DATA``, the
    folder ``pyproj sync`` / ``projsync`` install into): PROJ's network access is off while the
    operation is chosen, and no ballpark operation (which would leave h unchanged) is accepted.
    Raises BadInputError naming the fix when the grid is missing."""
    was_on = pyproj.network.is_network_enabled()
    try:
        if was_on:
            pyproj.network.set_network_enabled(False)
        with warnings.catch_warnings():  # "Best transformation is not available ..."
            warnings.simplefilter("ignore", UserWarning)
            group = TransformerGroup("EPSG:4979", f"EPSG:4326+{EGM2008_HEIGHT_EPSG}",
                                     always_xy=True, allow_ballpark=False)
    finally:
        if was_on:
            pyproj.network.set_network_enabled(True)
    if not group.transformers:
        where = os.pathsep.join(dict.fromkeys(
            [*str(pyproj.datadir.get_data_dir()).split(os.pathsep),
             str(pyproj.datadir.get_user_data_dir())]))
        raise BadInputError(
            f'[run] las_heights = "egm2008" needs PROJ\'s EGM2008 geoid grid {EGM2008_GRID}, '
            f"which is not on this machine (PROJ looked in {where}; downloads are off)",
            fix=f"install it with `pyproj sync --file {EGM2008_GRID}` (or PROJ's `projsync "
                f"--file {EGM2008_GRID}`), or put it in a folder named by PROJ_DATA; or set "
                'las_heights = "ellipsoidal"')
    return group.transformers[0]


@functools.lru_cache(maxsize=64)
def las_crs_wkt(epsg: int, heights: str = "ellipsoidal") -> str:
    """The LAS file's CRS as OGC WKT1 (PROJ's WKT1_GDAL, what PDAL writes): the WGS84 UTM zone
    ``epsg`` with its heights stated.

    ``heights="ellipsoidal"``: the zone made 3-D (easting, northing, WGS84 ellipsoidal height),
    written as GDAL/PDAL write a 3-D projected CRS in WKT1 (a COMPD_CS whose VERT_CS is
    "Ellipsoid (metre)", datum type 2002) and read back by PROJ as the 3-D projected CRS; the text
    is PROJ's own export of what it read.  ``heights="egm2008"``: the compound EPSG:epsg+3855
    (EGM2008 height)."""
    _check_heights(heights)
    horizontal = pyproj.CRS.from_epsg(int(epsg))
    if heights == "egm2008":
        return pyproj.CRS.from_user_input(f"EPSG:{int(epsg)}+{EGM2008_HEIGHT_EPSG}").to_wkt(
            WktVersion.WKT1_GDAL)
    composed = (f'COMPD_CS["{horizontal.name} + Ellipsoid (metre)",'
                f"{horizontal.to_wkt(WktVersion.WKT1_GDAL)},{_WKT1_ELLIPSOIDAL_VERT_CS}]")
    crs = pyproj.CRS.from_wkt(composed)
    if not (crs.is_projected and len(crs.axis_info) == 3
            and crs.axis_info[2].direction.lower() == "up"):
        raise FusemapError(f"PROJ {pyproj.proj_version_str} does not read the WKT1 of EPSG:{epsg} "
                           f"with an ellipsoidal height as a 3-D projected CRS ({crs.type_name})")
    return crs.to_wkt(WktVersion.WKT1_GDAL)


def las_crs(epsg: int, heights: str = "ellipsoidal") -> pyproj.CRS:
    """`las_crs_wkt` as a pyproj CRS (a 3-D projected CRS, or the compound one for EGM2008)."""
    return pyproj.CRS.from_wkt(las_crs_wkt(epsg, heights))


def check_las_options(heights: str = "ellipsoidal", las_format: str = "las") -> None:
    """Refuse unusable LAS options before any work is done: ValueError for an unknown value,
    BadInputError when ``heights="egm2008"`` and the geoid grid is missing (`egm2008_transformer`),
    FusemapError when LAZ is asked for and laspy has no lazrs backend."""
    _check_heights(heights)
    las_file_name(las_format)
    if heights == "egm2008":
        egm2008_transformer()
    if las_format == "laz":
        _check_lazrs()


def _check_lazrs() -> None:
    if not laspy.LazBackend.Lazrs.is_available():
        raise FusemapError("LAZ output needs laspy's lazrs backend, which is not installed; "
                           "pip install 'laspy[lazrs]' (a fusemap dependency)")


def write_las(path: Path | str, xyz_enu_m: ArrayLike, rgb: ArrayLike | None,
              origin: dict[str, float], creation_date: datetime.date | None = None, *,
              heights: str = "ellipsoidal") -> dict[str, Any]:
    """Write a LAS 1.4 point-format-7 file (RGB, 16 bits a channel = 257 x the 8-bit value) in
    the origin's WGS84 UTM zone, LAZ-compressed (laspy's lazrs backend) if ``path`` ends in
    ``.laz``.  The CRS is a WKT1 VLR (`las_crs_wkt`) with the global-encoding WKT bit set.

    X, Y = UTM easting, northing; Z = WGS84 ellipsoidal height, or EGM2008 height with
    ``heights="egm2008"`` (stated in the CRS, and again in the header's system identifier and a
    ``fusemap`` VLR); scale ``LAS_SCALE_M`` = 1 mm on each axis, offsets = floor of each axis'
    minimum.

    Args:
        path: output file, ``.las`` or ``.laz`` (written atomically).
        xyz_enu_m: (n, 3) east, north, up metres about ``origin``.
        rgb: (n, 3) colours 0..255, or None (written as black).
        origin: ``{"lat_deg", "lon_deg", "h_m"}`` of the ENU frame (WGS84, ellipsoidal height).
        creation_date: the header's creation day; ``fusemap run`` passes the day the photos
            were taken, so that the same photos give the same bytes (default: today).
        heights: ``"ellipsoidal"`` or ``"egm2008"`` (needs PROJ's geoid grid on this machine:
            BadInputError naming the fix otherwise).

    Returns:
        ``{"file": name, "format": "las" | "laz", "epsg": int (the UTM zone), "crs": what the CRS
        is, "heights": heights, "offsets": [x, y, z], "scale": [sx, sy, sz], "count": n}``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".las", ".laz"):
        raise ValueError(f"the LAS file must end in .las or .laz, not {path.name!r}")
    compress = suffix == ".laz"
    if compress:
        _check_lazrs()
    _check_heights(heights)
    _check_origin(origin)
    xyz, c = _check_cloud(xyz_enu_m, rgb)
    utm, epsg = enu_to_utm(xyz, origin, heights=heights)
    if xyz.shape[0]:
        offsets = np.floor(utm.min(axis=0))
        extent = utm.max(axis=0) - offsets
        if np.any(extent > LAS_MAX_EXTENT_M):
            raise ValueError(f"cloud spans {extent.max():.0f} m on an axis; at {LAS_SCALE_M} m "
                             f"LAS holds at most {LAS_MAX_EXTENT_M:.0f} m")
    else:
        offsets = np.zeros(3)
    scales = np.full(3, LAS_SCALE_M)
    wkt = las_crs_wkt(epsg, heights)

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = offsets
    header.scales = scales
    header.system_identifier = LAS_SYSTEM_IDENTIFIERS[heights]
    header.generating_software = LAS_GENERATING_SOFTWARE
    if creation_date is not None:
        header.creation_date = creation_date
    # not header.add_crs: laspy writes pyproj's default WKT2 there, and LAS 1.4 wants WKT1
    header.vlrs.append(WktCoordinateSystemVlr(wkt))
    header.global_encoding.wkt = True
    note = LAS_HEIGHT_NOTES[heights]
    header.vlrs.append(laspy.VLR(user_id=LAS_GENERATING_SOFTWARE, record_id=1,
                                 description=note[:32], record_data=note.encode("ascii")))
    las = laspy.LasData(header)
    las.x, las.y, las.z = utm[:, 0], utm[:, 1], utm[:, 2]
    if c is not None:
        c16 = c.astype(np.uint16) * 257  # 0..255 -> 0..65535
        las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
    with atomic_open(path) as f:
        if compress:
            las.write(f, do_compress=True, laz_backend=laspy.LazBackend.Lazrs)
        else:
            las.write(f)
    return {"file": path.name, "format": suffix[1:], "epsg": epsg,
            "crs": (f"EPSG:{epsg}+{EGM2008_HEIGHT_EPSG} (EGM2008 height)" if heights == "egm2008"
                    else f"EPSG:{epsg} made 3-D (WGS84 ellipsoidal height)"), "heights": heights,
            "offsets": [float(v) for v in offsets], "scale": [float(v) for v in scales],
            "count": int(xyz.shape[0])}


# --- cameras.geojson -----------------------------------------------------------------------------

def cameras_geojson(names: Sequence[str], t_unix_s: ArrayLike, enu_m: ArrayLike,
                    world_from_camera: ArrayLike, sigma_enu_m: ArrayLike,
                    origin: dict[str, float]) -> bytes:
    """``cameras.geojson``: a FeatureCollection with one Point ``[lon, lat, h]`` per photo.

    Args:
        names: n image file names.
        t_unix_s: (n,) capture times, seconds since 1970 (UTC).
        enu_m: (n, 3) camera centres, east, north, up metres about ``origin``.
        world_from_camera: (n, 3, 3) rotations taking COLMAP camera axes (x right, y down,
            z forward) to ENU.
        sigma_enu_m: (n, 3) 1-sigma position uncertainty along east, north, up, metres.
        origin: ``{"lat_deg", "lon_deg", "h_m"}`` of the ENU frame.

    Each Feature's properties: ``image``, ``time_unix_s``, ``qw, qx, qy, qz`` (unit
    world_from_camera quaternion, Hamilton convention, qw >= 0), ``sigma_e_m, sigma_n_m,
    sigma_u_m``. The collection carries ``enu_origin`` and a ``frames`` note as foreign members.
    """
    lat0, lon0, h0 = _check_origin(origin)
    n = len(names)
    t = np.asarray(t_unix_s, dtype=np.float64).reshape(-1)
    enu = np.asarray(enu_m, dtype=np.float64)
    R = np.asarray(world_from_camera, dtype=np.float64)
    sig = np.asarray(sigma_enu_m, dtype=np.float64)
    for what, arr, shape in (("t_unix_s", t, (n,)), ("enu_m", enu, (n, 3)),
                             ("world_from_camera", R, (n, 3, 3)), ("sigma_enu_m", sig, (n, 3))):
        if arr.shape != shape:
            raise ValueError(f"{what} must have shape {shape} for {n} names; got {arr.shape}")
    if n:
        ortho_err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
        if ortho_err > ROTATION_TOL or np.any(np.linalg.det(R) < 0):
            raise ValueError(f"world_from_camera must be rotations (|R'R - I| = {ortho_err:.2g},"
                             f" det > 0)")
    lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], lat0, lon0, h0)
    lat, lon, h = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (lat, lon, h))
    q = quat_from_matrix(R)
    features = []
    for i in range(n):
        features.append({
            "type": "Feature",
            "geometry": {"type": "Point",
                         "coordinates": [round(float(lon[i]), 10), round(float(lat[i]), 10),
                                         round(float(h[i]), 4)]},
            "properties": {
                "image": str(names[i]), "time_unix_s": float(t[i]),
                "qw": float(q[i, 0]), "qx": float(q[i, 1]), "qy": float(q[i, 2]),
                "qz": float(q[i, 3]),
                "sigma_e_m": float(sig[i, 0]), "sigma_n_m": float(sig[i, 1]),
                "sigma_u_m": float(sig[i, 2]),
            }})
    fc = {"type": "FeatureCollection",
          "enu_origin": {"lat_deg": lat0, "lon_deg": lon0, "h_m": h0},
          "frames": "coordinates [lon, lat, h] WGS84, h ellipsoidal; q = world_from_camera, "
                    "world ENU, camera x right, y down, z forward (COLMAP)",
          "features": features}
    return (json.dumps(fc, indent=1, allow_nan=False) + "\n").encode()


def matrix_from_quat(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) from (..., 4) quaternions (w, x, y, z), normalised first."""
    qa = np.asarray(q, dtype=float)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(qa, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def read_cameras_geojson(path: Path | str) -> dict[str, Any]:
    """Read ``cameras.geojson`` back: ``{"names": [...], "t_unix_s": (n,), "lat_deg": (n,),
    "lon_deg": (n,), "h_m": (n,), "world_from_camera": (n, 3, 3), "sigma_enu_m": (n, 3),
    "enu_origin": dict or None}``."""
    path = Path(path)
    try:
        fc = json.loads(path.read_text(encoding="utf-8"))
        feats = fc["features"]
        names = [f["properties"]["image"] for f in feats]
        t = np.array([f["properties"]["time_unix_s"] for f in feats], dtype=float)
        llh = np.array([f["geometry"]["coordinates"][:3] for f in feats], dtype=float)
        q = np.array([[f["properties"][k] for k in ("qw", "qx", "qy", "qz")] for f in feats],
                     dtype=float)
        sig = np.array([[f["properties"][k] for k in ("sigma_e_m", "sigma_n_m", "sigma_u_m")]
                        for f in feats], dtype=float)
    except (ValueError, KeyError, TypeError, IndexError) as e:
        raise BadInputError(f"not a fusemap cameras.geojson ({type(e).__name__}: {e})",
                            path=str(path), fix="write it again with fusemap") from e
    llh = llh.reshape(-1, 3)
    return {"names": names, "t_unix_s": t, "lon_deg": llh[:, 0], "lat_deg": llh[:, 1],
            "h_m": llh[:, 2],
            "world_from_camera": matrix_from_quat(q.reshape(-1, 4)) if len(feats)
            else np.zeros((0, 3, 3)),
            "sigma_enu_m": sig.reshape(-1, 3), "enu_origin": fc.get("enu_origin")}
