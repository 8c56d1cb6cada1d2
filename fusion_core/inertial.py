"""Joint inertial smoothing of a rigid-body chain: motion, IMU biases and a heading mixture.

This is the default engine of :func:`pipeline.stages.fuse.fuse_local` when the log has an
accelerometer
and a gyroscope.  Every rigid body k holds the joint state

    x_k = (p_k, v_k, R_k, ba_k, bg_k)      position, velocity (ENU), world_from_device,
                                          accelerometer and gyroscope bias (device frame)

and neighbouring rigid bodies are tied by the IMU samples between them, preintegrated once in
the device frame at t_k (Forster et al. 2017's on-manifold preintegration, our own code):

    R_k+1 = R_k dR(bg)                    (errata 3: rotations integrated on SO(3))
    v_k+1 = v_k + g_w dt + R_k dv(ba, bg) (errata 2: a = R f + g_w, g_w = (0, 0, -9.81))
    p_k+1 = p_k + v_k dt + g_w dt^2 / 2 + R_k dp(ba, bg)
    b_k+1 = b_k + random walk             (phone MEMS drift; calibration.toml is the prior mean)

with the bias dependence of dR, dv, dp taken to first order (their Jacobians are integrated
with them) and the samples' white noise propagated into a 9x9 covariance.  The accelerometer
thereby constrains the tilt at every rigid body (its force must match the motion and gravity),
whatever the heading; the gyro biases are corrected by every message that reaches the
orientation.

Messages and where they are mixtures (paper eq. 5):

* **GNSS fixes** are mixtures, a Gaussian and a uniform part over the fixes' bounding box,
  ``(1 - eps) N(z | p, S) + eps / V``, judged as one 3-D event.  The product with the Gaussian
  chain message is a two-kernel mixture whose weights are computed in the log domain (a
  60-sigma fix with eps = 0 gives log weights near -1800, not an underflow to 0/0); it is
  projected back onto one Gaussian by moment matching (the belief's mean and covariance are
  kept exactly, as in probabilistic data association).  In the smoothing passes the weights are
  the posterior inlier probabilities given the whole log (an EM step): a fix is then a Gaussian
  with its variance divided by its weight, and a fix whose weight falls below 1/2 counts as
  rejected.
* **The heading** is a mixture on the circle.  The belief over the initial heading is carried
  as ``n_headings`` kernels spread evenly around the circle, each propagated through the whole
  chain by its own forward pass; a kernel's weight is its log evidence (the product of every
  message along the chain), so while the data are ambiguous (a phone at rest, a straight drive
  at constant speed) the kernels keep equal weights and the heading stays unresolved, and once a
  turn, a compass or the photos resolve it one mode takes all the weight.  Heading constant
  nodes (compass, phone orientation stream, SfM cameras) are mixtures with a uniform part on
  the circle, like the fixes.  Each node's errors are taken as independent; a compass's are
  not (a field that rides with the phone turns every reading alike), so the pipeline measures
  the compass's offset against a fusion without it and hands this engine corrected, widened
  nodes (``pipeline.stages.compass_check``).
* **Motion between rigid bodies** (preintegrated IMU), zero-velocity updates and the bias
  random walk are Gaussian: their noise is white sensor noise, unimodal by physics; within one
  heading mode the local linearisation is accurate to second order in the angle errors
  (a few degrees once a mode is chosen).

The chain is solved by forward filtering and backward (Rauch-Tung-Striebel) smoothing of the
15-dimensional error state ``(dp, dv, dtheta, dba, dbg)`` (dtheta a world-frame rotation
vector, R = Exp(dtheta) R_nominal), then Gauss-Newton passes that relinearise the chain about
the smoothed trajectory; on a linear-Gaussian chain one pass equals the dense least-squares
solution (tested).  The smoothed covariances are the beliefs' one-sigmas; the heading sigma
comes from the chosen mode (or from the mixture's circular spread while unresolved).

After the solve every accepted fix is checked against the track: when the track leaves the
fixes beyond what its sigmas allow, or more than ``max_rejected_share`` of the fixes are
rejected, the forward pass is re-initialised from the GNSS with widened uncertainty and the
chain solved again; if it still fails the result says so (``status``): ``diverged`` when
the accepted fixes' residuals are too large, ``many fixes rejected`` when they agree and only
the rejected share is over the bound (true outliers, or a stretch the track does not follow).
"""

from __future__ import annotations

import enum
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from fusion_core.mixture import BoundedGMM
from fusion_core.reduce import reduce_runnalls
from fusion_core.rotation import G, heading_of, rz, tilt_from_up, wrap_angle

#: the preintegrated covariance is propagated over steps of at least this (s)
COV_STEP_S = 0.02
#: error-state layout
IP, IV, IT, IBA, IBG = 0, 3, 6, 9, 12
NX = 15
LOG_2PI = math.log(2.0 * math.pi)


class InertialStatus(enum.Enum):
    """How the inertial solve ended (an expected outcome, not an error)."""

    OK = "ok"
    RECOVERED = "recovered after re-initialising from the GNSS"
    DIVERGED = "diverged: the track leaves the GNSS fixes beyond their sigma"
    #: the track agrees with the fixes it accepted, but more than ``max_rejected_share`` of
    #: them were rejected: outliers, or a stretch the track does not follow
    MANY_REJECTED = "many fixes rejected: the track agrees with the rest"


@dataclass
class InertialOptions:
    """Noise models and solver settings of the inertial engine."""

    rate_hz: float = 10.0  # rigid bodies per second (plus one at every fix and heading node)
    accel_sigma_m_s2: float = 0.03  # accelerometer white noise per sample (paper Table 1)
    gyro_sigma_rad_s: float = float(np.deg2rad(0.055))  # gyroscope white noise per sample
    accel_bias_sigma_m_s2: float = 0.1  # prior one-sigma of the residual accelerometer bias
    gyro_bias_sigma_rad_s: float = float(np.deg2rad(0.3))  # prior one-sigma, gyro bias
    accel_bias_rw: float = 0.002  # accelerometer bias random walk, m/s^2 per sqrt(s)
    gyro_bias_rw: float = 2e-5  # gyro bias random walk, rad/s per sqrt(s)
    gnss_outlier_prob: float = 0.05  # prior share of wrong fixes (the uniform part)
    heading_outlier_prob: float = 0.05  # prior share of wrong heading constant nodes
    n_headings: int = 12  # kernels of the initial heading mixture (evenly on the circle)
    tilt_sigma_rad: float = float(np.deg2rad(10.0))  # initial tilt one-sigma (from |f| mean)
    velocity_sigma_m_s: float = 2.0  # initial velocity one-sigma about the GNSS track's slope
    iterations: int = 10  # at most this many Gauss-Newton passes after the first smoothing
    #                       (they stop once no position moves by gn_tolerance_m)
    gn_tolerance_m: float = 1e-3  # a Gauss-Newton pass moving no position more has converged
    smoothing_heading_sigma_rad: float = float(np.deg2rad(180.0))  # the chosen heading kernel's
    #                                    prior sigma in the smoothing passes
    max_imu_gap_s: float = 0.2  # longer steps between IMU samples count as gaps
    gap_accel_psd: float = 4.0  # (m/s^2)^2 s: the motion's freedom inside an IMU gap
    gap_gyro_psd: float = 0.25  # (rad/s)^2 s: the orientation's freedom inside a gyro gap
    max_rejected_share: float = 0.10  # more rejected fixes than this counts as divergence
    max_normalised_rms: float = 3.0  # RMS of accepted fixes' normalised residuals allowed
    reset_after_rejections: int = 4  # consecutive rejected fixes that re-initialise the pass
    heading_belief_k: int = 5  # kernels of the reported heading belief (K of eq. 5)
    threads: int = 2  # threads for the heading kernels' passes
    repreintegrate_accel_bias_m_s2: float = 0.2  # bias change that re-integrates the IMU
    repreintegrate_gyro_bias_rad_s: float = float(np.deg2rad(0.5))  # (first order below)
    refit_variance_factor: float = 1.2  # the fixes scatter this much more than stated: refit
    max_variance_factor: float = 3.0  # the largest scale applied to the fixes' sigmas


