"""The ground control points' part of the similarity fit (:mod:`pipeline.stages.georef`):
their whitened rows' data, and what the fit says of them afterwards (each point's residual,
one warning for the points off the fit, one for control heights on another datum than the
photos').

Surveyed points marked in the photos (:mod:`pipeline.io.control_points`), triangulated in the
SfM frame with their covariance Sigma_k (:mod:`pipeline.stages.control`), add

    r_gcp,k = L_k^T (s R x_k + t - g_k)                       (3 per point)

with L_k L_k^T = C_k^-1, C_k = diag(survey sigma^2) + s^2 R Sigma_k R^T (the survey's error
and the triangulation's, whitened at the start's and then the fit's scale and rotation).
Three points or more, not on a line, start the fit (Umeyama on them).  Their rows count at
their own variance factor (the mean of their squared residuals, from three points on, never
below 1) in the covariance, not at the camera positions'.  The report gives each point's
residual, sigma and normalised 3-D residual; points beyond ``CONTROL_RESIDUAL_WARN`` sigma
are warned about in one line (a wrong coordinate, CRS or mark; the soft-L1 loss outvotes it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: a control point whose normalised 3-D residual (Mahalanobis, chi with 3 dof) exceeds this
#: is warned about (chi^2_3 beyond 16: p = 0.001)
CONTROL_RESIDUAL_WARN = 4.0
#: fitted to control points, the cameras' mean height offset from their position priors is
#: warned about beyond 3 sigma of that mean and this (a datum mix-up: geoid undulation)
CONTROL_HEIGHT_WARN_M = 5.0


@dataclass
class ControlTargets:
    """Ground control points for the fit (:mod:`pipeline.stages.control`): their triangulated
    SfM-frame positions with covariance, and their surveyed ENU positions with one sigma."""

    ids: list[str]
    xyz_sfm: NDArray[np.float64]  # (m, 3)
    cov_sfm: NDArray[np.float64]  # (m, 3, 3), SfM units^2
    enu_m: NDArray[np.float64]  # (m, 3)
    sigma_m: NDArray[np.float64]  # (m, 3) the survey's one sigma (east, north, up)
    file: str = ""  # the control point file's name, for messages

    @property
    def spans_plane(self) -> bool:
        """Three points or more, not on a line: enough to set a similarity alone."""
        if len(self.ids) < 3:
            return False
        sv = np.linalg.svd(self.xyz_sfm - self.xyz_sfm.mean(0), compute_uv=False)
        return bool(sv[1] > 1e-3 * sv[0])

    def covariance(self, s: float, R: NDArray[np.float64]) -> NDArray[np.float64]:
        """(m, 3, 3) C = diag(sigma^2) + s^2 R cov_sfm R^T: each point's residual covariance
        in ENU, the survey's and the triangulation's."""
        return np.einsum("ij,mjk,lk->mil", R, self.cov_sfm, R) * s**2 + \
            np.einsum("mi,ij->mij", self.sigma_m**2, np.eye(3))

    def whitening(self, s: float, R: NDArray[np.float64]) -> NDArray[np.float64]:
        """(m, 3, 3) L^T with L L^T = C^-1 (:meth:`covariance`): the residual
        L^T (s R x + t - enu) has unit covariance."""
        C = self.covariance(s, R)
        return np.transpose(np.linalg.cholesky(np.linalg.inv(C)), (0, 2, 1))


def control_report(ctl: ControlTargets, s: float, R: NDArray[np.float64],
                    t: NDArray[np.float64], vf_ctl: float, warnings: list[str]
                    ) -> dict[str, Any]:
    """report.json's ``georeference.control``: each control point's residual (fitted model
    minus survey, ENU m), its one sigma (survey and triangulation), its normalised 3-D
    residual; control points beyond ``CONTROL_RESIDUAL_WARN`` of their sigma are warned about,
    in one line."""
    e = s * ctl.xyz_sfm @ R.T + t - ctl.enu_m
    C = ctl.covariance(s, R)
    z = np.sqrt(np.einsum("mi,mij,mj->m", e, np.linalg.inv(C), e))
    sig = np.sqrt(np.einsum("mii->mi", C))
    bad = [k for k in range(len(ctl.ids)) if z[k] > CONTROL_RESIDUAL_WARN]
    if bad:
        k = bad[int(np.argmax(z[bad]))]
        warnings.append(
            f"{len(bad)} of {len(ctl.ids)} control points disagree with the fitted model beyond "
            f"{CONTROL_RESIDUAL_WARN:g} sigma (worst: {ctl.ids[k]}, "
            f"{float(np.linalg.norm(e[k])):.2f} m off, {z[k]:.1f} sigma): check their "
            "coordinates, their CRS and their marks")
    return {
        "used": len(ctl.ids),
        "residual_rms_m": round(float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), 4),
        "residual_rms_enu_m": np.sqrt(np.mean(e**2, axis=0)).round(4).tolist(),
        "variance_factor": round(vf_ctl, 3),
        "points": [{"id": ctl.ids[k], "residual_enu_m": e[k].round(4).tolist(),
                    "sigma_m": sig[k].round(4).tolist(), "normalised": round(float(z[k]), 3)}
                   for k in range(len(ctl.ids))],
    }


def camera_height_offset(pos_res: NDArray[np.float64], sig_p: NDArray[np.float64], vf: float,
                         warnings: list[str]) -> dict[str, float]:
    """The cameras' mean height offset from their position priors (fitted minus prior,
    weighted) once the fit follows the control points; beyond 3 sigma of that mean and
    ``CONTROL_HEIGHT_WARN_M`` the two height systems disagree (a warning)."""
    if len(pos_res) < 3:
        return {}
    w = 1.0 / sig_p[:, 2] ** 2
    dz = float(w @ pos_res[:, 2] / w.sum())
    dz_sig = float(np.sqrt(vf / w.sum()))
    if abs(dz) > max(3.0 * dz_sig, CONTROL_HEIGHT_WARN_M):
        warnings.append(
            f"fitted to the control points, the cameras sit {dz:+.1f} m from their position "
            f"priors' heights on average ({abs(dz) / dz_sig:.0f} sigma): the control points' "
            "heights and the photos' altitudes disagree; check that both are ellipsoidal "
            "(WGS84) heights (an orthometric, sea-level height differs by the geoid's "
            "undulation, tens of metres) and the control points' CRS")
    return {"camera_height_offset_m": round(dz, 3)}
