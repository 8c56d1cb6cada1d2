"""Georeference and level an SfM model: the similarity that takes the SfM frame to ENU.

SfM gives camera poses in an arbitrary frame (scale, rotation, origin unknown).  Each camera i
has priors in the world (ENU) frame:

* a position p_i with per-axis sigma (the fused trajectory at the photo's time, or the photo's
  EXIF geotag);
* an "up" direction in its own camera frame u_i (from the fused device orientation and
  camera_from_device, or the photo's orientation flag with the paper's 45 degrees, or the
  Mapillary accelerometer vector), with an angular sigma;
* where the photo has one, a compass azimuth a_i of its viewing direction, with a sigma.

The similarity x_enu = s R x_sfm + t is the robust least-squares fit of

    r_pos,i = (s R c_i + t - p_i) / sigma_i                  (3 per camera)
    r_up,i  = horizontal part of R W_i u_i / sigma_up,i        (2 per camera)
    r_az,i  = wrap(azimuth(R W_i e_z) - a_i) |horizontal part| / sigma_az,i   (1 per camera)

where c_i, W_i are the SfM camera centre and world_from_camera.  Positions alone (COLMAP's
``align_reconstruction_to_locations``) leave a ground-level scene tilted: its cameras lie near a
plane, so only the vertical GNSS noise pins the roll; the up priors level it.  A soft-L1 loss
lets a wrong geotag be outvoted.  Started from Umeyama's closed form on the positions (or from
the mean up vector when the positions are too few or collinear).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from fusion_core.rotation import exp_so3


@dataclass
class CameraPriors:
    pos_enu_m: NDArray[np.float64]  # (n, 3), NaN rows where unknown
    pos_sigma_m: NDArray[np.float64]  # (n, 3)
    up_cam: NDArray[np.float64]  # (n, 3) unit vector in the camera frame, NaN where unknown
    up_sigma_rad: NDArray[np.float64]  # (n,)
    #: (n,) azimuth of the camera's viewing direction (clockwise from true north; the photo's
    #: compass), NaN where unknown, and its one sigma
    compass_rad: NDArray[np.float64] | None = None
    compass_sigma_rad: NDArray[np.float64] | None = None


@dataclass
class Similarity:
    scale: float
    R: NDArray[np.float64]  # enu_from_sfm rotation
    t: NDArray[np.float64]
    report: dict = field(default_factory=dict)
    #: covariance of (log scale, rotation vector in ENU, translation), Gauss-Newton
    cov: NDArray[np.float64] | None = None

    def apply(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.scale * x @ self.R.T + self.t

    def predicted_cov(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, 3, 3) covariance of :meth:`apply` at SfM points ``x`` from the fit's own
        uncertainty: J = [s R x, -[s R x]_x, I] against (log s, rotation, translation)."""
        y = self.scale * np.asarray(x, dtype=float) @ self.R.T
        n = y.shape[0]
        J = np.zeros((n, 3, 7))
        J[:, :, 0] = y
        J[:, 0, 2], J[:, 0, 3] = y[:, 2], -y[:, 1]  # -[y]_x
        J[:, 1, 1], J[:, 1, 3] = -y[:, 2], y[:, 0]
        J[:, 2, 1], J[:, 2, 2] = y[:, 1], -y[:, 0]
        J[:, :, 4:] = np.eye(3)
        if self.cov is None:  # a singular fit: nothing is known of the prediction
            return np.broadcast_to(np.diag(np.full(3, np.inf)), (n, 3, 3)).copy()
        return np.einsum("nij,jk,nlk->nil", J, self.cov, J)