@dataclass
class ImuSamples:
    """Accelerometer and gyroscope samples (times in s, device frame)."""

    accel_t_s: NDArray[np.float64]
    f_m_s2: NDArray[np.float64]
    gyro_t_s: NDArray[np.float64]
    w_rad_s: NDArray[np.float64]


@dataclass
class InertialMeasurements:
    """Constant nodes of the chain, times in s.  Missing kinds are empty arrays."""

    fix_t_s: NDArray[np.float64]
    fix_enu_m: NDArray[np.float64]
    fix_sigma_m: NDArray[np.float64]
    vel_t_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    vel_enu_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    vel_sigma_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    #: gyro readings of a phone at rest: they measure the gyro bias (zero angular rate)
    gyro_rest_t_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    gyro_rest_rad_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    gyro_rest_sigma_rad_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    heading_t_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    heading_rad: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    heading_sigma_rad: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))


@dataclass
class HeadingMode:
    """One mode of the heading mixture at the end of the log."""

    heading_rad: float
    sigma_rad: float
    weight: float


@dataclass
class InertialResult:
    """The smoothed chain (times in s, world = ENU)."""

    t_s: NDArray[np.float64]
    enu_m: NDArray[np.float64]
    cov_enu_m2: NDArray[np.float64]  # (n, 3, 3) position covariance
    velocity_m_s: NDArray[np.float64]
    sigma_velocity_m_s: NDArray[np.float64]
    world_from_device: NDArray[np.float64]
    sigma_tilt_rad: NDArray[np.float64]  # (n, 2) about world east and north
    heading_sigma_rad: NDArray[np.float64]
    accel_bias_m_s2: NDArray[np.float64]  # (n, 3)
    gyro_bias_rad_s: NDArray[np.float64]
    sigma_accel_bias_m_s2: NDArray[np.float64]
    sigma_gyro_bias_rad_s: NDArray[np.float64]
    fix_node: NDArray[np.int64]  # rigid body of every fix (-1: outside the IMU's span)
    fix_weight: NDArray[np.float64]  # posterior inlier probability of every fix
    fix_normalised_residual: NDArray[np.float64]  # (n_fix, 3): (z - p) / sqrt(R + P)
    heading_modes: list[HeadingMode]
    heading_resolved: bool
    status: InertialStatus
    passes: int
    log_evidence: float
    messages: list[str] = field(default_factory=list)
    #: the variance factor applied to the fixes' stated sigmas (east, north, up)
    fix_sigma_scale: NDArray[np.float64] = field(default_factory=lambda: np.ones(3))
    #: the heading's belief at the end of the log: a bounded circular mixture of at most K
    #: kernels (the heading mixture's modes, reduced)
    heading_belief: BoundedGMM | None = None
    #: whether the last Gauss-Newton pass moved no position by more than gn_tolerance_m
    gn_converged: bool = True

    @property
    def sigma_enu_m(self) -> NDArray[np.float64]:
        return np.sqrt(np.diagonal(self.cov_enu_m2, axis1=1, axis2=2))

    @property
    def fix_rejected(self) -> NDArray[np.bool_]:
        return (self.fix_node >= 0) & (self.fix_weight < 0.5)


# ------------------------------------------------------------------------------- numba algebra
@njit(cache=True)
def _skew(w):
    K = np.zeros((3, 3))
    K[0, 1], K[0, 2], K[1, 2] = -w[2], w[1], -w[0]
    K[1, 0], K[2, 0], K[2, 1] = w[2], -w[1], w[0]
    return K


@njit(cache=True)
def _exp(w):
    th = math.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    K = _skew(w)
    if th < 1e-8:
        a, b = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    return np.eye(3) + a * K + b * (K @ K)


@njit(cache=True)
def _log(R):
    tr = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0, -1.0), 1.0)
    th = math.acos(tr)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return v * (0.5 + th * th / 12.0)
    if th > math.pi - 1e-6:
        # near pi: the axis from the symmetric part
        B = (R + R.T) / 2.0
        i = 0
        for j in range(1, 3):
            if B[j, j] > B[i, i]:
                i = j
        ax = B[:, i] + 0.0
        ax[i] = math.sqrt(max((B[i, i] + 1.0) / 2.0, 0.0))
        for j in range(3):
            if j != i:
                ax[j] = B[j, i] / (2.0 * ax[i])
        return ax / math.sqrt(ax @ ax) * th
    return v * (th / (2.0 * math.sin(th)))


@njit(cache=True)
def _right_jacobian(w):
    th = math.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    K = _skew(w)
    if th < 1e-6:
        return np.eye(3) - 0.5 * K + (K @ K) / 6.0
    return (np.eye(3) - (1.0 - math.cos(th)) / (th * th) * K
            + (th - math.sin(th)) / (th ** 3) * (K @ K))


@njit(cache=True)
def _heading(R):
    """rho of R = Rz(rho) tilt_from_up(R^T e_z) (see :func:`fusion_core.rotation.heading_of`)."""
    u = R[2, :]
    n = math.sqrt(u @ u)
    u = u / n
    ax = np.array([u[1], -u[0], 0.0])  # u x e_z
    s = math.sqrt(ax @ ax)
    ang = math.atan2(s, u[2])
    if s > 1e-12:
        T = _exp(ax / s * ang)
    else:
        T = _exp(np.array([1.0, 0.0, 0.0]) * ang)
    M = R @ T.T
    return math.atan2(M[1, 0], M[0, 0])


@njit(cache=True)
def _wrap(a):
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


@njit(cache=True)
def _heading_jacobian(R):
    """d heading(Exp(d) R) / d d at d = 0 (central differences), and the heading."""
    h0 = _heading(R)
    J = np.zeros(3)
    eps = 1e-6
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        hp = _heading(_exp(d) @ R)
        d[i] = -eps
        hm = _heading(_exp(d) @ R)
        J[i] = _wrap(hp - hm) / (2.0 * eps)
    return h0, J


