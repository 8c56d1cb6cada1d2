"""Georeference and level an SfM model: the similarity that takes the SfM frame to ENU.

SfM gives camera poses in an arbitrary frame (scale, rotation, origin unknown).  Each camera i
has priors in the world (ENU) frame:

* a position p_i with per-axis sigma (the fused trajectory at the photo's time, or the photo's
  EXIF geotag);
* an "up" direction in its own camera frame u_i (from the fused device orientation and
  camera_from_device, or the photo's orientation flag with the paper's 45 degrees, or the
  Mapillary accelerometer vector), with an angular sigma;
* where the photo has one, a compass azimuth a_i of its viewing direction, with a sigma;
* where the photo has one (a drone's gimbal yaw), a heading: the azimuth b_i of a given
  camera-frame axis h_i (for a nadir photo its viewing direction has no azimuth; DJI's yaw is
  that of the gimbal's horizontal forward axis, camera -y at nadir), with a sigma;
* where the photos have them (a drone's barometric RelativeAltitude), heights q_i relative to
  one another: q_i = height_i - A + noise, the offset A common to all of them and unknown
  (the take-off point's height), with a sigma.

The similarity x_enu = s R x_sfm + t is the robust least-squares fit of

    r_pos,i = (s R c_i + t - p_i) / sigma_i                  (3 per camera)
    r_up,i  = horizontal part of R W_i u_i / sigma_up,i        (2 per camera)
    r_az,i  = wrap(azimuth(R W_i e_z) - a_i) |horizontal part| / sigma_az,i   (1 per camera)
    r_hd,i  = wrap(azimuth(R W_i h_i) - b_i) |horizontal part| / sigma_hd,i   (1 per camera)
    r_q,i   = (d_i - A) / sigma_q,i,  d_i = (s R c_i + t)_up - q_i              (1 per camera)

with A profiled out (its weighted least-squares value, sum d_i / sigma_q,i^2 over sum
1 / sigma_q,i^2): the relative heights pull on the tilt and the cameras' heights relative to one
another and on nothing absolute, which is left to the position priors' vertical (each photo's
own, independent geotag noise), so that the offset the photos share is counted once.  They
say nothing of the scale where the cameras fly level (their heights all alike): a level
survey's scale, and so its flying height above the ground, stays the horizontal positions'.
where c_i, W_i are the SfM camera centre and world_from_camera.  Positions alone (COLMAP's
``align_reconstruction_to_locations``) leave a ground-level scene tilted: its cameras lie near a
plane, so only the vertical GNSS noise pins the roll; the up priors level it.  A soft-L1 loss
lets a wrong geotag be outvoted.  Started from Umeyama's closed form on the positions (or from
the mean up vector when the positions are too few or collinear).

The scale
---------
The fit above is the maximum of the full likelihood with the priors' own sigmas as the noise
(the SfM centres are the precise regressors, the position priors the noisy targets).  Its
Gauss-Newton covariance gives the scale's one sigma, ``scale_sigma_rel`` (of log s, i.e.
relative), widened by sqrt(variance factor) when the positions scatter more about the fit than
their sigmas say (a robust one: median of the squared normalised residuals / 0.455), and
narrowed by it too when the sigmas were only assumed (``CameraPriors.pos_sigma_assumed``:
geotags with no accuracy tag get ``[run] default_geotag_accuracy_m`` = 10 m, 4.4x a drone's
1.5 m; the drone sets' scale sigma was 5.4-5.8 % for errors of 0.2-2.3 %).  To first
order sigma_rel = sigma_p / (s_spread sqrt(n)): the geotag noise against the centred cameras'
spread.  Positions read off one fused track are not n independent priors: the track
smooths the GNSS fixes over a window, so neighbouring photos share their errors.  Each prior's
rows then count with its own share of the information (``CameraPriors.pos_info_share``, from
:func:`pipeline.stages.priors.track_information_share`) in the covariance and the evidence
below; the fit itself is unchanged.  Counting them as independent made the scale's sigma
with a log 2-3x too small on bench_georef (errors of 2.5-3.3 sigma).  While the sigma is small
the fit is trusted as it is.  When the noise swamps the spread
the scale is not merely noisy but ill-posed, both ways (measured on three rendered hand-held
sets, 12 photos 2.2 m apart, geotags 5 m / 8 m, 30 draws each; scale / truth):

* independent geotags: the free yaw aligns the cameras with the noise, so the fitted scale is
  biased *up* (the modulus of a noisy 2-D regression coefficient): median 2.6x, 73 % of the
  draws beyond 1.5x;
* geotags (or a fused track) that do not follow the motion -- a phone repeating a stale fix, a
  track that smoothed a slow shuffle away -- have a smaller spread than the cameras, and least
  squares of those targets on the cameras shrinks the model toward a point (the collapse,
  regression dilution): median 0.24x, 99 % below 1/1.5 (the field's iPhone set shrank 15x).
  With noisy targets on exact regressors the fit itself is unbiased; the dilution is in
  targets whose spread is not the cameras'.

Observability is decided on the profile of the likelihood over log s: the scale is
*unobservable* from the positions when its relative sigma exceeds
``SCALE_UNOBSERVABLE_SIGMA_REL`` (0.3) or when the fitted scale explains the positions by less
than ``SCALE_MIN_EVIDENCE_CHI2`` (= 1/0.3^2, chi-square units: twice the robust cost, divided by
the variance factor) better than the profile's limit s -> 0, every camera shrunk onto one
point -- the likelihood-ratio test of "the priors saw the cameras move at all" (for a Gaussian
profile it equals 1/sigma_rel^2, so the two agree; the second catches a flat profile that the
local curvature misses).  Pure noise passes it about 0.4 % of the time (chi-square, 2 dof).

An unobservable scale is then set by a rule, never by the collapse, and the fit is warned
about (``Similarity.warnings``), with ``scale_observable = False`` in the report:

1. the cameras' height above the ground under them, in the SfM frame, taken as a hand-held
   photo's ``HANDHELD_CAMERA_HEIGHT_M`` = 1.5 m with a one sigma of 0.25 m (adults hold a phone
   at chest to eye height, 1.2-1.7 m; the simulated phone is at 1.4 m).  The ground is the
   RANSAC plane of the sparse points below the cameras whose normal is within 40 degrees of the
   up the up priors give, and within a street's slope (15 degrees) plus three sigmas of those
   priors (``ground_plane``: with Mapillary accelerometer vectors, 24 degrees; the real
   Berlin set's steps, tilted 39 degrees, had set its three cameras 13.7-23.4 "heights"
   above them and the model 20x too small), and only where the cameras' heights above it
   agree to ``HANDHELD_HEIGHT_SPREAD_REL`` (std / median 0.2; the Berlin steps at 22 degrees:
   9.4-18.1, 0.26).  This uses geometry the geotags do not: the SfM
   model itself and a physical prior, good to ~17 % where the geotags are not good to 30 %.
   It is a Bayesian fit: the rule is a log-normal prior on s (sigma 0.25 / 1.5 in log s) added
   to the same likelihood, so the geotags still nudge the scale by what little they know, and
   the rotation and translation are fitted at that scale with a covariance that carries it.
   On the sets above: median 1.085x (independent) and 1.073x (stuck), all within 1.5x (the
   1.5 m rule against the rendered 1.4 m is 1.071x).
   It assumes hand-held photos of a scene whose ground is in view; a drone's or a tripod's
   height is not 1.5 m (their tracks are normally long enough for the scale to be observable);
2. where no ground plane is found: the scale of a RANSAC Sim3 of the centres to the positions
   (pycolmap's ``estimate_sim3d_robust``, the LO-RANSAC behind
   ``align_reconstruction_to_locations``; max error 2x the median horizontal sigma), the
   baseline COLMAP users get, held fixed; the reported sigma is the fit's own (at least
   0.3: it rests on the same geotags);
3. if that fails too the fit's scale stays, still flagged unobservable.

What would make it observable: a phone sensor log recorded with the photos (its IMU ties the
photos' relative positions), photos taken further apart (an RMS spread about their centre of
~3.3 sigma_p / sqrt(n) or more), or ground control points.

The cameras' own uncertainty
----------------------------
A georeferenced camera's sigma (cameras.geojson, :func:`pipeline.stages.products.camera_sigma`)
is the fit's predictive covariance at it (:meth:`Similarity.predicted_cov`), times the
variance factor, plus the error the geotags share.  Independent geotags average down as
sigma / sqrt(n), but geotags that repeat one stale fix, or read a receiver's slowly varying
error every few seconds, do not.  They show it by agreeing with one another far better than
their stated accuracy (:func:`pipeline.stages.position_noise.shared_position_error`,
report.json ``position_shared_error_m``), and the part they share is then added to every
camera.

Ground control points
---------------------
Surveyed points marked in the photos add whitened rows (3 per point) after the others; see
:mod:`pipeline.stages.control_fit`.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from fusion_core.rotation import exp_so3
from pipeline.stages.control_fit import ControlTargets, camera_height_offset, control_report
from pipeline.stages.ground import GROUND_MAX_SLOPE_DEG, GROUND_MAX_TILT_DEG, ground_plane
from pipeline.stages.position_noise import shared_position_error

#: the scale's relative one sigma beyond which the position priors are taken not to fix it
SCALE_UNOBSERVABLE_SIGMA_REL = 0.3
#: the least likelihood-ratio (chi-square units) of the fitted scale against s -> 0 (every
#: camera shrunk onto one point) for the scale to count as observed; 1 / 0.3^2
SCALE_MIN_EVIDENCE_CHI2 = 1.0 / SCALE_UNOBSERVABLE_SIGMA_REL**2
#: the rule for an unobservable scale: a hand-held photo's camera height above the ground
HANDHELD_CAMERA_HEIGHT_M = 1.5
HANDHELD_CAMERA_HEIGHT_SIGMA_M = 0.25
#: ... and the cameras' heights above that ground agree to this share (std / median): one
#: hand on one street varies by ~0.1 m; a plane the cameras approach (steps ahead) is no ground
#: under them
HANDHELD_HEIGHT_SPREAD_REL = 0.2
#: assumed geotag sigmas (no accuracy tag) may be narrowed by the fit's scatter down to this
#: variance factor, given this many cameras at least
MIN_ASSUMED_VARIANCE_FACTOR = 0.01
MIN_CAMERAS_TO_NARROW = 8
#: E[chi^2_1] median: a robust variance factor is median(r^2) / this
_CHI2_1_MEDIAN = 0.4549364231195724


class ScaleRule(enum.StrEnum):
    """What set the similarity's scale (report.json's ``scale_method`` starts with the value;
    the ground plane and RANSAC rules add their details)."""

    FIT = "fit to the camera positions"
    GROUND_HEIGHT = "the cameras' height above the SfM ground plane"
    RANSAC_SIM3 = "the RANSAC Sim3 of the cameras to their position priors"
    NONE = "none applies (no ground plane, no RANSAC Sim3): the fit's scale is kept"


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
    #: (n,) azimuth (clockwise from true north) of the camera-frame axis heading_axis_cam (n, 3)
    #: (a drone gimbal's yaw), NaN where unknown, and its one sigma
    heading_rad: NDArray[np.float64] | None = None
    heading_sigma_rad: NDArray[np.float64] | None = None
    heading_axis_cam: NDArray[np.float64] | None = None
    #: (n,) heights relative to one another up to one unknown common offset (a drone's
    #: barometric altitude above its take-off point), NaN where unknown, and their one sigma
    rel_height_m: NDArray[np.float64] | None = None
    rel_height_sigma_m: NDArray[np.float64] | None = None
    #: (n, 3) the share of each position prior's information that is its own, in (0, 1]:
    #: positions read off one smoothed track share their errors with their neighbours (see
    #: :func:`pipeline.stages.priors.track_information_share`); None: every prior independent
    pos_info_share: NDArray[np.float64] | None = None
    #: every position prior's sigma is an assumed default (geotags that state no accuracy, as
    #: DJI's do not): the positions' scatter about the fit may then narrow the scale's sigma
    #: as well as widen it
    pos_sigma_assumed: bool = False


@dataclass
class Similarity:
    scale: float
    R: NDArray[np.float64]  # enu_from_sfm rotation
    t: NDArray[np.float64]
    report: dict = field(default_factory=dict)
    #: covariance of (log scale, rotation vector in ENU, translation), Gauss-Newton
    cov: NDArray[np.float64] | None = None
    #: what the caller should tell the user (an unobservable scale and the rule that set it)
    warnings: list[str] = field(default_factory=list)
    scale_rule: ScaleRule = ScaleRule.FIT  # what set the scale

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


def _robust_loss(kind: str, n_quadratic: int) -> Callable[[NDArray[np.float64]],
                                                          NDArray[np.float64]]:
    """scipy's ``loss`` (f_scale 1) as a callable whose last ``n_quadratic`` residuals stay
    quadratic (a prior on the scale is not to be outvoted like a wrong geotag)."""
    def rho(z: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.empty((3, z.size))
        if kind == "linear":
            out[0], out[1], out[2] = z, 1.0, 0.0
        elif kind == "soft_l1":
            q = 1.0 + z
            out[0], out[1], out[2] = 2.0 * (np.sqrt(q) - 1.0), q**-0.5, -0.5 * q**-1.5
        elif kind == "huber":
            big = z > 1.0
            zs = np.where(big, z, 1.0)
            out[0] = np.where(big, 2.0 * np.sqrt(zs) - 1.0, z)
            out[1] = np.where(big, zs**-0.5, 1.0)
            out[2] = np.where(big, -0.5 * zs**-1.5, 0.0)
        elif kind == "cauchy":
            out[0], out[1], out[2] = np.log1p(z), 1.0 / (1.0 + z), -1.0 / (1.0 + z) ** 2
        elif kind == "arctan":
            out[0], out[1], out[2] = np.arctan(z), 1.0 / (1.0 + z**2), \
                -2.0 * z / (1.0 + z**2) ** 2
        else:
            raise ValueError(f"unknown loss {kind!r}")
        if n_quadratic:
            out[0, -n_quadratic:] = z[-n_quadratic:]
            out[1, -n_quadratic:] = 1.0
            out[2, -n_quadratic:] = 0.0
        return out
    return rho


def _ransac_scale(c: NDArray[np.float64], p: NDArray[np.float64],
                  max_error_m: float) -> float | None:
    """The scale of pycolmap's LO-RANSAC Sim3 of the centres to the positions (None if it
    finds none)."""
    try:
        # heavy (the COLMAP library, ~0.3 s): loaded only when a scale rule needs it
        import pycolmap
    except ImportError:  # pragma: no cover - pycolmap is a dependency
        return None
    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error_m)
    opts.random_seed = 0
    found: Any = pycolmap.estimate_sim3d_robust(np.ascontiguousarray(c, dtype=float),
                                                np.ascontiguousarray(p, dtype=float), opts)
    if not found:
        return None
    # 4.2 returns {"tgt_from_src": Sim3d, "num_inliers", "inlier_mask"} (its stub: a Sim3d)
    sim = found["tgt_from_src"] if isinstance(found, dict) else found
    s = float(sim.scale)
    return s if np.isfinite(s) and s > 0 else None


def estimate_similarity(centres: NDArray[np.float64], world_from_camera: NDArray[np.float64],
                        priors: CameraPriors, loss: str = "soft_l1",
                        points: NDArray[np.float64] | None = None,
                        control: ControlTargets | None = None) -> Similarity:
    """The robust fit described in the module docstring; ``points`` (the sparse cloud, SfM
    frame) lets an unobservable scale be set by the cameras' height above the ground;
    ``control`` (ground control points) adds their rows to the fit."""
    ctl = control if control is not None and len(control.ids) else None
    have_p = np.all(np.isfinite(priors.pos_enu_m), axis=1)
    have_u = np.all(np.isfinite(priors.up_cam), axis=1)
    from_control = bool(ctl is not None and ctl.spans_plane)
    if have_p.sum() < 2 and not from_control:
        raise ValueError("georeferencing needs at least two camera positions (geotags or a "
                         "fused trajectory) or three ground control points not on a line")
    up_sfm = np.einsum("nij,nj->ni", world_from_camera, np.nan_to_num(priors.up_cam))
    c, p = centres[have_p], priors.pos_enu_m[have_p]
    if have_p.sum() >= 3:
        spread = np.linalg.svd(c - c.mean(0), compute_uv=False)
        collinear = bool(spread[1] < 1e-3 * max(spread[0], 1e-12))
    else:
        collinear = True
    if from_control:  # three control points or more, not on a line: they set the start
        s0, R0, t0 = umeyama(ctl.xyz_sfm, ctl.enu_m)  # type: ignore[union-attr]
    elif not collinear:
        s0, R0, t0 = umeyama(c, p) if ctl is None else umeyama(np.vstack([c, ctl.xyz_sfm]),
                                                               np.vstack([p, ctl.enu_m]))
    else:
        s0 = float(np.linalg.norm(p[-1] - p[0])) / max(float(np.linalg.norm(c[-1] - c[0])),
                                                       1e-12)
        R0 = np.eye(3)
        t0 = p.mean(0) - s0 * c.mean(0)
    if have_u.any() and not from_control:
        # level the start: the mean up (rotated) should be +z
        mean_up = (R0 @ up_sfm[have_u].T).T.mean(0)
        if np.linalg.norm(mean_up) > 1e-6:
            L = _rotation_between(mean_up, np.array([0.0, 0.0, 1.0]))
            R0 = L @ R0
            t0 = p.mean(0) - s0 * R0 @ c.mean(0)
    sig_p = priors.pos_sigma_m[have_p]
    ups = up_sfm[have_u]
    sig_u = priors.up_sigma_rad[have_u]
    anchors = c if len(c) >= 2 else ctl.xyz_sfm  # type: ignore[union-attr]
    scale_c = float(np.linalg.norm(anchors - anchors.mean(0), axis=1).mean()) or 1.0

    def unpack(x: NDArray[np.float64]) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
        return s0 * np.exp(x[0]), exp_so3(x[1:4]) @ R0, t0 + x[4:7]

    have_c = (np.isfinite(priors.compass_rad) if priors.compass_rad is not None
              else np.zeros(len(centres), dtype=bool))
    view_sfm = world_from_camera[have_c][:, :, 2]  # camera z (viewing direction), SfM frame
    az = priors.compass_rad[have_c] if priors.compass_rad is not None else np.zeros(0)
    sig_c = (priors.compass_sigma_rad[have_c] if priors.compass_sigma_rad is not None
             else np.zeros(0))
    have_h = (np.isfinite(priors.heading_rad) if priors.heading_rad is not None
              and priors.heading_axis_cam is not None and priors.heading_sigma_rad is not None
              else np.zeros(len(centres), dtype=bool))
    head_sfm = (np.einsum("nij,nj->ni", world_from_camera[have_h],
                          priors.heading_axis_cam[have_h])
                if priors.heading_axis_cam is not None else np.zeros((0, 3)))
    hd = priors.heading_rad[have_h] if priors.heading_rad is not None else np.zeros(0)
    sig_h = (priors.heading_sigma_rad[have_h] if priors.heading_sigma_rad is not None
             else np.zeros(0))
    have_r = (np.isfinite(priors.rel_height_m) if priors.rel_height_m is not None
              and priors.rel_height_sigma_m is not None
              else np.zeros(len(centres), dtype=bool))
    if have_r.sum() < 2:  # one relative height says nothing
        have_r[:] = False
    c_r = centres[have_r]
    rel = priors.rel_height_m[have_r] if priors.rel_height_m is not None else np.zeros(0)
    sig_r = (priors.rel_height_sigma_m[have_r] if priors.rel_height_sigma_m is not None
             else np.zeros(0))
    w_r = 1.0 / sig_r**2 if rel.size else np.zeros(0)
    # the control points' whitening, at the start's scale and rotation, then at the fit's
    ctl_w = [ctl.whitening(s0, R0)] if ctl is not None else []
    n_ctl = 3 * len(ctl.ids) if ctl is not None else 0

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
        if hd.size:  # the same for the heading axes
            d = head_sfm @ R.T
            err = np.angle(np.exp(1j * (np.arctan2(d[:, 0], d[:, 1]) - hd)))
            parts.append(err * np.hypot(d[:, 0], d[:, 1]) / sig_h)
        if rel.size:  # the common offset profiled out: its weighted least-squares value
            d = (s * c_r @ R[2]) + t[2] - rel
            parts.append((d - float(w_r @ d) / float(w_r.sum())) / sig_r)
        if ctl is not None:  # last, so that the other blocks' row indices stay as they are
            e = s * ctl.xyz_sfm @ R.T + t - ctl.enu_m
            parts.append(np.einsum("mij,mj->mi", ctl_w[0], e).ravel())
        return np.concatenate(parts)

    x_scale = np.r_[0.01, [0.01] * 3, [scale_c] * 3]
    x0 = np.zeros(7)
    sol = least_squares(resid, x0, loss=loss, f_scale=1.0, x_scale=x_scale)
    s, R, t = unpack(sol.x)
    if ctl is not None:  # again with the control points weighted at the fitted scale
        ctl_w[0] = ctl.whitening(s, R)
        sol = least_squares(resid, sol.x, loss=loss, f_scale=1.0, x_scale=x_scale)
        s, R, t = unpack(sol.x)
    npos = 3 * int(have_p.sum())
    # correlated position priors (one smoothed track) carry less than their count: their
    # rows' information is their own share (the fit itself is unchanged)
    share = (np.clip(priors.pos_info_share[have_p], 1e-6, 1.0).ravel()
             if priors.pos_info_share is not None else np.ones(npos))

    # --- is the scale observed?  Its sigma and the likelihood ratio against the collapse
    r_pos = sol.fun[:npos]
    vf = float(np.median(r_pos**2)) / _CHI2_1_MEDIAN if npos else 1.0
    # a stated accuracy is the floor (a phone's own claim); an assumed one is only a start
    vf = max(MIN_ASSUMED_VARIANCE_FACTOR, vf) if priors.pos_sigma_assumed \
        and have_p.sum() >= MIN_CAMERAS_TO_NARROW else max(1.0, vf)
    # the control points' own variance factor (from three points on; never below 1): the
    # covariance is scaled by the positions' vf below, so their rows are weighted vf / vf_ctl
    vf_ctl = max(1.0, float(np.mean(sol.fun[-n_ctl:] ** 2))) if n_ctl >= 9 else 1.0
    row_w = np.r_[np.sqrt(share), np.ones(len(sol.fun) - npos - n_ctl),
                  np.full(n_ctl, np.sqrt(vf / vf_ctl))]
    cov = _covariance(sol.jac * row_w[:, None])
    sigma_rel_fit = float(np.sqrt(max(cov[0, 0], 0.0)) * np.sqrt(vf)) if cov is not None \
        else float("inf")
    u_collapse = float(np.log(1e-6))  # s = 1e-6 s0: every camera on one point

    def resid_collapse(y: NDArray[np.float64]) -> NDArray[np.float64]:
        return resid(np.r_[u_collapse, y])

    # (only its cost matters, to ~1e-3: without a compass its yaw is free, a flat valley)
    sol0 = least_squares(resid_collapse, sol.x[1:], loss=loss, f_scale=1.0,
                         x_scale=x_scale[1:], ftol=1e-6, max_nfev=100)
    # (the positions' evidence counted once: divided by their information's redundancy)
    evidence = 2.0 * float(sol0.cost - sol.cost) / vf * (float(share.mean()) if npos else 1.0)
    observable = bool(sigma_rel_fit <= SCALE_UNOBSERVABLE_SIGMA_REL
                      and evidence >= SCALE_MIN_EVIDENCE_CHI2)
    scale_report: dict = {
        "scale_observable": observable, "scale_method": ScaleRule.FIT.value,
        "scale_fit": float(s), "scale_fit_sigma_rel": sigma_rel_fit,
        "scale_evidence_chi2": round(evidence, 3), "position_variance_factor": round(vf, 4),
    }
    warnings: list[str] = []
    sigma_rel = sigma_rel_fit
    scale_rule = ScaleRule.FIT
    if ctl is not None and cov is not None and observable:
        cov = cov * vf  # (the control rows were weighted for this: every row at its own vf)
    if not observable:
        # level from the up priors alone (the collapsed fit: positions pull on no rotation)
        R_level = unpack(np.r_[u_collapse, sol0.x])[1] if have_u.any() else R
        rule: tuple[float, float | None, str, ScaleRule] | None = None
        scale_rule = ScaleRule.NONE
        if points is not None and len(points):
            # the ground's tilt against the up the priors give: a street's slope and three
            # sigmas of those priors (the orientation flag's 45 degrees: the 40-degree cap)
            tilt = min(GROUND_MAX_TILT_DEG, GROUND_MAX_SLOPE_DEG + 3.0 * float(
                np.degrees(np.median(sig_u)))) if sig_u.size else GROUND_MAX_TILT_DEG
            g = ground_plane(np.asarray(points, dtype=float), c, R_level.T[:, 2], tilt)
            if g is not None:
                normal, on_plane, count = g
                h = (c - on_plane) @ normal
                h_med = float(np.median(h))
                spread_rel = float(np.std(h)) / h_med if h_med > 0 else float("inf")
                scale_report["ground_height_spread_rel"] = round(spread_rel, 3)
                if h_med > 0 and np.mean(h > 0) >= 0.9 and \
                        spread_rel <= HANDHELD_HEIGHT_SPREAD_REL:
                    s_rule = HANDHELD_CAMERA_HEIGHT_M / h_med
                    rule = (s_rule, HANDHELD_CAMERA_HEIGHT_SIGMA_M / HANDHELD_CAMERA_HEIGHT_M,
                            f"{ScaleRule.GROUND_HEIGHT.value} ({count} points) "
                            f"taken as a hand-held {HANDHELD_CAMERA_HEIGHT_M:g} m",
                            ScaleRule.GROUND_HEIGHT)
                    scale_report["ground_plane_points"] = count
        if rule is None:
            sh = float(np.median(sig_p[:, :2]))
            s_ransac = _ransac_scale(c, p, 2.0 * sh)
            if s_ransac is not None:
                rule = (s_ransac, None, f"{ScaleRule.RANSAC_SIM3.value} "
                                        f"(pycolmap, max error {2.0 * sh:.1f} m)",
                        ScaleRule.RANSAC_SIM3)
        if rule is not None:
            s_rule, sig_rule, why, scale_rule = rule
            u_rule = float(np.log(s_rule / s0))
            # a Bayesian fit: the rule as a log-normal prior on s (held fixed for RANSAC)
            sig_fit = sig_rule if sig_rule is not None else 1e-6

            def resid_prior(x: NDArray[np.float64]) -> NDArray[np.float64]:
                return np.r_[resid(x), (x[0] - u_rule) / sig_fit]

            sol = least_squares(resid_prior, np.r_[u_rule, sol.x[1:]],
                                loss=_robust_loss(loss, 1), x_scale=x_scale)
            s, R, t = unpack(sol.x)
            jw = sol.jac * np.r_[row_w, 1.0][:, None]
            info = jw.T @ jw
            info[0, 0] -= 1.0 / sig_fit**2  # the data's information, then the stated prior's
            sig_q = sig_rule if sig_rule is not None else max(sigma_rel_fit,
                                                              SCALE_UNOBSERVABLE_SIGMA_REL)
            info[0, 0] += 1.0 / sig_q**2
            cov = _covariance(info, information=True)
            sigma_rel = float(np.sqrt(cov[0, 0])) if cov is not None else sig_q
            scale_report.update(scale_method=why, scale_rule=float(s_rule))
        else:
            why = ScaleRule.NONE.value
            scale_report["scale_method"] = why
        c_enu = s * c @ R.T
        span = float(np.max(np.linalg.norm(c_enu[:, None] - c_enu[None], axis=2)))
        scale_report["camera_span_m"] = round(span, 3)
        why_not = (f"scale sigma {sigma_rel_fit:.0%}" if sigma_rel_fit
                   > SCALE_UNOBSERVABLE_SIGMA_REL else
                   f"the fitted scale explains them only chi^2 {evidence:.1f} better than "
                   "shrinking every camera onto one point")
        warnings.append(
            f"the scale is not observable from the camera positions: their priors scatter "
            f"{float(np.median(sig_p[:, :2])):.1f} m (one sigma) while the cameras span "
            f"{span:.1f} m ({why_not}, fitted scale {scale_report['scale_fit']:.4g}); "
            + (f"the scale is set from {why}" if scale_rule is not ScaleRule.NONE else
               "no rule could set it (no ground plane under the cameras, no RANSAC Sim3), "
               "so the fit's scale is kept")
            + f" (scale {s:.4g}, {sigma_rel:.0%} one sigma). "
            # positions read off a fused track come from a log already: it cannot be the advice
            + ("Photos taken further apart along the log's track" if priors.pos_info_share
               is not None else "A phone sensor log recorded with the photos, photos taken "
               "further apart")
            + ", or ground control points (gcp_list.txt in the project folder, or run --gcp "
            "FILE) would fix it")
    # the rotation's sigma from the Jacobian (Gauss-Newton)
    if cov is not None:
        rot_sigma_deg = np.degrees(np.sqrt(np.clip(np.diag(cov)[1:4], 0, None))).tolist()
    else:
        rot_sigma_deg = [float("inf")] * 3
    r = resid(sol.x)
    pos_res = (s * c @ R.T + t - p)
    i_hd = npos + 2 * len(ups) + len(az)  # where the headings' residuals start
    i_rel = i_hd + len(hd)  # ... and the relative heights'
    report = {
        "cameras_with_position": int(have_p.sum()),
        "cameras_with_up": int(have_u.sum()),
        "cameras_with_compass": int(have_c.sum()),
        "cameras_with_heading": int(have_h.sum()),
        "scale": s, "scale_sigma_rel": sigma_rel,
        **scale_report,
        "rotation_sigma_deg": rot_sigma_deg,
        "position_residual_rms_m": float(np.sqrt(np.mean(np.sum(pos_res**2, axis=1))))
        if len(pos_res) else None,
        "up_residual_rms_deg": float(np.degrees(np.sqrt(np.mean(
            (r[npos:npos + 2 * len(ups)] * np.repeat(sig_u, 2)) ** 2)))) if ups.size else None,
        "compass_residual_rms_deg": float(np.degrees(np.sqrt(np.mean(
            (r[npos + 2 * len(ups):npos + 2 * len(ups) + len(az)] * sig_c) ** 2))))
        if az.size else None,
        "heading_residual_rms_deg": float(np.degrees(np.sqrt(np.mean(
            (r[i_hd:i_rel] * sig_h) ** 2)))) if hd.size else None,
        "collinear_track": bool(collinear),
        "loss": loss,
    }
    if rel.size:  # (only then: the reports of photos without relative heights are unchanged)
        report["cameras_with_relative_height"] = int(have_r.sum())
        report["relative_height_residual_rms_m"] = float(np.sqrt(np.mean(
            (r[i_rel:i_rel + len(rel)] * sig_r) ** 2)))
    if ctl is not None:
        report["control"] = control_report(ctl, s, R, t, vf_ctl, warnings)
        report["control"].update(camera_height_offset(pos_res, sig_p, vf, warnings))
    if ctl is None and priors.pos_info_share is None and not priors.pos_sigma_assumed:
        # (a fused track's correlation is counted by pos_info_share instead)
        report["position_shared_error_m"] = np.sqrt(shared_position_error(
            r_pos.reshape(-1, 3), sig_p)).round(4).tolist()
    return Similarity(float(s), R, t, report, cov, warnings, scale_rule)


def _covariance(m: NDArray[np.float64], information: bool = False) -> NDArray[np.float64] | None:
    """inv(J^T J) from a Jacobian (or inv of an information matrix); None if singular."""
    try:
        return np.asarray(np.linalg.inv(m if information else m.T @ m), dtype=np.float64)
    except np.linalg.LinAlgError:
        return None
