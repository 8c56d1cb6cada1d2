"""Fewer rigid bodies (the paper's future work): summarise the IMU samples between nodes.

The paper puts a rigid body at every sample (100-200 Hz).  The default graph puts them at the
GNSS (and photo) times and at a configurable rate, and replaces the samples in between by one
constant node per rigid body and sensor:

* gyroscope: the samples are integrated on SO(3) at their own rate (midpoint rule), and
  node n gets the constant rate that takes R(t_n) to R(t_n+1)
  exactly: w_n = Log(R(t_n)^T R(t_n+1)) / (t_n+1 - t_n).  The white noise keeps its angle
  random-walk density (sigma^2 times the sample period, per second), so the summarised sigma is
  sigma * sqrt(period / dt_n);
* accelerometer, default: :func:`preintegrate` gives each interval's velocity and position
  increments (dv, dp), which drive the motion model (:class:`fusion_core.graph.PreintegratedImu`);
* accelerometer, as point summaries (:func:`summarise_accel`): the samples in the node's
  window (half way to each neighbour) are rotated into the node's device frame with the
  integrated gyro, R(t_n)^T R(t_k) f_k, and averaged.  The mean
  of a window is the node's specific force to second order; its variance is sigma^2 / count plus
  the spread a constant-acceleration model with white jerk of PSD q gives between a point and its
  window's mean, q w / 12 for a window of length w.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fusion_core.nodes import (
    AngularRate,
    PositionFixes,
    PreintegratedImu,
    SpecificForce,
    VelocityFixes,
)
from fusion_core.rotation import compose_sequence, exp_so3, log_so3


def node_times(t_start_s: float, t_stop_s: float, rate_hz: float,
               keep_s: NDArray[np.float64] | None = None,
               min_gap_s: float = 0.02) -> NDArray[np.float64]:
    """Rigid-body times: a regular grid at ``rate_hz`` (Hz > 0) over [t_start_s, t_stop_s], plus
    the times in ``keep_s`` (GNSS fixes, photos) exactly; grid times closer than ``min_gap_s``
    (s) to a kept time are dropped."""
    if not rate_hz > 0:
        raise ValueError("rate_hz must be > 0")
    grid = np.arange(t_start_s, t_stop_s + 1e-9, 1.0 / rate_hz)
    keep = np.unique(np.asarray(keep_s if keep_s is not None else [], dtype=float))
    keep = keep[(keep >= t_start_s) & (keep <= t_stop_s)]
    if keep.size:
        j = np.clip(np.searchsorted(keep, grid), 0, keep.size - 1)
        jl = np.clip(j - 1, 0, keep.size - 1)
        near = np.minimum(np.abs(keep[j] - grid), np.abs(keep[jl] - grid)) < min_gap_s
        grid = grid[~near]
    return np.unique(np.concatenate([grid, keep]))


class GyroTrack:
    """The gyro integrated once: device rotation R(t) relative to the first sample (R(t_0) =
    I).  The rate is linear between samples and each step is integrated with its midpoint
    rate, R_k+1 = R_k Exp((w_k + w_k+1) dt / 2): a zero-order hold would lag the orientation
    by half a sample, which in a swaying phone correlates the tilt error with the
    acceleration."""

    def __init__(self, gyro: AngularRate) -> None:
        order = np.argsort(gyro.t_s)
        self.ts, self.ws = gyro.t_s[order], gyro.w_rad_s[order]
        inc = exp_so3((self.ws[:-1] + self.ws[1:]) / 2 * np.diff(self.ts)[:, None])
        self.Rs = compose_sequence(np.eye(3), inc)

    @classmethod
    def of(cls, gyro: AngularRate) -> GyroTrack:
        """The stream's track, integrated once and kept with the stream."""
        track = getattr(gyro, "_track", None)
        if track is None or track.ts.size != gyro.t_s.size:
            track = cls(gyro)
            object.__setattr__(gyro, "_track", track)
        return track

    def at(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """R(t) at times t_s (clamped to the gyro's span)."""
        ts, ws = self.ts, self.ws
        t = np.clip(t_s, ts[0], ts[-1])
        k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.size - 1)
        w_t = np.column_stack([np.interp(t, ts, ws[:, j]) for j in range(3)])
        return self.Rs[k] @ exp_so3((ws[k] + w_t) / 2 * (t - ts[k])[:, None])