# ------------------------------------------------------------------------------ preintegration
@njit(cache=True)
def _preintegrate(seg, dt, a_mid, w_mid, gap, n_int, ba_ref, bg_ref, na, ng, qa_gap, qg_gap):
    """Integrate the IMU steps of every interval (device frame at the interval's start).

    seg[i]: the interval of step i; dt, a_mid, w_mid: step length and the specific force / rate
    at its midpoint; gap[i]: the step bridges an IMU gap.  ba_ref, bg_ref: (n_int, 3) biases
    the integration is linearised at.  na, ng: noise densities ((m/s^2)^2 s, (rad/s)^2 s).
    Returns dR, dv, dp, their bias Jacobians and the 9x9 covariance of (dphi, dv, dp)."""
    dR = np.empty((n_int, 3, 3))
    dv = np.zeros((n_int, 3))
    dp = np.zeros((n_int, 3))
    J = np.zeros((n_int, 5, 3, 3))  # dR/dbg, dv/dba, dv/dbg, dp/dba, dp/dbg
    S = np.zeros((n_int, 9, 9))
    for k in range(n_int):
        dR[k] = np.eye(3)
    eye = np.eye(3)
    # the covariance is propagated over macro steps of at least COV_STEP_S (the deltas and
    # Jacobians at every step): its transition over a macro step uses the rotation across it
    # and the mean force, which is exact to first order in the step
    m_h = 0.0
    m_R0 = np.eye(3)
    m_a = np.zeros(3)
    m_gap = False
    for i in range(seg.size):
        k = seg[i]
        h = dt[i]
        a = a_mid[i] - ba_ref[k]
        w = w_mid[i] - bg_ref[k]
        R = dR[k].copy()
        if m_h == 0.0:
            m_R0 = R
            m_a = np.zeros(3)
            m_gap = False
        m_h += h
        m_a += a * h
        m_gap = m_gap or gap[i]
        Ra = R @ a
        Rax = R @ _skew(a)
        inc = _exp(w * h)
        Jr = _right_jacobian(w * h)
        # bias Jacobians (old dR, old Jacobians)
        JRg = J[k, 0].copy()
        J[k, 3] += J[k, 1] * h - 0.5 * R * h * h
        J[k, 4] += J[k, 2] * h - 0.5 * (Rax @ JRg) * h * h
        J[k, 1] += -R * h
        J[k, 2] += -(Rax @ JRg) * h
        J[k, 0] = inc.T @ JRg - Jr * h
        # the deltas
        dp[k] += dv[k] * h + 0.5 * Ra * h * h
        dv[k] += Ra * h
        dR[k] = R @ inc
        last = i + 1 == seg.size or seg[i + 1] != k
        if m_h >= COV_STEP_S or last or gap[i]:
            # covariance of (dphi, dv, dp) over the macro step: A S A^T + noise; the noise
            # terms are isotropic (R R^T = I, Jr Jr^T = I to first order)
            H = m_h
            abar = m_a / H
            Minc = m_R0.T @ dR[k]
            Max = m_R0 @ _skew(abar)
            A = np.eye(9)
            A[0:3, 0:3] = Minc.T
            A[3:6, 0:3] = -Max * H
            A[6:9, 0:3] = -0.5 * Max * H * H
            A[6:9, 3:6] = eye * H
            Sk = A @ S[k] @ A.T
            qa = na
            qg = ng
            if m_gap:
                qa += qa_gap
                qg += qg_gap
            for j in range(3):
                Sk[j, j] += qg * H
                Sk[3 + j, 3 + j] += qa * H
                Sk[3 + j, 6 + j] += qa * H * H / 2.0
                Sk[6 + j, 3 + j] += qa * H * H / 2.0
                Sk[6 + j, 6 + j] += qa * H * H * H / 3.0
            S[k] = Sk
            m_h = 0.0
    return dR, dv, dp, J, S


@njit(cache=True)
def _transition(R0, p0, v0, ba0, bg0, dR, dv, dp, J, S, ba_ref, bg_ref, dt, qba, qbg):
    """The nominal next state and the error-state transition F and noise Q of one interval."""
    g = np.array([0.0, 0.0, -G])
    dba = ba0 - ba_ref
    dbg = bg0 - bg_ref
    dRc = dR @ _exp(J[0] @ dbg)
    dvc = dv + J[1] @ dba + J[2] @ dbg
    dpc = dp + J[3] @ dba + J[4] @ dbg
    R1 = R0 @ dRc
    v1 = v0 + g * dt + R0 @ dvc
    p1 = p0 + v0 * dt + 0.5 * g * dt * dt + R0 @ dpc
    F = np.eye(NX)
    F[IP:IP + 3, IV:IV + 3] = np.eye(3) * dt
    F[IP:IP + 3, IT:IT + 3] = -_skew(R0 @ dpc)
    F[IP:IP + 3, IBA:IBA + 3] = R0 @ J[3]
    F[IP:IP + 3, IBG:IBG + 3] = R0 @ J[4]
    F[IV:IV + 3, IT:IT + 3] = -_skew(R0 @ dvc)
    F[IV:IV + 3, IBA:IBA + 3] = R0 @ J[1]
    F[IV:IV + 3, IBG:IBG + 3] = R0 @ J[2]
    F[IT:IT + 3, IBG:IBG + 3] = R1 @ J[0]
    # noise: (dphi, dv, dp) in the device frame -> world
    G9 = np.zeros((NX, 9))
    G9[IT:IT + 3, 0:3] = R1
    G9[IV:IV + 3, 3:6] = R0
    G9[IP:IP + 3, 6:9] = R0
    Q = G9 @ S @ G9.T
    for i in range(3):
        Q[IBA + i, IBA + i] += qba * dt
        Q[IBG + i, IBG + i] += qbg * dt
    return R1, p1, v1, F, Q


@njit(cache=True)
def _sym(P):
    return 0.5 * (P + P.T)


@njit(cache=True)
def _logdet_inv3(S):
    """log det and inverse of a 3x3 SPD matrix (Cholesky)."""
    L = np.linalg.cholesky(S)
    ld = 2.0 * (math.log(L[0, 0]) + math.log(L[1, 1]) + math.log(L[2, 2]))
    return ld, np.linalg.inv(S)


class Trajectory(NamedTuple):
    """Rigid-body states: world_from_device R, position p (m), velocity v (m/s), accelerometer
    and gyro biases ba (m/s^2), bg (rad/s); one state (R (3, 3), ...) or n (R (n, 3, 3), ...)."""

    R: NDArray[np.float64]
    p: NDArray[np.float64]
    v: NDArray[np.float64]
    ba: NDArray[np.float64]
    bg: NDArray[np.float64]


class Motion(NamedTuple):
    """The intervals between rigid bodies: lengths dt (s), the IMU preintegrated about the
    biases ba_ref, bg_ref (dR, dv, dp, bias Jacobians J, noise S; see ``_preintegrate``) and
    the biases' random-walk densities qba, qbg."""

    dt: NDArray[np.float64]
    dR: NDArray[np.float64]
    dv: NDArray[np.float64]
    dp: NDArray[np.float64]
    J: NDArray[np.float64]
    S: NDArray[np.float64]
    ba_ref: NDArray[np.float64]
    bg_ref: NDArray[np.float64]
    qba: float
    qbg: float


class FixRows(NamedTuple):
    """GNSS fixes by rigid body (node sorted): ENU z (m), per-axis variance, outlier share eps,
    weight (used when not adaptive), and log_u the uniform part's log density."""

    node: NDArray[np.int64]
    z: NDArray[np.float64]
    var: NDArray[np.float64]
    eps: NDArray[np.float64]
    weight: NDArray[np.float64]
    log_u: float


class VectorRows(NamedTuple):
    """Direct measurements of a 3-vector of the state (velocity or gyro bias: ``offset`` IV or
    IBG) by rigid body: z and per-axis variance."""

    node: NDArray[np.int64]
    offset: NDArray[np.int64]
    z: NDArray[np.float64]
    var: NDArray[np.float64]


