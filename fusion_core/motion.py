"""Heading from motion: constant nodes for the heading derived from the accelerometer and GNSS.

The up angles come from gravity, but the heading of a phone with no compass is seen only through
motion: the world acceleration a = R f + g_w (errata 2) must, integrated twice, follow the GNSS
track.  With the orientation known up to a rotation Rz(psi) about the vertical (the engine's
estimate before it knows the heading: tilt from gravity, relative heading from the gyro), the
horizontal track over a window obeys

    p(t_i) = p0 + v0 dt_i + b dt_i^2 / 2 + Rz(psi) D(t_i),     D(t) = double integral of m_h,

with m = R_est f + g_w and b a constant horizontal acceleration error (what a small tilt error
leaks from gravity).  This is linear in (p0, v0, b, c = cos psi, s = sin psi), so each window
gives psi = atan2(s, c) by weighted least squares, its sigma from the covariance of (c, s), and
|(c, s)| as a check (near 1 when the window holds enough turns or speed changes to see the
heading).  Fixes with residuals beyond 3 sigma are dropped (GNSS outliers) and the window solved
again.  The windows' headings become :class:`fusion_core.graph.Headings` constant nodes with an
outlier fraction: a window that is wrong is outvoted like a wrong compass reading.  Overlapping
windows reuse fixes, so their sigma is inflated by the square root of the overlap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion_core.nodes import Headings
from fusion_core.rotation import G, heading_of, wrap_angle


@dataclass
class MotionHeadingOptions:
    window_s: float = 15.0  # window length, s
    min_fixes: int = 8  # windows with fewer fixes are skipped
    max_sigma_rad: float = np.deg2rad(15.0)  # weaker windows are skipped
    max_norm_error: float = 0.35  # skip a window whose |(c, s)| differs from 1 by more
    outlier_prob: float = 0.1  # prior share of wrong windows


def _double_integral(t: NDArray[np.float64], m: NDArray[np.float64],
                     t0: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Trapezoid integrals from t0 of m (velocity change) and of that (displacement)."""
    dt = np.diff(t)
    dv = np.zeros_like(m)
    dv[1:] = np.cumsum((m[1:] + m[:-1]) / 2 * dt[:, None], axis=0)
    dp = np.zeros_like(m)
    dp[1:] = np.cumsum((dv[1:] + dv[:-1]) / 2 * dt[:, None], axis=0)
    k = int(np.searchsorted(t, t0))
    k = min(max(k, 0), t.size - 1)
    # re-reference to t0 (the sample nearest the window start)
    dp = dp - dp[k] - dv[k] * (t - t[k])[:, None]
    dv = dv - dv[k]
    return dv, dp


#: why no heading came from the motion, when the windows had their data
TOO_LITTLE_MOTION = "too little motion to resolve the heading"


def _why_no_window(t_a: NDArray[np.float64], fix_t: NDArray[np.float64],
                   o: MotionHeadingOptions) -> str:
    """Why no window of the heading-from-motion fit had enough data, in a user's words."""
    w = o.window_s
    if fix_t.size < o.min_fixes:
        return (f"only {fix_t.size} GNSS fixes, fewer than the {o.min_fixes} a heading from "
                "motion needs")
    starts = np.arange(float(fix_t.min()), max(float(fix_t.max()) - w / 2,
                                                float(fix_t.min())) + 1e-9, w / 2)
    n_fix = max(int(np.sum((fix_t >= a) & (fix_t < a + w))) for a in starts)
    n_acc = max(int(np.sum((t_a >= a) & (t_a <= a + w))) for a in starts) if t_a.size else 0
    if n_acc < 10:
        span = float(np.ptp(t_a)) if t_a.size else 0.0
        return (f"the accelerometer has {t_a.size} samples over {span:.1f} s, too few in any "
                f"{w:g} s window of the GNSS track to tie the device's heading to its motion")
    if n_fix < o.min_fixes:
        return (f"the GNSS fixes are too sparse: at most {n_fix} in any {w:g} s window, "
                f"{o.min_fixes} needed (a longer [fuse] motion_window_s may do)")
    return TOO_LITTLE_MOTION