def umeyama(src: NDArray[np.float64], dst: NDArray[np.float64]) -> tuple[float,
                                                                          NDArray[np.float64],
                                                                          NDArray[np.float64]]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = float((a**2).sum() / len(src))
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def _rotation_between(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """The smallest rotation taking unit vector a to unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3) if a @ b > 0 else exp_so3(np.array([np.pi, 0, 0]))
    return exp_so3(v / s * np.arctan2(s, a @ b))


def estimate_similarity(centres: NDArray[np.float64], world_from_camera: NDArray[np.float64],
                        priors: CameraPriors, loss: str = "soft_l1") -> Similarity:
    """The robust fit described in the module docstring."""
    have_p = np.all(np.isfinite(priors.pos_enu_m), axis=1)
    have_u = np.all(np.isfinite(priors.up_cam), axis=1)
    if have_p.sum() < 2:
        raise ValueError("georeferencing needs at least two camera positions (geotags or a "
                         "fused trajectory)")
    up_sfm = np.einsum("nij,nj->ni", world_from_camera, np.nan_to_num(priors.up_cam))
    c, p = centres[have_p], priors.pos_enu_m[have_p]
    spread = np.linalg.svd(c - c.mean(0), compute_uv=False)
    collinear = have_p.sum() < 3 or spread[1] < 1e-3 * max(spread[0], 1e-12)
    if not collinear:
        s0, R0, t0 = umeyama(c, p)
    else:
        s0 = float(np.linalg.norm(p[-1] - p[0])) / max(float(np.linalg.norm(c[-1] - c[0])),
                                                       1e-12)
        R0 = np.eye(3)
        t0 = p.mean(0) - s0 * c.mean(0)
    if have_u.any():
        # level the start: the mean up (rotated) should be +z
        mean_up = (R0 @ up_sfm[have_u].T).T.mean(0)
        if np.linalg.norm(mean_up) > 1e-6:
            L = _rotation_between(mean_up, np.array([0.0, 0.0, 1.0]))
            R0 = L @ R0
            t0 = p.mean(0) - s0 * R0 @ c.mean(0)
    sig_p = priors.pos_sigma_m[have_p]
    ups = up_sfm[have_u]
    sig_u = priors.up_sigma_rad[have_u]
    scale_c = float(np.linalg.norm(c - c.mean(0), axis=1).mean()) or 1.0

    def unpack(x: NDArray[np.float64]) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
        return s0 * np.exp(x[0]), exp_so3(x[1:4]) @ R0, t0 + x[4:7]

    have_c = (np.isfinite(priors.compass_rad) if priors.compass_rad is not None
              else np.zeros(len(centres), dtype=bool))
    view_sfm = world_from_camera[have_c][:, :, 2]  # camera z (viewing direction), SfM frame
    az = priors.compass_rad[have_c] if priors.compass_rad is not None else np.zeros(0)
    sig_c = (priors.compass_sigma_rad[have_c] if priors.compass_sigma_rad is not None
             else np.zeros(0))

    def resid(x: NDArray[np.float64]) -> NDArray[np.float64]:
        s, R, t = unpack(x)
        parts = [((s * c @ R.T + t - p) / sig_p).ravel()]
        if ups.size:
            uw = ups @ R.T
            parts.append((uw[:, :2] / sig_u[:, None]).ravel())
        if az.size:
            # azimuth of the viewing direction, weighted by how horizontal it is (a camera
            # looking straight down has none)
            d = view_sfm @ R.T
            dh = np.hypot(d[:, 0], d[:, 1])
            err = np.angle(np.exp(1j * (np.arctan2(d[:, 0], d[:, 1]) - az)))
            parts.append(err * dh / sig_c)
        return np.concatenate(parts)

    x0 = np.zeros(7)
    sol = least_squares(resid, x0, loss=loss, f_scale=1.0, x_scale=np.r_[0.01, [0.01] * 3,
                                                                         [scale_c] * 3])
    s, R, t = unpack(sol.x)
    # covariance of the rotation part from the Jacobian (Gauss-Newton)
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J)
        rot_sigma_deg = np.degrees(np.sqrt(np.clip(np.diag(cov)[1:4], 0, None))).tolist()
        scale_sigma = float(np.sqrt(max(cov[0, 0], 0.0)))
    except np.linalg.LinAlgError:
        cov = None
        rot_sigma_deg, scale_sigma = [float("inf")] * 3, float("inf")
    r = resid(sol.x)
    npos = 3 * int(have_p.sum())
    pos_res = (s * c @ R.T + t - p)
    report = {
        "cameras_with_position": int(have_p.sum()),
        "cameras_with_up": int(have_u.sum()),
        "cameras_with_compass": int(have_c.sum()),
        "scale": s, "scale_sigma_rel": scale_sigma,
        "rotation_sigma_deg": rot_sigma_deg,
        "position_residual_rms_m": float(np.sqrt(np.mean(np.sum(pos_res**2, axis=1)))),
        "up_residual_rms_deg": float(np.degrees(np.sqrt(np.mean(
            (r[npos:npos + 2 * len(ups)] * np.repeat(sig_u, 2)) ** 2)))) if ups.size else None,
        "compass_residual_rms_deg": float(np.degrees(np.sqrt(np.mean(
            (r[npos + 2 * len(ups):] * sig_c) ** 2)))) if az.size else None,
        "collinear_track": bool(collinear),
        "loss": loss,
    }
    return Similarity(float(s), R, t, report, cov)
