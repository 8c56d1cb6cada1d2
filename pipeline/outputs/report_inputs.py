"""report.html's inputs: plain dicts of arrays (ENU metres about ``report["enu_origin"]``, UTC
unix seconds) made from what :mod:`pipeline.stages.fuse` returns and reads
(:func:`track_from_fused`, :func:`gnss_from_streams`, :func:`residuals_from_fused`,
:func:`fusion_inputs`), from the photos (:func:`geotags_from_photos`) and from the output
folder (:func:`cameras_from_geojson`).  Every rejected-fix mark is the fusion's own
(``FuseResult.fix_rejected``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray

from fusion_core.rotation import G, interpolate_rotations, log_so3
from pipeline.io import GnssFixes
from pipeline.outputs.geojson import read_cameras_geojson
from pipeline.stages.fuse_types import FuseOptions
from pipeline.stages.fusion_inputs import FusionInputs, gnss_enu

#: a GNSS fix whose up sigma is this or more has no height (the fusion gives those 1e4 m)
NO_HEIGHT_SIGMA_M = 1e3


# --- inputs from the pipeline's objects ----------------------------------------------------------

def track_from_fused(fused: Any) -> dict[str, NDArray[np.float64]]:
    """The fused trajectory of a :class:`pipeline.stages.fuse.FuseResult`: ``{"t", "enu",
    "sigma"}``."""
    return {"t": np.asarray(fused.t_unix_s, dtype=float),
            "enu": np.asarray(fused.enu_m, dtype=float).reshape(-1, 3),
            "sigma": np.asarray(fused.sigma_enu_m, dtype=float).reshape(-1, 3)}



def gnss_from_streams(streams: FusionInputs | GnssFixes, origin: Mapping[str, float], *,
                      fused: Any = None, options: Any = None) -> dict[str, Any] | None:
    """The GNSS fixes of :func:`pipeline.stages.fuse.load_log`'s streams (or a
    :class:`pipeline.io.GnssFixes`) in ENU about ``origin``, as the fusion saw them.

    ``sigma`` is the one-sigma per axis the fusion gave each fix
    (:func:`pipeline.stages.fusion_inputs.gnss_enu`, with the defaults of the
    :class:`pipeline.stages.fuse.FuseOptions` ``options``).  With ``fused``, ``rejected`` marks
    the fixes the fusion rejected: its own mask
    (:attr:`pipeline.stages.fuse.FuseResult.fix_rejected`, the one source of every rejected-fix
    count), matched by time; never a second screening (None without the fusion's mask)."""
    g = streams.gnss if isinstance(streams, FusionInputs) else streams
    if g is None or g.t_s.size == 0:
        return None
    _, _, sigma = gnss_enu(g, options or FuseOptions())
    h = np.where(np.isfinite(g.h_m), g.h_m, 0.0)
    e, n, u = pymap3d.geodetic2enu(g.lat_deg, g.lon_deg, h, origin["lat_deg"], origin["lon_deg"],
                                   origin["h_m"])
    enu = np.column_stack([e, n, u]).astype(float)
    out: dict[str, Any] = {"t": np.asarray(g.t_s, dtype=float), "enu": enu, "sigma": sigma,
                           "rejected": None}
    mask_t = getattr(fused, "fix_t_unix_s", None)
    if fused is not None and mask_t is not None and len(mask_t):
        # the fusion's own marks (fixes at the same time, to the microsecond)
        bad = np.round(np.asarray(mask_t)[np.asarray(fused.fix_rejected, dtype=bool)], 6)
        out["rejected"] = np.isin(np.round(out["t"], 6), bad)
    return out


def residuals_from_fused(fused: Any, streams: FusionInputs,
                         gnss: Mapping[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """Per-sensor residuals against a :class:`pipeline.stages.fuse.FuseResult`.

    - ``"GNSS position"`` (m, east/north/up): fix minus the fused track at the fix's time
      (``gnss`` as from :func:`gnss_from_streams`; its ``rejected`` marks are kept);
    - ``"accelerometer"`` (m/s^2, device x/y/z): between two rigid bodies, the measured
      specific force turned to ENU with the fused orientation and averaged, minus
      ``(v_k+1 - v_k) / dt - g`` from the fused velocities, turned back to the device's axes;
    - ``"gyroscope"`` (rad/s, device x/y/z): the mean rate measured between two rigid bodies
      minus ``Log(R_k^T R_k+1) / dt`` from the fused orientations.

    The means integrate the samples' linear interpolant over each interval exactly."""
    out: dict[str, dict[str, Any]] = {}
    track = track_from_fused(fused)
    if gnss is not None and len(gnss["t"]):
        x, _, inside = at_times(track, np.asarray(gnss["t"], dtype=float))
        r = np.asarray(gnss["enu"], dtype=float) - x
        if gnss.get("sigma") is not None:  # a fix without a height has none to compare
            r[np.asarray(gnss["sigma"], dtype=float)[:, 2] >= NO_HEIGHT_SIGMA_M, 2] = np.nan
        rej = gnss.get("rejected")
        out["GNSS position"] = {
            "t": np.asarray(gnss["t"], dtype=float)[inside], "r": r[inside], "unit": "m",
            "labels": ["east", "north", "up"],
            "rejected": None if rej is None else np.asarray(rej, dtype=bool)[inside]}
    t_n = track["t"]
    if t_n.size < 2:
        return out
    dt_n = np.diff(t_n)
    ok = dt_n > 0
    t_mid = (t_n[:-1] + t_n[1:]) / 2
    R = np.asarray(fused.world_from_device, dtype=float)
    acc = streams.accel
    if acc is not None and len(acc[0]):
        ta = np.asarray(acc[0], dtype=float)
        f_world = np.einsum("nij,nj->ni", interpolate_rotations(t_n, R, ta),
                            np.asarray(acc[1], dtype=float))
        f_meas = interval_means(t_n, ta, f_world)
        v = np.asarray(fused.velocity_m_s, dtype=float)
        f_pred = np.diff(v, axis=0) / np.where(ok, dt_n, 1.0)[:, None] + np.array([0.0, 0.0, G])
        R_mid = interpolate_rotations(t_n, R, t_mid)
        r = np.einsum("nji,nj->ni", R_mid, f_meas - f_pred)  # back to device axes
        keep = ok & np.all(np.isfinite(r), axis=1)
        out["accelerometer"] = {"t": t_mid[keep], "r": r[keep], "unit": "m/s^2",
                                "labels": ["x", "y", "z"]}
    gyr = streams.gyro
    if gyr is not None and len(gyr[0]):
        w_meas = interval_means(t_n, np.asarray(gyr[0], dtype=float),
                                 np.asarray(gyr[1], dtype=float))
        rel = log_so3(np.swapaxes(R[:-1], -1, -2) @ R[1:])
        w_pred = rel / np.where(ok, dt_n, 1.0)[:, None]
        keep = ok & np.all(np.isfinite(w_meas), axis=1)
        out["gyroscope"] = {"t": t_mid[keep], "r": (w_meas - w_pred)[keep], "unit": "rad/s",
                            "labels": ["x", "y", "z"]}
    return out


def geotags_from_photos(photos: Mapping[str, Any], origin: Mapping[str, float],
                        time_offset_s: float | None = None) -> dict[str, Any] | None:
    """Photo geotags in ENU about ``origin``: ``{"names", "enu", "t"}`` from a mapping of image
    name to :class:`pipeline.photos.meta.PhotoMeta` (photos without a geotag are left out; a missing
    altitude is NaN up; ``t`` is the capture time minus ``time_offset_s``, on the log's clock)."""
    names, llh, t = [], [], []
    for name, m in photos.items():
        if m.lat_deg is None or m.lon_deg is None:
            continue
        names.append(str(name))
        llh.append((m.lat_deg, m.lon_deg, np.nan if m.alt_m is None else m.alt_m))
        t.append(np.nan if m.time_unix_s is None else m.time_unix_s - (time_offset_s or 0.0))
    if not names:
        return None
    a = np.asarray(llh, dtype=float)
    e, n, u = pymap3d.geodetic2enu(a[:, 0], a[:, 1], np.nan_to_num(a[:, 2]), origin["lat_deg"],
                                   origin["lon_deg"], origin["h_m"])
    u = np.where(np.isfinite(a[:, 2]), u, np.nan)
    return {"names": names, "enu": np.column_stack([e, n, u]), "t": np.asarray(t, dtype=float)}


def fusion_inputs(fused: Any, streams: FusionInputs, options: Any = None
                  ) -> dict[str, Any]:
    """``track``, ``gnss`` and ``residuals`` for :func:`write_report_html` from a fusion:
    ``write_report_html(out, report, **fusion_inputs(fused, streams, options))``."""
    gnss = gnss_from_streams(streams, fused.origin, fused=fused, options=options)
    return {"track": track_from_fused(fused), "gnss": gnss,
            "residuals": residuals_from_fused(fused, streams, gnss)}


def camera_residuals(cameras: Mapping[str, Any], track: Mapping[str, Any]
                     ) -> dict[str, Any] | None:
    """SfM camera centres minus the fused track at the cameras' times (log clock), m."""
    t = np.asarray(cameras["t"], dtype=float)
    x, _, inside = at_times(track, t)
    if not inside.any():
        return None
    r = np.asarray(cameras["enu"], dtype=float) - x
    return {"t": t[inside], "r": r[inside], "unit": "m", "labels": ["east", "north", "up"]}


def at_times(track: Mapping[str, Any], t: NDArray[np.float64]
              ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Track position and sigma interpolated at ``t``, and which ``t`` lie on the track."""
    tt = np.asarray(track["t"], dtype=float)
    enu = np.asarray(track["enu"], dtype=float)
    sig = np.asarray(track["sigma"], dtype=float)
    x = np.column_stack([np.interp(t, tt, enu[:, k]) for k in range(3)])
    s = np.column_stack([np.interp(t, tt, sig[:, k]) for k in range(3)])
    inside = np.isfinite(t) & (t >= tt[0]) & (t <= tt[-1]) if tt.size else np.zeros(t.shape, bool)
    return x.reshape(-1, 3), s.reshape(-1, 3), inside


def interval_means(t_nodes: NDArray[np.float64], t: NDArray[np.float64],
                    x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean over each [t_k, t_k+1] of the samples' linear interpolant: its exact integral
    (trapezoids between samples, the partial ones at the ends) over dt; NaN where the interval
    is not inside the samples' span or holds no sample (a gap)."""
    x = np.asarray(x, dtype=float).reshape(t.size, -1)
    if t.size < 2:
        return np.full((max(t_nodes.size - 1, 0), x.shape[1]), np.nan)
    h = np.diff(t)
    cum = np.vstack([np.zeros((1, x.shape[1])),
                     np.cumsum((x[:-1] + x[1:]) / 2 * h[:, None], axis=0)])
    i = np.clip(np.searchsorted(t, t_nodes, side="right") - 1, 0, t.size - 2)
    tau = np.clip(t_nodes - t[i], 0.0, h[i])[:, None]
    slope = (x[i + 1] - x[i]) / h[i][:, None]
    F = cum[i] + x[i] * tau + 0.5 * slope * tau**2
    dt_n = np.diff(t_nodes)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.diff(F, axis=0) / dt_n[:, None]
    count = np.diff(np.searchsorted(t, t_nodes))
    ok = (t_nodes[:-1] >= t[0]) & (t_nodes[1:] <= t[-1]) & (dt_n > 0) & (count > 0)
    return np.where(ok[:, None], mean, np.nan)


# --- reading the output folder -------------------------------------------------------------------

def cameras_from_geojson(out_dir: Path, origin: Mapping[str, float] | None
                         ) -> dict[str, Any] | None:
    """The SfM cameras of ``OUT/cameras.geojson`` in ENU about ``origin`` (else the file's
    own): ``{"names", "enu", "t" (NaN where unknown), "sigma"}``; None without cameras."""
    path = out_dir / "cameras.geojson"
    if not path.exists():
        return None
    g = read_cameras_geojson(path)
    if not g["names"]:
        return None
    o = origin or g["enu_origin"] or {"lat_deg": float(g["lat_deg"][0]),
                                      "lon_deg": float(g["lon_deg"][0]),
                                      "h_m": float(g["h_m"][0])}
    e, n, u = pymap3d.geodetic2enu(g["lat_deg"], g["lon_deg"], g["h_m"], o["lat_deg"],
                                   o["lon_deg"], o["h_m"])
    t = np.asarray(g["t_unix_s"], dtype=float)
    return {"names": list(g["names"]), "enu": np.column_stack([e, n, u]).reshape(-1, 3),
            "t": np.where(t > 0, t, np.nan), "sigma": g["sigma_enu_m"]}


def as_arrays(d: Mapping[str, Any] | None, *keys: str) -> dict[str, Any] | None:
    """A copy of ``d`` with ``keys`` as float arrays (enu/sigma as (n, 3))."""
    if d is None:
        return None
    out = dict(d)
    for k in keys:
        if out.get(k) is None:
            continue
        a = np.asarray(out[k], dtype=float)
        out[k] = a.reshape(-1, 3) if k in ("enu", "sigma") else a.reshape(-1)
    return out