def _tiling_fit(t_a: NDArray[np.float64], mh: NDArray[np.float64], fix_t: NDArray[np.float64],
                fix_en: NDArray[np.float64], sig: NDArray[np.float64], starts: NDArray[np.float64],
                window_s: float, min_fixes: int) -> tuple[NDArray[np.float64],
                                                          NDArray[np.float64], int, int] | None:
    """One least-squares fit over non-overlapping windows: a (p0, v0) per window, one shared
    (c, s).  Returns ((c, s), their 2x2 covariance, windows used, fixes dropped) or None."""
    rows_A: list[NDArray[np.float64]] = []
    rows_y: list[NDArray[np.float64]] = []
    rows_s: list[NDArray[np.float64]] = []
    nw = 0
    blocks = []
    for w0 in starts:
        w1 = w0 + window_s
        sel = (fix_t >= w0) & (fix_t < w1)
        a_sel = (t_a >= w0 - 0.05) & (t_a <= w1 + 0.05)
        if sel.sum() < min_fixes or a_sel.sum() < 10:
            continue
        ta = t_a[a_sel]
        _, D = _double_integral(ta, mh[a_sel], w0)
        ti = fix_t[sel]
        blocks.append((ti - w0, np.interp(ti, ta, D[:, 0]), np.interp(ti, ta, D[:, 1]),
                       fix_en[sel], sig[sel]))
        nw += 1
    if nw == 0:
        return None
    nu = 4 * nw + 2
    for b, (dt, Dx, Dy, p, sg) in enumerate(blocks):
        k = dt.size
        A = np.zeros((2 * k, nu))
        A[0::2, 4 * b], A[1::2, 4 * b + 1] = 1.0, 1.0
        A[0::2, 4 * b + 2], A[1::2, 4 * b + 3] = dt, dt
        A[0::2, -2], A[0::2, -1] = Dx, -Dy
        A[1::2, -2], A[1::2, -1] = Dy, Dx
        y = np.empty(2 * k)
        y[0::2], y[1::2] = p[:, 0], p[:, 1]
        ws = np.empty(2 * k)
        ws[0::2], ws[1::2] = sg[:, 0], sg[:, 1]
        rows_A.append(A)
        rows_y.append(y)
        rows_s.append(ws)
    A = np.vstack(rows_A)
    y = np.concatenate(rows_y)
    ws = np.concatenate(rows_s)
    keep = np.ones(y.size // 2, dtype=bool)
    for _ in range(5):
        rows = np.repeat(keep, 2)
        Aw, yw = A[rows] / ws[rows, None], y[rows] / ws[rows]
        N = Aw.T @ Aw
        if np.linalg.matrix_rank(N) < nu:
            return None
        cov = np.linalg.inv(N)
        sol = cov @ (Aw.T @ yw)
        r = ((y - A @ sol) / ws).reshape(-1, 2)
        new_keep = np.hypot(r[:, 0], r[:, 1]) <= 3.0 * np.sqrt(2.0)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return sol[-2:], cov[-2:, -2:], nw, int((~keep).sum())


def motion_headings(accel_t_s: NDArray[np.float64], f_m_s2: NDArray[np.float64],
                    world_from_device: NDArray[np.float64], fix_t_s: NDArray[np.float64],
                    fix_en_m: NDArray[np.float64], fix_sigma_m: NDArray[np.float64],
                    options: MotionHeadingOptions | None = None) -> tuple[Headings, dict]:
    """Heading constant nodes from accelerometer + GNSS (see the module docstring).

    accel_t_s (n,), f_m_s2 (n, 3) specific force in the device frame; world_from_device (n, 3, 3)
    the current orientation estimate at those times (heading arbitrary but consistent: tilt
    from gravity, relative heading from the gyro); fix_t_s (k,), fix_en_m (k, 2) east/north in
    m, fix_sigma_m (k,) or (k, 2) one-sigma in m.

    The heading offset psi of the estimate is one unknown shared by all windows (the gyro holds
    the relative heading), fitted over two tilings of non-overlapping windows (the second
    shifted by half a window, so a turn cut by one tiling's boundary is whole in the other).
    Returns Headings at the window centres of the first tiling whose joint information equals
    the fit's (each sigma = fit sigma * sqrt(windows)), and a summary dict."""
    o = options or MotionHeadingOptions()
    m = np.einsum("nij,nj->ni", world_from_device, f_m_s2)
    m[:, 2] -= G
    mh = m[:, :2]
    k = len(fix_t_s)
    sig = np.broadcast_to(np.asarray(fix_sigma_m, float).reshape(k, -1)[:, :2], (k, 2))
    ref_heading = heading_of(world_from_device)
    summary: dict = {"windows_used": 0, "fixes_dropped": 0, "sigma_deg": None,
                     "offset_deg": None}
    empty = Headings(np.zeros(0), np.zeros(0), np.zeros(0), o.outlier_prob)
    if k < o.min_fixes or accel_t_s.size < 10:
        summary["why"] = _why_no_window(accel_t_s, fix_t_s, o)
        return empty, summary
    t_lo = max(float(accel_t_s[0]), float(fix_t_s.min()))
    t_hi = min(float(accel_t_s[-1]), float(fix_t_s.max()))
    fits = []
    first_starts = None
    for shift in (0.0, o.window_s / 2):
        starts = np.arange(t_lo + shift, t_hi - o.window_s / 2, o.window_s)
        fit = _tiling_fit(accel_t_s, mh, fix_t_s, fix_en_m, sig, starts, o.window_s,
                          o.min_fixes)
        if fit is not None:
            fits.append(fit)
            if first_starts is None:
                first_starts = starts
    if not fits or first_starts is None:
        summary["why"] = _why_no_window(accel_t_s, fix_t_s, o)
        return empty, summary
    # |(c, s)| = 1: the chi-square of each tiling as a function of psi alone is
    #   J(psi) = q' M q - 2 h' q,  q = (cos psi, sin psi),  M = cov^-1,  h = M (c, s)
    # (the per-window p0, v0 profiled out); the two tilings share most fixes, so their sum is
    # divided by 1.5 (worth about 1.5 independent fits).
    grid = np.linspace(-np.pi, np.pi, 721)
    q = np.stack([np.cos(grid), np.sin(grid)])
    J = np.zeros_like(grid)
    Ms, hs = [], []
    for f in fits:
        M = np.linalg.inv(f[1])
        h = M @ f[0]
        Ms.append(M)
        hs.append(h)
        J += np.einsum("in,ij,jn->n", q, M, q) - 2 * h @ q
    J /= 1.5 if len(fits) == 2 else 1.0
    psi = float(grid[int(np.argmin(J))])
    M_all = sum(Ms) / (1.5 if len(fits) == 2 else 1.0)
    h_all = sum(hs) / (1.5 if len(fits) == 2 else 1.0)
    for _ in range(20):  # Newton on J(psi)
        qv, dq = np.array([np.cos(psi), np.sin(psi)]), np.array([-np.sin(psi), np.cos(psi)])
        g1 = 2 * dq @ M_all @ qv - 2 * h_all @ dq
        g2 = 2 * dq @ M_all @ dq - 2 * qv @ M_all @ qv + 2 * h_all @ qv
        if not g2 > 0:
            break
        psi -= g1 / g2
    qv, dq = np.array([np.cos(psi), np.sin(psi)]), np.array([-np.sin(psi), np.cos(psi)])
    curv = 2 * dq @ M_all @ dq - 2 * qv @ M_all @ qv + 2 * h_all @ qv
    sig_psi = float(np.sqrt(2.0 / curv)) if curv > 0 else np.inf
    cs = np.mean([f[0] for f in fits], axis=0)
    rho = float(np.hypot(*cs))
    psi = float(wrap_angle(psi))
    nw = fits[0][2]
    summary.update({"windows_used": int(sum(f[2] for f in fits)),
                    "fixes_dropped": int(max(f[3] for f in fits)),
                    "sigma_deg": float(np.degrees(sig_psi)), "offset_deg": float(np.degrees(psi)),
                    "scale": rho})
    if not rho > 0 or abs(rho - 1.0) > o.max_norm_error or not sig_psi < o.max_sigma_rad:
        summary["rejected"] = True
        summary["why"] = TOO_LITTLE_MOTION
        return empty, summary
    centres = first_starts[:nw] + o.window_s / 2
    j = np.clip(np.searchsorted(accel_t_s, centres), 0, accel_t_s.size - 1)
    hd = Headings(accel_t_s[j], wrap_angle(ref_heading[j] + psi),
                  np.full(j.size, sig_psi * np.sqrt(j.size)), o.outlier_prob)
    return hd, summary