class HeadingRows(NamedTuple):
    """Heading constant nodes by rigid body: z (rad), variance, outlier share, weight."""

    node: NDArray[np.int64]
    z: NDArray[np.float64]
    var: NDArray[np.float64]
    eps: NDArray[np.float64]
    weight: NDArray[np.float64]


class PassMode(NamedTuple):
    """fixed: run about the given nominal (a Gauss-Newton step); adaptive: mixtures' weights
    computed in the pass; reset_after: rejected fixes in a row that re-initialise (0: never);
    store: keep what the backward pass needs and run it."""

    fixed: bool
    adaptive: bool
    reset_after: int
    store: bool


@njit(cache=True, nogil=True)
def _chain(start, P0, dx0, nominal, motion, fixes, vectors, headings, mode):
    """One forward pass (and, if ``store``, the backward RTS pass) over the chain, from the
    state ``start`` with error covariance P0 and error dx0.

    fixed = False: the nominal trajectory is built as the filter goes (each update is folded
    into it, so the error mean is 0 after every node: an error-state filter); fixed = True:
    the nominal trajectory (nomR, ...) is given and the filter runs on the linear error model
    about it (a Gauss-Newton step).  adaptive: fixes and headings are two-kernel mixtures
    whose posterior weights are computed here (log domain) and collapsed by moment matching;
    otherwise they are Gaussians with variance / given weight (fw, hw).
    Returns the smoothed nominal + error (or the filtered trajectory if not store), the
    covariances, the log evidence and the fixes' and headings' weights."""
    R0, p0, v0, ba0, bg0 = start
    nomR, nomp, nomv, nomba, nombg = nominal
    dt_int, dR, dv, dp, J, S, ba_ref, bg_ref, qba, qbg = motion
    fk, fz, fvar, feps, fw, log_u = fixes
    vk, voff, vz, vvar = vectors
    hk, hz, hvar, heps, hw = headings
    fixed, adaptive, reset_after, store = mode
    n = dt_int.size + 1
    outR = np.empty((n, 3, 3))
    outp = np.empty((n, 3))
    outv = np.empty((n, 3))
    outba = np.empty((n, 3))
    outbg = np.empty((n, 3))
    if store:
        Pp = np.empty((n, NX, NX))  # filtered
        Pm = np.empty((n, NX, NX))  # predicted
        Fs = np.empty((n, NX, NX))
        xp = np.zeros((n, NX))
        xm = np.zeros((n, NX))
    else:
        Pp = np.empty((1, NX, NX))
        Pm = np.empty((1, NX, NX))
        Fs = np.empty((1, NX, NX))
        xp = np.zeros((1, NX))
        xm = np.zeros((1, NX))
    wf = np.ones(fk.size)
    wh = np.ones(hk.size)
    # current nominal and error
    R, p, v, ba, bg = R0.copy(), p0.copy(), v0.copy(), ba0.copy(), bg0.copy()
    if fixed:
        R, p, v, ba, bg = nomR[0].copy(), nomp[0].copy(), nomv[0].copy(), nomba[0].copy(), \
            nombg[0].copy()
    x = dx0.copy()
    P = P0.copy()
    loglik = 0.0
    ifx, iv, ih = 0, 0, 0
    n_rej = 0
    for k in range(n):
        if k > 0:
            j = k - 1
            R1, p1, v1, F, Q = _transition(R, p, v, ba, bg, dR[j], dv[j], dp[j], J[j], S[j],
                                           ba_ref[j], bg_ref[j], dt_int[j], qba, qbg)
            P = _sym(F @ P @ F.T + Q)
            if fixed:
                # residual of the nominal against its own dynamics
                r = np.zeros(NX)
                r[IP:IP + 3] = p1 - nomp[k]
                r[IV:IV + 3] = v1 - nomv[k]
                r[IT:IT + 3] = _log(R1 @ nomR[k].T)
                r[IBA:IBA + 3] = ba - nomba[k]
                r[IBG:IBG + 3] = bg - nombg[k]
                x = F @ x + r
                R, p, v, ba, bg = nomR[k].copy(), nomp[k].copy(), nomv[k].copy(), \
                    nomba[k].copy(), nombg[k].copy()
            else:
                x = np.zeros(NX)
                R, p, v = R1, p1, v1
            if store:
                Fs[j] = F
        if store:
            Pm[k] = P
            xm[k] = x
        # ---- constant nodes of rigid body k
        while ifx < fk.size and fk[ifx] == k:
            e = fz[ifx] - (p + x[IP:IP + 3])
            Rm = np.diag(fvar[ifx])
            if not adaptive:
                Rm = Rm / max(fw[ifx], 1e-12)
            Sm = P[IP:IP + 3, IP:IP + 3] + Rm
            ld, Si = _logdet_inv3(Sm)
            d2 = e @ Si @ e
            lg = -0.5 * (d2 + ld + 3.0 * LOG_2PI)
            K = P[:, IP:IP + 3] @ Si
            dxu = K @ e
            if adaptive and feps[ifx] > 0.0:
                la = math.log(1.0 - feps[ifx]) + lg
                lb = math.log(feps[ifx]) + log_u
                m = max(la, lb)
                lt = m + math.log(math.exp(la - m) + math.exp(lb - m))
                w = math.exp(la - lt)
                loglik += lt
                Pu = P - K @ P[IP:IP + 3, :]
                P = _sym(w * Pu + (1.0 - w) * P + w * (1.0 - w) * np.outer(dxu, dxu))
                x = x + w * dxu
                wf[ifx] = w
                if w < 0.5:
                    n_rej += 1
                else:
                    n_rej = 0
                if reset_after > 0 and n_rej >= reset_after:
                    # the pass has left the fixes: re-initialise position and velocity from
                    # the GNSS, widened, keeping orientation and biases
                    for a in range(IP, IV + 3):
                        for b in range(NX):
                            P[a, b] = 0.0
                            P[b, a] = 0.0
                    for a in range(3):
                        x[IP + a] = e[a] + x[IP + a]
                        P[IP + a, IP + a] = fvar[ifx, a] + e[a] * e[a]
                        P[IV + a, IV + a] = 25.0
                    n_rej = 0
            else:
                loglik += lg
                P = _sym(P - K @ P[IP:IP + 3, :])
                x = x + dxu
            ifx += 1
        while iv < vk.size and vk[iv] == k:
            # a direct measurement of a 3-vector of the state: velocity or gyro bias
            o = voff[iv]
            nom = v if o == IV else bg
            e = vz[iv] - (nom + x[o:o + 3])
            Sm = P[o:o + 3, o:o + 3] + np.diag(vvar[iv])
            ld, Si = _logdet_inv3(Sm)
            loglik += -0.5 * (e @ Si @ e + ld + 3.0 * LOG_2PI)
            K = np.ascontiguousarray(P[:, o:o + 3]) @ Si
            x = x + K @ e
            P = _sym(P - K @ np.ascontiguousarray(P[o:o + 3, :]))
            iv += 1
        while ih < hk.size and hk[ih] == k:
            Rc = _exp(x[IT:IT + 3]) @ R
            h0, Hh = _heading_jacobian(Rc)
            e = _wrap(hz[ih] - h0)
            r = hvar[ih]
            if not adaptive:
                r = r / max(hw[ih], 1e-12)
            PH = P[:, IT:IT + 3] @ Hh
            s = Hh @ PH[IT:IT + 3] + r
            lg = -0.5 * (e * e / s + math.log(s) + LOG_2PI)
            K = PH / s
            dxu = K * e
            if adaptive and heps[ih] > 0.0:
                la = math.log(1.0 - heps[ih]) + lg
                lb = math.log(heps[ih]) - math.log(2.0 * math.pi)
                m = max(la, lb)
                lt = m + math.log(math.exp(la - m) + math.exp(lb - m))
                w = math.exp(la - lt)
                loglik += lt
                Pu = P - np.outer(K, PH)
                P = _sym(w * Pu + (1.0 - w) * P + w * (1.0 - w) * np.outer(dxu, dxu))
                x = x + w * dxu
                wh[ih] = w
            else:
                loglik += lg
                P = _sym(P - np.outer(K, PH))
                x = x + dxu
            ih += 1
        if store:
            Pp[k] = P
            xp[k] = x
        if not fixed:
            # fold the error into the nominal (error-state reset)
            R = _exp(x[IT:IT + 3]) @ R
            p = p + x[IP:IP + 3]
            v = v + x[IV:IV + 3]
            ba = ba + x[IBA:IBA + 3]
            bg = bg + x[IBG:IBG + 3]
            if store:
                # relative to the reset nominal the filtered error is 0 and the predicted one
                # is minus the update
                xm[k] = xm[k] - x
                xp[k] = 0.0
            x = np.zeros(NX)
        outR[k], outp[k], outv[k], outba[k], outbg[k] = R, p, v, ba, bg
        if fixed:
            outR[k], outp[k], outv[k], outba[k], outbg[k] = nomR[k], nomp[k], nomv[k], \
                nomba[k], nombg[k]
    Ps = np.empty((n if store else 1, NX, NX))
    if not store:
        return outR, outp, outv, outba, outbg, Ps, loglik, wf, wh
    # ---- backward (RTS) pass
    xs = np.empty((n, NX))
    xs[n - 1] = xp[n - 1]
    Ps[n - 1] = Pp[n - 1]
    for k in range(n - 2, -1, -1):
        Pmi = np.linalg.inv(Pm[k + 1])
        C = Pp[k] @ Fs[k].T @ Pmi
        xs[k] = xp[k] + C @ (xs[k + 1] - xm[k + 1])
        Ps[k] = _sym(Pp[k] + C @ (Ps[k + 1] - Pm[k + 1]) @ C.T)
    for k in range(n):
        outR[k] = _exp(xs[k, IT:IT + 3]) @ outR[k]
        outp[k] = outp[k] + xs[k, IP:IP + 3]
        outv[k] = outv[k] + xs[k, IV:IV + 3]
        outba[k] = outba[k] + xs[k, IBA:IBA + 3]
        outbg[k] = outbg[k] + xs[k, IBG:IBG + 3]
    return outR, outp, outv, outba, outbg, Ps, loglik, wf, wh