def gyro_orientation(gyro: AngularRate, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Device rotation R(t) relative to the first gyro sample at times t_s
    (:class:`GyroTrack`)."""
    return GyroTrack.of(gyro).at(t_s)


def summarise_gyro(gyro: AngularRate, nodes_s: NDArray[np.float64]) -> AngularRate:
    """One rate per rigid body (see the module docstring); nodes outside the gyro's span get
    none."""
    inside = nodes_s[(nodes_s >= gyro.t_s.min()) & (nodes_s <= gyro.t_s.max())]
    if inside.size < 2:
        return AngularRate(np.zeros(0), np.zeros((0, 3)), gyro.sigma_rad_s)
    R = gyro_orientation(gyro, inside)
    dt = np.diff(inside)
    w = log_so3(np.swapaxes(R[:-1], -1, -2) @ R[1:]) / dt[:, None]
    w = np.vstack([w, w[-1:]])
    period = float(np.median(np.diff(np.sort(gyro.t_s)))) if gyro.t_s.size > 1 else 0.005
    sigma = gyro.sigma_rad_s * np.sqrt(period / float(np.median(dt)))
    return AngularRate(inside, w, float(sigma), interval_rates=True)


def _window_means(accel: SpecificForce, nodes_s: NDArray[np.float64],
                  gyro: AngularRate | None):
    t = accel.t_s
    edges = np.concatenate([[-np.inf], (nodes_s[1:] + nodes_s[:-1]) / 2, [np.inf]])
    which = np.searchsorted(edges, t, side="right") - 1
    f = accel.f_m_s2
    Rn = None
    if gyro is not None and gyro.t_s.size > 1:
        track = GyroTrack.of(gyro)
        Rk = track.at(t)
        Rn = track.at(nodes_s)
        # f in the node's device frame: R(t_n)^T R(t_k) f_k
        f = np.einsum("nji,njk,nk->ni", Rn[which], Rk, f)
    count = np.bincount(which, minlength=nodes_s.size)
    sums = np.zeros((nodes_s.size, 3))
    np.add.at(sums, which, f)
    have = count > 0
    mean = sums[have] / count[have][:, None]
    pad = 0.5 / max(1, nodes_s.size)
    width = np.diff(np.clip(edges, nodes_s[0] - pad, nodes_s[-1] + pad))[have]
    return have, mean, count[have], None if Rn is None else Rn[have], width


def jerk_psd_from_data(accel: SpecificForce, nodes_s: NDArray[np.float64],
                       gyro: AngularRate | None) -> float:
    """:func:`estimate_jerk_psd` on the window means of the accelerometer at ``nodes_s``."""
    have, mean, count, Rn, _ = _window_means(accel, nodes_s, gyro)
    sig = float(np.mean(np.broadcast_to(np.asarray(accel.sigma_m_s2, dtype=float), (3,))))
    return estimate_jerk_psd(nodes_s[have], mean, count, sig, Rn)


def summarise_accel(accel: SpecificForce, nodes_s: NDArray[np.float64],
                    gyro: AngularRate | None, jerk_psd: float) -> SpecificForce:
    """One specific force per rigid body that has samples in its window (see the module
    docstring).  ``jerk_psd``: (m/s^3)^2 per Hz of the constant-acceleration model."""
    have, mean, count, _, width = _window_means(accel, nodes_s, gyro)
    sig = np.broadcast_to(np.asarray(accel.sigma_m_s2, dtype=float), (3,))
    var = sig[None, :] ** 2 / count[:, None] + (jerk_psd * width / 12.0)[:, None]
    return SpecificForce(nodes_s[have], mean, np.sqrt(var))


#: floor and ceiling of the estimated jerk PSD, (m/s^3)^2/Hz
JERK_PSD_RANGE = (1e-2, 1e3)


def estimate_jerk_psd(t_s: NDArray[np.float64], f_mean: NDArray[np.float64],
                      count: NDArray[np.int64], sigma_m_s2: float,
                      world_from_device: NDArray[np.float64] | None) -> float:
    """The jerk PSD q the data show, from successive window means of the specific force.

    Rotated into one frame with the gyro, f'_n+1 - f_n = R_n^T (a_n+1 - a_n) (gravity cancels),
    whose variance per axis is q dt + sigma^2 (1/c_n + 1/c_n+1) under the constant-acceleration
    model; clipped to JERK_PSD_RANGE."""
    if t_s.size < 3:
        return 1.0
    f = f_mean
    if world_from_device is not None:
        rel = np.swapaxes(world_from_device[:-1], -1, -2) @ world_from_device[1:]
        nxt = np.einsum("nij,nj->ni", rel, f[1:])
    else:
        nxt = f[1:]
    d = nxt - f[:-1]
    dt = np.diff(t_s)
    noise = sigma_m_s2**2 * (1.0 / count[:-1] + 1.0 / count[1:])
    ok = dt > 0
    q = np.sort(((d[ok] ** 2 - noise[ok, None]) / dt[ok, None]).ravel())
    # the mean power (turns and braking count: a median would see only the smooth stretches
    # and make the model too stiff), without the top 1 % (bumps, spikes)
    q = q[: max(1, int(0.99 * q.size))]
    return float(np.clip(np.mean(q), *JERK_PSD_RANGE))


def covered(t_s: NDArray[np.float64], samples_s: NDArray[np.float64],
            max_gap_s: float) -> NDArray[np.bool_]:
    """Which times lie between two samples less than ``max_gap_s`` apart (or on a sample)."""
    smp = np.sort(samples_s)
    if smp.size == 0:
        return np.zeros(t_s.shape, dtype=bool)
    j = np.searchsorted(smp, t_s, side="right")
    left = smp[np.clip(j - 1, 0, smp.size - 1)]
    right = smp[np.clip(j, 0, smp.size - 1)]
    on = np.isclose(left, t_s, rtol=0, atol=1e-9)
    inside = (j > 0) & (j < smp.size) & (right - left <= max_gap_s)
    return on | inside


def preintegrate(accel: SpecificForce, nodes_s: NDArray[np.float64],
                 gyro: AngularRate | None, max_gap_s: float = 0.5) -> PreintegratedImu:
    """dv, dp of each interval between consecutive ``nodes_s`` that the accelerometer covers
    (:class:`fusion_core.graph.PreintegratedImu`).  The specific force
    is linear between samples and rotated into the interval's starting device frame with the
    gyro, R(t0)^T R(t) f(t); the pieces are cut at the node times.  Noise: white accelerometer noise
    of sigma per sample, so dv has variance sigma^2 T dt (T the sample period), dp
    sigma^2 T dt^3 / 3 and their covariance sigma^2 T dt^2 / 2."""
    order = np.argsort(accel.t_s)
    ta, fa = accel.t_s[order], accel.f_m_s2[order]
    lo, hi = ta[0], ta[-1]
    nodes = nodes_s[(nodes_s >= lo) & (nodes_s <= hi)]
    if nodes.size < 2:
        z = np.zeros(0)
        return PreintegratedImu(z, z, np.zeros((0, 3)), np.zeros((0, 3)), z, z, z)
    # elementary pieces: every sample time and every node time; the specific force is linear
    # between samples (trapezoid rule, exact for a linear f: dv = (f_a + f_b) d / 2,
    # dp = before * d + (2 f_a + f_b) d^2 / 6)
    tau = np.unique(np.concatenate([ta, nodes]))
    tau = tau[(tau >= nodes[0]) & (tau <= nodes[-1])]
    d = np.diff(tau)
    f_tau = np.column_stack([np.interp(tau, ta, fa[:, k]) for k in range(3)])
    seg = np.searchsorted(nodes, tau[:-1], side="right") - 1  # interval of each piece
    seg = np.clip(seg, 0, nodes.size - 2)
    if gyro is not None and gyro.t_s.size > 1:
        track = GyroTrack.of(gyro)
        Rt = track.at(tau)
        Rn = track.at(nodes)
        RnT = np.swapaxes(Rn[seg], -1, -2)
        fa_ = np.einsum("nij,njk,nk->ni", RnT, Rt[:-1], f_tau[:-1])
        fb_ = np.einsum("nij,njk,nk->ni", RnT, Rt[1:], f_tau[1:])
    else:
        fa_, fb_ = f_tau[:-1], f_tau[1:]
    dv_piece = (fa_ + fb_) / 2 * d[:, None]
    m = nodes.size - 1
    dv = np.zeros((m, 3))
    np.add.at(dv, seg, dv_piece)
    cum = np.cumsum(dv_piece, axis=0)
    start = np.searchsorted(seg, np.arange(m))  # first piece of each interval
    before_all = cum - dv_piece
    before = before_all - before_all[start][seg]
    dp = np.zeros((m, 3))
    np.add.at(dp, seg, before * d[:, None] + (2 * fa_ + fb_) * d[:, None] ** 2 / 6)
    sig = float(np.mean(np.broadcast_to(np.asarray(accel.sigma_m_s2, dtype=float), (3,))))
    period = float(np.median(np.diff(ta))) if ta.size > 1 else 0.01
    dt = np.diff(nodes)
    s2 = sig**2 * period
    # an interval the samples do not cover densely is left to the motion prior
    gap = np.zeros(m)
    np.maximum.at(gap, seg, d)
    k_lo = np.searchsorted(ta, nodes[:-1], side="right") - 1
    k_hi = np.searchsorted(ta, nodes[1:], side="left")
    span = ta[np.clip(k_hi, 0, ta.size - 1)] - ta[np.clip(k_lo, 0, ta.size - 1)]
    ok = (k_lo >= 0) & (k_hi < ta.size) & (span <= np.maximum(max_gap_s, dt + max_gap_s)) & (
        _max_sample_gap(ta, nodes) <= max_gap_s)
    return PreintegratedImu(nodes[:-1][ok], nodes[1:][ok], dv[ok], dp[ok], (s2 * dt)[ok],
                            (s2 * dt**3 / 3)[ok], (s2 * dt**2 / 2)[ok])


def _max_sample_gap(ta: NDArray[np.float64], nodes: NDArray[np.float64]) -> NDArray[np.float64]:
    """The longest gap between consecutive samples overlapping each interval of ``nodes``."""
    gaps = np.diff(ta)
    out = np.zeros(nodes.size - 1)
    if gaps.size == 0:
        return np.full(nodes.size - 1, np.inf)
    # a sample gap [ta[k], ta[k+1]] overlaps the intervals from the one holding ta[k] to the
    # one holding ta[k+1]
    a = np.clip(np.searchsorted(nodes, ta[:-1], side="right") - 1, 0, nodes.size - 2)
    b = np.clip(np.searchsorted(nodes, ta[1:], side="left") - 1, 0, nodes.size - 2)
    big = gaps > 0
    for k in np.nonzero(big & (b > a))[0]:
        out[a[k]:b[k] + 1] = np.maximum(out[a[k]:b[k] + 1], gaps[k])
    np.maximum.at(out, a[big], gaps[big])
    return out


def _window_stats(t: NDArray[np.float64], x: NDArray[np.float64], nodes_s: NDArray[np.float64],
                  window_s: float) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                            NDArray[np.float64]]:
    """Sample count, per-axis mean and standard deviation of ``x`` in the window of
    ``window_s`` around each node (running sums)."""
    lo = np.searchsorted(t, nodes_s - window_s / 2)
    hi = np.searchsorted(t, nodes_s + window_s / 2)
    cnt = hi - lo
    cs = np.vstack([np.zeros((1, 3)), np.cumsum(x, axis=0)])
    cs2 = np.vstack([np.zeros((1, 3)), np.cumsum(x**2, axis=0)])
    c = np.maximum(cnt, 1)[:, None]
    mean = (cs[hi] - cs[lo]) / c
    return cnt, mean, np.sqrt(np.maximum((cs2[hi] - cs2[lo]) / c - mean**2, 0.0))


def zero_velocity(accel: SpecificForce, gyro: AngularRate | None, nodes_s: NDArray[np.float64],
                  window_s: float = 0.5, k_sigma: float = 2.5, g: float = 9.81,
                  sigma_m_s: float = 0.005,
                  fixes: PositionFixes | None = None) -> VelocityFixes:
    """Zero-velocity updates at the rigid bodies whose window (``window_s`` around the node)
    shows the phone at rest: every accelerometer axis varies by no more than ``k_sigma`` times
    its noise sigma, |f| is within that of g, and the gyro varies by no more than k_sigma of
    its sigma; and, given ``fixes``, the GNSS track does not show motion there.  The phone at
    rest is the classic aid of inertial navigation: it pins the velocity the IMU alone lets
    drift."""
    sa = float(np.mean(np.broadcast_to(np.asarray(accel.sigma_m_s2, dtype=float), (3,))))
    cnt, mean, std = _window_stats(accel.t_s, accel.f_m_s2, nodes_s, window_s)
    still = (cnt >= 5) & np.all(std < k_sigma * sa, axis=1) & (
        np.abs(np.linalg.norm(mean, axis=1) - g) < k_sigma * sa + 0.05)
    if gyro is not None and gyro.t_s.size > 5:
        n_g, _, std_g = _window_stats(gyro.t_s, gyro.w_rad_s, nodes_s, window_s)
        still &= (n_g >= 5) & np.all(std_g < k_sigma * gyro.sigma_rad_s, axis=1)
    if fixes is not None and fixes.t_s.size >= 3:
        still &= ~_gnss_moving(nodes_s, fixes)
    ts = nodes_s[still]
    return VelocityFixes(ts, np.zeros((ts.size, 3)), np.full(3, sigma_m_s))


#: a hand-held phone held still: its accelerometer varies by hand tremor (0.03-0.1 m/s^2 on
#: a standing walker), its gyro by a few degrees per second; the walker sways a few cm/s
HAND_HELD_ACCEL_STD_M_S2 = 0.15
HAND_HELD_GYRO_STD_RAD_S = float(np.radians(3.0))
HAND_HELD_TURN_RAD_S = float(np.radians(3.0))
HAND_HELD_SIGMA_M_S = 0.05


def hand_held_still(accel: SpecificForce, gyro: AngularRate, nodes_s: NDArray[np.float64],
                    window_s: float = 1.0, g: float = 9.81,
                    fixes: PositionFixes | None = None,
                    exclude_s: NDArray[np.float64] | None = None) -> VelocityFixes:
    """Near-zero-velocity updates where a hand-held phone is held still (its walker standing):
    within ``window_s`` around the node every accelerometer axis varies by less than
    ``HAND_HELD_ACCEL_STD_M_S2`` and |f| is within 0.15 m/s^2 of g, the gyro varies by less
    than ``HAND_HELD_GYRO_STD_RAD_S`` and does not turn (mean rate below
    ``HAND_HELD_TURN_RAD_S``), and, given ``fixes``, the GNSS track does not move.  Velocity 0
    with sigma ``HAND_HELD_SIGMA_M_S`` (the walker's sway); no gyro-bias reading: the hand
    turns the phone.  :func:`zero_velocity`'s nodes (``exclude_s``: a phone truly at rest)
    are left out.  Walking shakes the phone by 1-3 m/s^2, so a walk is never taken for this;
    a smooth constant-velocity ride is, by the IMU alone, which is why the GNSS overrules."""
    nodes_s = np.asarray(nodes_s, dtype=float)
    na, ma, sa = _window_stats(accel.t_s, accel.f_m_s2, nodes_s, window_s)
    ng, mg, sg = _window_stats(gyro.t_s, gyro.w_rad_s, nodes_s, window_s)
    still = (na >= 10) & (ng >= 10) & np.all(sa < HAND_HELD_ACCEL_STD_M_S2, axis=1) \
        & (np.abs(np.linalg.norm(ma, axis=1) - g) < 0.15) \
        & np.all(sg < HAND_HELD_GYRO_STD_RAD_S, axis=1) \
        & (np.linalg.norm(mg, axis=1) < HAND_HELD_TURN_RAD_S)
    if fixes is not None and fixes.t_s.size >= 3:
        still &= ~_gnss_moving(nodes_s, fixes)
    if exclude_s is not None and exclude_s.size:
        still &= ~np.isin(nodes_s, exclude_s)
    ts = nodes_s[still]
    return VelocityFixes(ts, np.zeros((ts.size, 3)), np.full(3, HAND_HELD_SIGMA_M_S))


def _gnss_moving(t_s: NDArray[np.float64], fixes: PositionFixes, half_window_s: float = 3.0,
                 min_speed_m_s: float = 0.3) -> NDArray[np.bool_]:
    """Where the GNSS track shows motion: the horizontal slope of a line fitted to the fixes
    within +-half_window_s exceeds both min_speed_m_s and three times its own sigma.  (An IMU
    cannot tell rest from smooth constant-velocity motion; the GNSS can.)"""
    ft, fp = fixes.t_s, fixes.enu_m[:, :2]
    sig = float(np.median(fixes.sigma_m[:, :2]))
    lo = np.searchsorted(ft, t_s - half_window_s)
    hi = np.searchsorted(ft, t_s + half_window_s)
    # least-squares slopes from running sums: sxx = S(t^2) - S(t)^2/n, sxy = S(t p) - S(t)S(p)/n
    z = np.zeros(1)
    c1 = np.concatenate([z, np.cumsum(ft - ft[0])])
    c2 = np.concatenate([z, np.cumsum((ft - ft[0]) ** 2)])
    cp = np.vstack([np.zeros((1, 2)), np.cumsum(fp, axis=0)])
    ctp = np.vstack([np.zeros((1, 2)), np.cumsum(fp * (ft - ft[0])[:, None], axis=0)])
    n = (hi - lo).astype(float)
    ok = n >= 3
    nn = np.maximum(n, 1.0)
    st, stt = c1[hi] - c1[lo], c2[hi] - c2[lo]
    sp, stp = cp[hi] - cp[lo], ctp[hi] - ctp[lo]
    sxx = stt - st**2 / nn
    sxy = stp - st[:, None] * sp / nn[:, None]
    good = ok & (sxx > 1e-9)
    speed = np.where(good, np.hypot(sxy[:, 0], sxy[:, 1]) / np.where(good, sxx, 1.0), 0.0)
    out = good & (speed > np.maximum(min_speed_m_s,
                                      3.0 * sig / np.sqrt(np.where(good, sxx, 1.0))))
    return out
