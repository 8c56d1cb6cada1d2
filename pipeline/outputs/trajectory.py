"""``trajectory.csv``: the fused trajectory, one row per rigid body, in one layout (the
columns of :data:`TRAJECTORY_COLUMNS`): UTC unix time, WGS84 latitude, longitude and
ellipsoidal height, ENU metres about the report's ``enu_origin``, their one sigma, the
``world_from_device`` quaternion (ENU world, Hamilton, qw >= 0), the ENU velocity and the
heading with its one sigma.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from fusion_core.rotation import heading_of, quat_from_matrix

TRAJECTORY_COLUMNS = ("time_unix_s,lat_deg,lon_deg,h_m,e_m,n_m,u_m,sigma_e_m,sigma_n_m,"
                      "sigma_u_m,qw,qx,qy,qz,ve_m_s,vn_m_s,vu_m_s,heading_deg,sigma_heading_deg")
#: the columns' printf formats: 1 us, ~0.1 mm in lat/lon, 0.1 mm, 1e-8 in the quaternion
TRAJECTORY_FORMATS = (["%.6f", "%.9f", "%.9f", "%.4f"] + ["%.4f"] * 6 + ["%.8f"] * 4
                      + ["%.4f"] * 3 + ["%.3f", "%.3f"])


def trajectory_csv_rows(t_unix_s: ArrayLike, enu_m: ArrayLike, origin: dict[str, float],
                        sigma_enu_m: ArrayLike, world_from_device: ArrayLike,
                        velocity_m_s: ArrayLike, heading_sigma_rad: ArrayLike) -> bytes:
    """trajectory.csv's bytes from arrays: (n,) UTC unix s; (n, 3) ENU m about ``origin``
    (``{"lat_deg", "lon_deg", "h_m"}``) and their (n, 3) one sigma; (n, 3, 3)
    world_from_device; (n, 3) ENU velocity m/s; (n,) heading one sigma, rad."""
    t = np.asarray(t_unix_s, dtype=float)
    enu = np.asarray(enu_m, dtype=float).reshape(-1, 3)
    R = np.asarray(world_from_device, dtype=float)
    o = origin
    lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2],
                                       o["lat_deg"], o["lon_deg"], o["h_m"])
    q = quat_from_matrix(R)
    hd = np.degrees(heading_of(R))
    sh = np.degrees(np.asarray(heading_sigma_rad, dtype=float))
    cols = np.column_stack([t, lat, lon, h, enu, np.asarray(sigma_enu_m, dtype=float), q,
                            np.asarray(velocity_m_s, dtype=float), hd, sh])
    buf = io.StringIO()
    np.savetxt(buf, cols, fmt=TRAJECTORY_FORMATS, delimiter=",", header=TRAJECTORY_COLUMNS,
               comments="")
    return buf.getvalue().encode()


def trajectory_csv(res: Any) -> bytes:
    """trajectory.csv of a fused track (a :class:`pipeline.stages.fuse.FuseResult`): one row
    per rigid body (quaternion = world_from_device, ENU world, heights ellipsoidal)."""
    return trajectory_csv_rows(res.t_unix_s, res.enu_m, res.origin, res.sigma_enu_m,
                               res.world_from_device, res.velocity_m_s, res.heading_sigma_rad)


def read_trajectory_csv(path: Path | str) -> dict[str, NDArray[np.float64]]:
    """``{"t", "enu", "sigma"}`` from a ``trajectory.csv`` (as :func:`trajectory_csv` writes
    it)."""
    path = Path(path)
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    col = {name: i for i, name in enumerate(header)}

    def cols(*names: str) -> NDArray[np.float64]:
        return data[:, [col[n] for n in names]].astype(float)

    return {"t": cols("time_unix_s")[:, 0], "enu": cols("e_m", "n_m", "u_m"),
            "sigma": cols("sigma_e_m", "sigma_n_m", "sigma_u_m")}