# ------------------------------------------------------------------------------------- driver
def node_times(imu: ImuSamples, meas: InertialMeasurements, rate_hz: float
               ) -> NDArray[np.float64]:
    """Rigid bodies: a regular grid over the IMU's span plus every fix and heading inside it."""
    lo = max(imu.accel_t_s[0], imu.gyro_t_s[0])
    hi = min(imu.accel_t_s[-1], imu.gyro_t_s[-1])
    n = max(int(math.floor((hi - lo) * rate_hz)), 1)
    grid = lo + np.arange(n + 1) / rate_hz
    grid = grid[grid <= hi]
    extra = np.concatenate([meas.fix_t_s, meas.heading_t_s, meas.vel_t_s,
                            meas.gyro_rest_t_s])
    extra = extra[(extra >= lo) & (extra <= hi)]
    t = np.unique(np.concatenate([grid, extra]))
    # merge nodes closer than 1 ms (a fix 0.4 ms from a grid point)
    keep = np.concatenate([[True], np.diff(t) > 1e-3])
    return t[keep]


def _attach(t_nodes: NDArray[np.float64], t: NDArray[np.float64], tol: float = 2e-3
            ) -> NDArray[np.int64]:
    """The rigid body at each time (within tol), -1 outside the chain."""
    i = np.clip(np.searchsorted(t_nodes, t), 1, t_nodes.size - 1)
    near = np.where(np.abs(t_nodes[i - 1] - t) <= np.abs(t_nodes[i] - t), i - 1, i)
    ok = np.abs(t_nodes[near] - t) <= tol
    return np.where(ok, near, -1).astype(np.int64)


def _imu_steps(imu: ImuSamples, t_nodes: NDArray[np.float64], max_gap_s: float):
    """The integration steps: the sorted union of both streams' times and the rigid bodies',
    each step using both signals interpolated at its midpoint."""
    lo, hi = t_nodes[0], t_nodes[-1]
    ta = imu.accel_t_s[(imu.accel_t_s > lo) & (imu.accel_t_s < hi)]
    tw = imu.gyro_t_s[(imu.gyro_t_s > lo) & (imu.gyro_t_s < hi)]
    st = np.unique(np.concatenate([ta, tw, t_nodes]))
    mid = 0.5 * (st[:-1] + st[1:])
    dt = np.diff(st)
    a = np.column_stack([np.interp(mid, imu.accel_t_s, imu.f_m_s2[:, i]) for i in range(3)])
    w = np.column_stack([np.interp(mid, imu.gyro_t_s, imu.w_rad_s[:, i]) for i in range(3)])
    seg = np.searchsorted(t_nodes, mid, side="right") - 1
    # a step is in a gap when either stream has no sample within max_gap_s of both its ends
    def gap_of(ts):
        i = np.searchsorted(ts, mid)
        prev = ts[np.clip(i - 1, 0, ts.size - 1)]
        nxt = ts[np.clip(i, 0, ts.size - 1)]
        return (nxt - prev) > max_gap_s
    gap = gap_of(imu.accel_t_s) | gap_of(imu.gyro_t_s)
    return seg.astype(np.int64), dt, a, w, gap


#: a fix of the start is an outlier to the robust line through the first fixes beyond this
#: many of its sigmas on an axis
START_OUTLIER_SIGMA = 4.0


def _start_fixes(meas: InertialMeasurements, t0: float) -> NDArray[np.int64]:
    """The fixes of the first 5 s after t0 (or the nearest 3) that are not outliers to a
    robust line through them (Theil-Sen per axis: the median of the pairwise slopes, then of
    the intercepts; an outlier lies over :data:`START_OUTLIER_SIGMA` of its sigmas off it on an
    axis).  A start that begins on an outlier would otherwise put the chain's prior 30-50 m off
    with the sigma of a good fix.  All of them if fewer than 2 would remain."""
    ft = meas.fix_t_s
    sel = np.flatnonzero((ft >= t0 - 1.0) & (ft <= t0 + 5.0))
    if sel.size < 3:
        sel = np.sort(np.argsort(np.abs(ft - t0))[:3])
    if sel.size < 3:
        return sel
    t = ft[sel]
    i, j = np.triu_indices(sel.size, 1)
    dt = t[j] - t[i]
    ok = dt > 0
    if not ok.any():
        return sel
    x = meas.fix_enu_m[sel]
    slope = np.median((x[j[ok]] - x[i[ok]]) / dt[ok, None], axis=0)
    icpt = np.median(x - slope * t[:, None], axis=0)
    z = np.abs(x - (icpt + slope * t[:, None])) / np.maximum(meas.fix_sigma_m[sel], 1e-6)
    keep = np.all(z <= START_OUTLIER_SIGMA, axis=1)
    return sel[keep] if keep.sum() >= 2 else sel


