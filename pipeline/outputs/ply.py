"""``cloud.ply`` and ``sparse.ply`` (DESIGN "Outputs"): binary little-endian PLY in the local
ENU frame, and the argument checks every cloud writer shares.

Frames and units:

* ``xyz_enu_m``: east, north, up metres about ``origin`` (``{"lat_deg", "lon_deg", "h_m"}``,
  WGS84, ellipsoidal height), the same local frame as ``trajectory.csv``.
* ``cloud.ply`` keeps that frame in float64 and records the origin in a header comment
  ``comment enu_origin lat=<deg> lon=<deg> h=<m>``; open3d reads float64 PLY as is.

Every writer goes through :func:`pipeline.outputs.atomic.atomic_open`, so a failure leaves the
previous file (or none), never half of one.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.errors import BadInputError
from pipeline.outputs.atomic import atomic_open

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_ORIGIN_TAG = "enu_origin"


# --- argument checks (shared by the PLY, LAS and GeoJSON writers) -----------------------------

def check_origin(origin: dict[str, float]) -> tuple[float, float, float]:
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


def check_cloud(xyz_enu_m: ArrayLike, rgb: ArrayLike | None
                 ) -> tuple[NDArray[np.float64], NDArray[np.uint8] | None]:
    """``xyz_enu_m`` as (n, 3) finite float64 and ``rgb`` as (n, 3) uint8 (or None), checked."""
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


def _ply_header(n: int, with_rgb: bool, origin: tuple[float, float, float],
                faces: int | None = None) -> bytes:
    lat, lon, h = origin
    what = "cloud" if faces is None else "mesh"
    lines = ["ply", "format binary_little_endian 1.0",
             f"comment fusemap {what}: x, y, z = east, north, up metres about enu_origin",
             "comment origin line below: WGS84 lat, lon in degrees, ellipsoidal height h in m",
             f"comment {_PLY_ORIGIN_TAG} lat={lat!r} lon={lon!r} h={h!r}",
             f"element vertex {n}",
             "property double x", "property double y", "property double z"]
    if with_rgb:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    if faces is not None:
        lines += [f"element face {faces}", "property list uchar int vertex_indices"]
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
    o = check_origin(origin)
    xyz, c = check_cloud(xyz_enu_m, rgb)
    with atomic_open(Path(path)) as f:
        f.write(_ply_header(xyz.shape[0], c is not None, o))
        f.write(_vertex_records(xyz, c).data)


def write_mesh_ply(path: Path | str, xyz_enu_m: ArrayLike, rgb: ArrayLike | None,
                   triangles: ArrayLike, origin: dict[str, float]) -> None:
    """Write a triangle mesh as binary little-endian PLY: the vertices as :func:`write_ply`
    writes a cloud's (float64, optional uchar colours, the ``enu_origin`` comment), then a
    ``face`` element of ``vertex_indices`` lists, three each.  ``triangles``: (m, 3) indices
    into the vertices."""
    o = check_origin(origin)
    xyz, c = check_cloud(xyz_enu_m, rgb)
    tri = np.asarray(triangles)
    if tri.size == 0:
        tri = tri.reshape(0, 3)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"triangles must have shape (m, 3); got {tri.shape}")
    if len(tri) and (tri.min() < 0 or tri.max() >= len(xyz)):
        raise ValueError("triangles index vertices that do not exist")
    face = np.empty(len(tri), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    face["n"], face["v"] = 3, tri
    with atomic_open(Path(path)) as f:
        f.write(_ply_header(xyz.shape[0], c is not None, o, faces=len(tri)))
        f.write(_vertex_records(xyz, c).data)
        f.write(face.data)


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
    xyz, rgb, origin, _ = _read_ply(Path(path), faces=False)
    return xyz, rgb, origin


def read_mesh_ply(path: Path | str) -> tuple[NDArray[np.float64], NDArray[np.uint8] | None,
                                             NDArray[np.int32], dict[str, float] | None]:
    """Read a binary PLY triangle mesh (as :func:`write_mesh_ply` writes it, or open3d):
    ``(xyz, rgb or None, triangles (m, 3) int32, origin or None)``.  The ``face`` element must
    follow the vertices and hold only its ``vertex_indices`` list, three a face."""
    xyz, rgb, origin, tri = _read_ply(Path(path), faces=True)
    assert tri is not None
    if len(tri) and (tri.min() < 0 or tri.max() >= len(xyz)):
        raise BadInputError("PLY faces index vertices that do not exist", path=str(path),
                            fix="the file is damaged; write it again")
    return xyz, rgb, tri, origin


def _read_ply(path: Path, faces: bool) -> tuple[NDArray[np.float64], NDArray[np.uint8] | None,
                                                dict[str, float] | None, NDArray[np.int32] | None]:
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
                    elements[-1][2].append((words[-1], ":".join(["list", *words[2:4]])))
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
        tri = _read_faces(f, path, elements, order) if faces else None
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
    return xyz, rgb, origin, tri


def _read_faces(f: Any, path: Path, elements: list[tuple[str, int, list[tuple[str, str]]]],
                order: str) -> NDArray[np.int32]:
    """The triangles of the ``face`` element that follows the vertices (``f`` just past them)."""
    if len(elements) < 2 or elements[1][0] != "face" or len(elements[1][2]) != 1 \
            or not elements[1][2][0][1].startswith("list:"):
        raise BadInputError("PLY has no 'face' element of vertex_indices after its vertices",
                            path=str(path), fix="pass a triangle mesh (mesh.ply)")
    _, m, ((_, kind),) = elements[1]
    try:
        count_t, index_t = (_PLY_TYPES[t] for t in kind.split(":")[1:])
    except (KeyError, ValueError) as e:
        raise BadInputError(f"PLY face list type {kind!r} is not supported", path=str(path),
                            fix="write vertex_indices as 'list uchar int'") from e
    rec = np.fromfile(f, dtype=np.dtype([("n", order + count_t), ("v", order + index_t, (3,))]),
                      count=m)
    if rec.shape[0] != m:
        raise BadInputError(f"PLY declares {m} faces but holds {rec.shape[0]}", path=str(path),
                            fix="the file is truncated; write it again")
    if m and np.any(rec["n"] != 3):
        raise BadInputError("PLY faces are not all triangles", path=str(path),
                            fix="triangulate the mesh first")
    return np.asarray(rec["v"], dtype=np.int32).reshape(-1, 3)

