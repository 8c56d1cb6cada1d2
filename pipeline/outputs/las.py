"""``cloud.las`` / ``cloud.laz`` (DESIGN "Outputs"): the point cloud in WGS84 / UTM.

``cloud.las`` / ``cloud.laz`` (LAZ: the same file compressed by laspy's lazrs backend) is a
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

Written atomically (:func:`pipeline.outputs.atomic.atomic_open`).
"""

from __future__ import annotations

import datetime
import functools
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pyproj
import pyproj.network
from numpy.typing import ArrayLike, NDArray
from pyproj.enums import WktVersion
from pyproj.transformer import TransformerGroup

from pipeline.errors import BadInputError, FusemapError
from pipeline.outputs.atomic import atomic_open
from pipeline.outputs.ply import check_cloud, check_origin

#: LAS coordinate resolution, metres
LAS_SCALE_M = 0.001
#: quantised LAS coordinates are int32: a cloud wider than this (per axis) does not fit at 1 mm
LAS_MAX_EXTENT_M = 2.0e6
#: tolerance on world_from_camera being a rotation (|R'R - I|, max abs element)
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
    lat0, lon0, h0 = check_origin(origin)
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
    import laspy  # heavy (0.3 s): only when a LAS file is written or checked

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
    check_origin(origin)
    xyz, c = check_cloud(xyz_enu_m, rgb)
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

    # heavy (0.3 s): only when a LAS file is written, not whenever pipeline.project is imported
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr  # heavy, as laspy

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