def _initial_velocity(meas: InertialMeasurements, t0: float,
                      start: NDArray[np.int64] | None = None) -> NDArray[np.float64]:
    """Slope of a line fitted to the fixes of the first 5 s after t0 (or the nearest 3),
    outliers to a robust line through them left out (``start``: :func:`_start_fixes`)."""
    ft = meas.fix_t_s
    if ft.size < 2:
        return np.zeros(3)
    sel = _start_fixes(meas, t0) if start is None else start
    if sel.size < 2 or np.ptp(ft[sel]) <= 0:
        return np.zeros(3)
    return np.array([np.polyfit(ft[sel], meas.fix_enu_m[sel, i], 1)[0] for i in range(3)])


def _initial_position(meas: InertialMeasurements, t0: float) -> tuple[NDArray, NDArray]:
    """The start's position from the fix nearest t0 among the start's non-outliers
    (:func:`_start_fixes`), carried to t0 by the initial velocity; its variance the fix's
    plus (2 m/s x the time between)^2."""
    ft = meas.fix_t_s
    good = _start_fixes(meas, t0)
    j = int(good[np.argmin(np.abs(ft[good] - t0))])
    v = _initial_velocity(meas, t0, good)
    return meas.fix_enu_m[j] + v * (t0 - ft[j]), meas.fix_sigma_m[j] ** 2 + (
        2.0 * abs(t0 - ft[j])) ** 2


def _outlier_log_density(meas: InertialMeasurements) -> float:
    """log of the uniform part's density: the fixes' bounding box widened by 100 m a side
    (50 m vertically)."""
    span = np.ptp(meas.fix_enu_m, axis=0) if meas.fix_t_s.size else np.zeros(3)
    width = span + np.array([200.0, 200.0, 100.0])
    return float(-np.sum(np.log(width)))


def _circular_modes(h: NDArray[np.float64], s: NDArray[np.float64], w: NDArray[np.float64]
                    ) -> list[HeadingMode]:
    """Merge heading kernels within 3 sigma of each other (largest weight first)."""
    order = np.argsort(-w)
    modes: list[HeadingMode] = []
    groups: list[list[int]] = []
    for i in order:
        for g, m in zip(groups, modes, strict=True):
            if abs(float(wrap_angle(h[i] - m.heading_rad))) < 3.0 * max(s[i], m.sigma_rad, 1e-3):
                g.append(int(i))
                m.weight += float(w[i])
                break
        else:
            groups.append([int(i)])
            modes.append(HeadingMode(float(h[i]), float(s[i]), float(w[i])))
    return modes


