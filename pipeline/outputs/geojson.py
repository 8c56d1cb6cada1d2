"""``cameras.geojson`` and ``trajectory.geojson`` (DESIGN "Outputs"), RFC 7946: coordinates
``[lon, lat, h]`` with heights above the WGS84 ellipsoid.

* ``cameras.geojson`` holds one Point ``[lon, lat, h]`` per photo with the
  ``world_from_camera`` quaternion (ENU world, COLMAP camera axes: x right, y down, z forward)
  and the 1-sigma position uncertainty.
* ``trajectory.geojson`` holds the fused track as one LineString (thinned to at most
  ``TRAJECTORY_MAX_POINTS`` vertices).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from fusion_core.rotation import quat_from_matrix
from pipeline.errors import BadInputError
from pipeline.outputs.ply import check_origin

ROTATION_TOL = 1e-6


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
    lat0, lon0, h0 = check_origin(origin)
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


#: trajectory.geojson: at most this many vertices (longer tracks are thinned evenly)
TRAJECTORY_MAX_POINTS = 5000


def trajectory_geojson(res: Any, max_points: int = TRAJECTORY_MAX_POINTS) -> bytes:
    """trajectory.geojson: the fused track (a :class:`pipeline.stages.fuse.FuseResult`, or
    anything with its ``t_unix_s``, ``enu_m`` and ``origin``) as a LineString [lon, lat, h]
    (decimated to at most ``max_points`` vertices) with the origin and time span as
    properties."""
    o = res.origin
    step = max(1, int(np.ceil(res.t_unix_s.size / max_points)))
    idx = np.unique(np.r_[np.arange(0, res.t_unix_s.size, step), res.t_unix_s.size - 1])
    lat, lon, h = pymap3d.enu2geodetic(res.enu_m[idx, 0], res.enu_m[idx, 1], res.enu_m[idx, 2],
                                       o["lat_deg"], o["lon_deg"], o["h_m"])
    coords = [[round(float(a), 9), round(float(b), 9), round(float(c), 3)]
              for a, b, c in zip(lon, lat, h, strict=True)]
    fc = {"type": "FeatureCollection", "features": [{
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": coords},
        "properties": {"name": "fused trajectory", "start_unix_s": float(res.t_unix_s[0]),
                       "stop_unix_s": float(res.t_unix_s[-1]), "enu_origin": o,
                       "heights": "ellipsoidal (WGS84)"}}]}
    return (json.dumps(fc) + "\n").encode()