class InertialEngine:
    """Solve a chain of rigid bodies from IMU samples and constant nodes (times in s)."""

    def __init__(self, imu: ImuSamples, meas: InertialMeasurements,
                 options: InertialOptions | None = None,
                 accel_rate_hz: float | None = None, gyro_rate_hz: float | None = None):
        self.o = options or InertialOptions()
        self.imu, self.meas = imu, meas
        o = self.o
        self.t = node_times(imu, meas, o.rate_hz)
        n = self.t.size
        if n < 2:
            raise ValueError("the IMU covers less than two rigid bodies")
        fa = accel_rate_hz or 1.0 / float(np.median(np.diff(imu.accel_t_s)))
        fg = gyro_rate_hz or 1.0 / float(np.median(np.diff(imu.gyro_t_s)))
        self.na = o.accel_sigma_m_s2**2 / fa  # noise densities
        self.ng = o.gyro_sigma_rad_s**2 / fg
        self.steps = _imu_steps(imu, self.t, o.max_imu_gap_s)
        self.fix_node = _attach(self.t, meas.fix_t_s)
        # velocity and gyro-bias measurements in one time-ordered list
        dt_ = np.concatenate([meas.vel_t_s, meas.gyro_rest_t_s])
        order = np.argsort(dt_, kind="stable")
        self.d_t = dt_[order]
        self.d_off = np.concatenate([np.full(meas.vel_t_s.size, IV),
                                     np.full(meas.gyro_rest_t_s.size, IBG)])[order]
        self.d_z = np.vstack([meas.vel_enu_m_s.reshape(-1, 3),
                              meas.gyro_rest_rad_s.reshape(-1, 3)])[order]
        self.d_var = np.vstack([meas.vel_sigma_m_s.reshape(-1, 3),
                                meas.gyro_rest_sigma_rad_s.reshape(-1, 3)])[order] ** 2
        self.vel_node = _attach(self.t, self.d_t)
        self.hd_node = _attach(self.t, meas.heading_t_s)
        self.log_u = _outlier_log_density(meas)
        self._sel_f = np.flatnonzero(self.fix_node >= 0)
        self._sel_v = np.flatnonzero(self.vel_node >= 0)
        self._sel_h = np.flatnonzero(self.hd_node >= 0)
        #: the fixes' sigmas as used: their stated ones times the variance factor (if any)
        self.fix_sigma_m = np.array(meas.fix_sigma_m, dtype=float)
        self.fix_sigma_scale = np.ones(3)
        self._pre0: tuple | None = None  # the IMU integrated about zero biases
        #: the largest position change of the last smoothing's last Gauss-Newton pass (m)
        self.gn_step_m = float("inf")

    # -------------------------------------------------------------------- building blocks
    def _preint(self, ba_ref: NDArray, bg_ref: NDArray):
        seg, dt, a, w, gap = self.steps
        o = self.o
        return _preintegrate(seg, dt, a, w, gap, self.t.size - 1, ba_ref, bg_ref, self.na,
                             self.ng, o.gap_accel_psd, o.gap_gyro_psd)

    def _prior(self, heading: float, heading_sigma: float, meas: InertialMeasurements,
               widen: float = 1.0):
        o = self.o
        t0 = self.t[0]
        imu = self.imu
        sel = (imu.accel_t_s >= t0) & (imu.accel_t_s <= t0 + 0.5)
        f = imu.f_m_s2[sel].mean(axis=0) if sel.any() else imu.f_m_s2[0]
        R0 = rz(heading) @ tilt_from_up(f)
        p0, var_p = _initial_position(meas, t0)
        v0 = _initial_velocity(meas, t0)
        P0 = np.zeros((NX, NX))
        P0[IP:IP + 3, IP:IP + 3] = np.diag(var_p) * widen
        P0[IV:IV + 3, IV:IV + 3] = np.eye(3) * (o.velocity_sigma_m_s * widen) ** 2
        P0[IT:IT + 3, IT:IT + 3] = np.diag([o.tilt_sigma_rad**2, o.tilt_sigma_rad**2,
                                            heading_sigma**2])
        P0[IBA:IBA + 3, IBA:IBA + 3] = np.eye(3) * o.accel_bias_sigma_m_s2**2
        P0[IBG:IBG + 3, IBG:IBG + 3] = np.eye(3) * o.gyro_bias_sigma_rad_s**2
        return R0, p0, v0, np.zeros(3), np.zeros(3), P0

    def _run(self, prior, pre, ba_ref, bg_ref, *, fixed=False, nominal=None, fw=None, hw=None,
             adaptive=True, store=True, reset=True):
        o, m = self.o, self.meas
        R0, p0, v0, ba0, bg0, P0 = prior
        sf, sv, sh = self._sel_f, self._sel_v, self._sel_h
        n = self.t.size
        if nominal is None:
            nomR, nomp, nomv = np.zeros((1, 3, 3)), np.zeros((1, 3)), np.zeros((1, 3))
            nomba, nombg = np.zeros((1, 3)), np.zeros((1, 3))
            dx0 = np.zeros(NX)
        else:
            nomR, nomp, nomv, nomba, nombg = nominal
            dx0 = np.zeros(NX)
            dx0[IP:IP + 3] = p0 - nomp[0]
            dx0[IV:IV + 3] = v0 - nomv[0]
            dx0[IT:IT + 3] = _log(R0 @ nomR[0].T)
            dx0[IBA:IBA + 3] = ba0 - nomba[0]
            dx0[IBG:IBG + 3] = bg0 - nombg[0]
        eps_f = np.full(sf.size, o.gnss_outlier_prob)
        eps_h = np.full(sh.size, o.heading_outlier_prob)
        dR, dv, dp, J, S = pre
        if not n:
            return None
        return _chain(
            Trajectory(R0, p0, v0, ba0, bg0), P0, dx0, Trajectory(nomR, nomp, nomv, nomba, nombg),
            Motion(np.diff(self.t), dR, dv, dp, J, S, ba_ref, bg_ref, o.accel_bias_rw**2,
                   o.gyro_bias_rw**2),
            FixRows(self.fix_node[sf], m.fix_enu_m[sf], self.fix_sigma_m[sf] ** 2, eps_f,
                    np.ones(sf.size) if fw is None else fw, self.log_u),
            VectorRows(self.vel_node[sv], self.d_off[sv].astype(np.int64),
                       np.ascontiguousarray(self.d_z[sv]), np.ascontiguousarray(self.d_var[sv])),
            HeadingRows(self.hd_node[sh], m.heading_rad[sh], m.heading_sigma_rad[sh] ** 2, eps_h,
                        np.ones(sh.size) if hw is None else hw),
            PassMode(bool(fixed), bool(adaptive), o.reset_after_rejections if reset else 0,
                     bool(store)))

    def _weights(self, p: NDArray, Ps: NDArray, R: NDArray):
        """E-step: posterior inlier probabilities of the fixes and headings given the smoothed
        chain (log domain)."""
        o, m = self.o, self.meas
        sf, sh = self._sel_f, self._sel_h
        k = self.fix_node[sf]
        e = m.fix_enu_m[sf] - p[k]
        Sm = Ps[k][:, IP:IP + 3, IP:IP + 3] + np.einsum("ni,ij->nij", self.fix_sigma_m[sf] ** 2,
                                                         np.eye(3))
        Si = np.linalg.inv(Sm)
        d2 = np.einsum("ni,nij,nj->n", e, Si, e)
        _, ld = np.linalg.slogdet(Sm)
        la = np.log1p(-o.gnss_outlier_prob) - 0.5 * (d2 + ld + 3 * LOG_2PI)
        lb = np.log(o.gnss_outlier_prob) + self.log_u
        wf = np.exp(la - np.logaddexp(la, lb))
        kh = self.hd_node[sh]
        hh = heading_of(R[kh]) if kh.size else np.zeros(0)
        eh = wrap_angle(m.heading_rad[sh] - hh)
        sh2 = m.heading_sigma_rad[sh] ** 2 + Ps[kh][:, IT + 2, IT + 2] if kh.size else eh
        la = np.log1p(-o.heading_outlier_prob) - 0.5 * (eh**2 / sh2 + np.log(sh2) + LOG_2PI)
        lb = np.log(o.heading_outlier_prob) - np.log(2 * np.pi)
        wh = np.exp(la - np.logaddexp(la, lb))
        return wf, wh

    def _smooth(self, prior, widen_reset: bool):
        """Filter + smoother from one prior, then Gauss-Newton passes with EM weights."""
        o = self.o
        n_int = self.t.size - 1
        ba_ref = np.zeros((n_int, 3))
        bg_ref = np.zeros((n_int, 3))
        if self._pre0 is None:
            self._pre0 = self._preint(ba_ref, bg_ref)
        pre = self._pre0
        R, p, v, ba, bg, Ps, ll, wf, wh = self._run(prior, pre, ba_ref, bg_ref, reset=True)
        passes = 1
        self.gn_step_m = float("inf")
        for _ in range(o.iterations):
            # the IMU is re-integrated about the current biases only when they have moved
            # beyond where the first-order bias Jacobians hold; then one Gauss-Newton pass
            if (np.max(np.abs(ba[:-1] - ba_ref)) > o.repreintegrate_accel_bias_m_s2
                    or np.max(np.abs(bg[:-1] - bg_ref)) > o.repreintegrate_gyro_bias_rad_s):
                ba_ref, bg_ref = ba[:-1].copy(), bg[:-1].copy()
                pre = self._preint(ba_ref, bg_ref)
            wf, wh = self._weights(p, Ps, R)
            R2, p2, v2, ba2, bg2, Ps, ll, _, _ = self._run(
                prior, pre, ba_ref, bg_ref, fixed=True, nominal=(R, p, v, ba, bg), fw=wf,
                hw=wh, adaptive=False)
            step = float(np.max(np.abs(p2 - p)))
            R, p, v, ba, bg = R2, p2, v2, ba2, bg2
            passes += 1
            self.gn_step_m = step
            if step < o.gn_tolerance_m:
                break
        wf, wh = self._weights(p, Ps, R)
        return R, p, v, ba, bg, Ps, ll, wf, passes

    def _variance_factor(self, p: NDArray, Ps: NDArray, wf: NDArray) -> NDArray[np.float64]:
        """A-posteriori variance factor of the accepted fixes, horizontal and vertical
        (Helmert): s^2 = sum(e^2 / r) / sum(1 - P_s / r), e the fix's residual against the
        smoothed track, r its variance, 1 - P_s / r its redundancy.  Only inflation counts
        (a log whose fixes overstate their error keeps their sigmas), clipped to
        ``max_variance_factor``; horizontal axes share one factor."""
        o = self.o
        sf = self._sel_f
        acc = wf >= 0.5
        if acc.sum() < 10:
            return np.ones(3)
        k = self.fix_node[sf][acc]
        r = self.fix_sigma_m[sf][acc] ** 2
        e2 = (self.meas.fix_enu_m[sf][acc] - p[k]) ** 2
        ps = np.diagonal(Ps[k][:, IP:IP + 3, IP:IP + 3], axis1=1, axis2=2)
        red = np.clip(1.0 - ps / r, 0.05, 1.0)
        fh = np.sum(e2[:, :2] / r[:, :2]) / np.sum(red[:, :2])
        fv = np.sum(e2[:, 2] / r[:, 2]) / np.sum(red[:, 2])
        f = np.sqrt(np.array([fh, fh, fv]))
        return np.clip(f, 1.0, o.max_variance_factor)

    def _check(self, p: NDArray, Ps: NDArray, wf: NDArray) -> tuple[bool, float, float]:
        """Whether the track agrees with its fixes: share rejected, RMS of the accepted fixes'
        normalised residuals."""
        o, m = self.o, self.meas
        sf = self._sel_f
        if sf.size == 0:
            return True, 0.0, 0.0
        k = self.fix_node[sf]
        var = self.fix_sigma_m[sf] ** 2 + np.diagonal(Ps[k][:, IP:IP + 3, IP:IP + 3], axis1=1,
                                                   axis2=2)
        z = (m.fix_enu_m[sf] - p[k]) / np.sqrt(var)
        acc = wf >= 0.5
        share = float(1.0 - acc.mean())
        rms = float(np.sqrt(np.mean(z[acc] ** 2))) if acc.any() else float("inf")
        return (share <= o.max_rejected_share and rms <= o.max_normalised_rms), share, rms

    # ---------------------------------------------------------------------------- the solve
    def solve(self, on_pass=None) -> InertialResult:
        o = self.o
        m = max(int(o.n_headings), 1)
        centres = wrap_angle(2 * np.pi * np.arange(m) / m)
        hs = np.pi / m if m > 1 else np.pi
        n_int = self.t.size - 1
        zeros = np.zeros((n_int, 3))
        pre0 = self._pre0 = self._preint(zeros, zeros)
        # one forward pass per kernel of the heading mixture: its log evidence and end heading
        ll = np.empty(m)
        h_end = np.empty(m)
        priors = [self._prior(float(c), hs, self.meas) for c in centres]

        def kernel_pass(i: int):
            return self._run(priors[i], pre0, zeros, zeros, store=False)

        # the kernels' passes are independent (numba releases the GIL): one thread each core;
        # the results do not depend on the number of threads
        with ThreadPoolExecutor(max_workers=max(1, int(o.threads))) as pool:
            for i, out in enumerate(pool.map(kernel_pass, range(m))):
                ll[i] = out[6]
                h_end[i] = float(heading_of(out[0][-1]))
                if on_pass:
                    on_pass(i + 1, m + o.iterations + 1)
        w = np.exp(ll - np.logaddexp.reduce(ll))
        best = int(np.argmax(ll))
        # the chosen kernel only starts the smoothing: its prior is widened so that the whole
        # log, not the kernel's spacing, decides where in the mode the heading lies
        prior = self._prior(float(centres[best]), max(hs, o.smoothing_heading_sigma_rad),
                            self.meas)
        R, p, v, ba, bg, Ps, ll_s, wf, passes = self._smooth(prior, False)
        status = InertialStatus.OK
        messages: list[str] = []
        scale = self._variance_factor(p, Ps, wf)
        if np.any(scale > o.refit_variance_factor):
            # the fixes scatter more than they say: solve again with their sigmas scaled
            self.fix_sigma_scale = scale
            self.fix_sigma_m = self.meas.fix_sigma_m * scale
            R, p, v, ba, bg, Ps, ll_s, wf, passes2 = self._smooth(prior, False)
            passes += passes2
        ok, share, rms = self._check(p, Ps, wf)
        gn_step = self.gn_step_m
        if not ok:
            messages.append(f"first solve: {share:.0%} of fixes rejected, accepted fixes' "
                            f"residuals {rms:.1f} sigma RMS; re-initialised from the GNSS")
            prior2 = self._prior(float(centres[best]), np.pi, self.meas, widen=4.0)
            sol2 = self._smooth(prior2, True)
            ok2, share2, rms2 = self._check(sol2[1], sol2[5], sol2[7])
            if ok2 or share2 + rms2 / 10 < share + rms / 10:
                R, p, v, ba, bg, Ps, ll_s, wf, passes2 = sol2
                passes += passes2
                share, rms = share2, rms2
                gn_step = self.gn_step_m
            if ok2:
                status = InertialStatus.RECOVERED
            elif rms <= o.max_normalised_rms:
                # only the share fails: the accepted fixes sit where their sigma says
                status = InertialStatus.MANY_REJECTED
                messages.append(f"still {share:.0%} of fixes rejected after re-initialising; "
                                f"the accepted ones agree ({rms:.1f} sigma RMS)")
            else:
                status = InertialStatus.DIVERGED
                messages.append(f"still {share:.0%} of fixes rejected and residuals "
                                f"{rms:.1f} sigma RMS after re-initialising")
        converged = o.iterations <= 0 or gn_step < o.gn_tolerance_m
        if not converged:
            messages.append(f"the Gauss-Newton passes stopped after {o.iterations} without "
                            f"converging (the last moved the track by up to {gn_step:.3g} m)")
        if on_pass:
            on_pass(m + o.iterations + 1, m + o.iterations + 1)
        # the heading mixture at the end: kernels whose passes ended within 3 sigma merge
        hsig_end = float(np.sqrt(Ps[-1][IT + 2, IT + 2]))
        h_end[best] = float(heading_of(R[-1]))
        # (the merge radius is capped: kernels whose passes ended apart stay apart even
        # when the heading is too loose to tell which is right)
        modes = _circular_modes(h_end, np.full(m, min(hsig_end, np.radians(10.0))), w)
        # the heading belief at the end as a bounded circular mixture (eq. 5), reduced to
        # K kernels by Runnalls' merges
        belief = reduce_runnalls(BoundedGMM([md.heading_rad for md in modes],
                                            [max(hsig_end, 1e-6) ** 2] * len(modes),
                                            [max(md.weight, 0.0) for md in modes], 0.0,
                                            -np.pi, np.pi, circular=True), o.heading_belief_k)
        resolved = modes[0].weight > 0.95 and hsig_end < np.radians(20.0)
        hsig = np.sqrt(Ps[:, IT + 2, IT + 2])
        if not resolved:
            # the heading is the mixture's: its circular spread (uniform: pi / sqrt(3))
            cs = np.sum([md.weight * np.exp(1j * md.heading_rad) for md in modes])
            spread = float(np.sqrt(max(-2.0 * np.log(max(abs(cs), 1e-12)), 0.0)))
            hsig = np.maximum(hsig, min(spread, np.pi / np.sqrt(3.0)))
        # normalised residuals of every fix
        sf = self._sel_f
        nres = np.full((self.meas.fix_t_s.size, 3), np.nan)
        k = self.fix_node[sf]
        var = self.fix_sigma_m[sf] ** 2 + np.diagonal(Ps[k][:, IP:IP + 3, IP:IP + 3],
                                                            axis1=1, axis2=2)
        nres[sf] = (self.meas.fix_enu_m[sf] - p[k]) / np.sqrt(var)
        weight = np.zeros(self.meas.fix_t_s.size)
        weight[sf] = wf
        d = lambda a, b: np.sqrt(np.diagonal(Ps[:, a:b, a:b], axis1=1, axis2=2))  # noqa: E731
        return InertialResult(
            t_s=self.t, enu_m=p, cov_enu_m2=Ps[:, IP:IP + 3, IP:IP + 3].copy(), velocity_m_s=v,
            sigma_velocity_m_s=d(IV, IV + 3), world_from_device=R,
            sigma_tilt_rad=d(IT, IT + 2), heading_sigma_rad=hsig, accel_bias_m_s2=ba,
            gyro_bias_rad_s=bg, sigma_accel_bias_m_s2=d(IBA, IBA + 3),
            sigma_gyro_bias_rad_s=d(IBG, IBG + 3), fix_node=self.fix_node, fix_weight=weight,
            fix_normalised_residual=nres, heading_modes=modes, heading_resolved=bool(resolved),
            status=status, passes=passes, log_evidence=float(ll_s), messages=messages,
            fix_sigma_scale=self.fix_sigma_scale, heading_belief=belief,
            gn_converged=bool(converged))
