"""The one judgement of how a fused track agrees with the position fixes it was given
(:func:`fix_agreement`): the residuals, the warnings and report.json's ``gnss_fix_residuals``.
The summary, report.json and report.html all show this one result.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion_core import PositionFixes

__all__ = ["FIX_FAR_SHARE", "FIX_WORST_SIGMA", "FixAgreement", "fix_agreement",
           "widen_for_correlation"]

#: accepted fixes beyond 3 sigma on an axis happen at 0.3 % per axis by chance: more than this
#: share of them, or any beyond FIX_WORST_SIGMA, means the track and the fixes disagree
FIX_FAR_SHARE = 0.03
FIX_WORST_SIGMA = 6.0


@dataclass
class FixAgreement:
    """How the fused track agrees with the fixes it was given (the one place that judges it;
    the summary, report.json and report.html all show this)."""

    agrees: bool
    warnings: list[str]
    summary: dict[str, Any]
    #: per fix: the fix minus the track at its time (ENU m; NaN outside the track's span)
    residual_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    #: ... over sqrt(sigma_fix^2 + sigma_track^2) per axis (NaN outside the track's span)
    normalised: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    #: per axis: the lag-1 autocorrelation of the accepted fixes' normalised residuals, and
    #: the factor on the track's sigma it calls for (1 where the residuals are white)
    lag1: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    sigma_factor: NDArray[np.float64] = field(default_factory=lambda: np.ones(3))


def fix_agreement(fixes: PositionFixes, t_s: NDArray[np.float64], enu_m: NDArray[np.float64],
                  sigma_enu_m: NDArray[np.float64], rejected: NDArray[np.bool_],
                  used: NDArray[np.bool_] | None = None,
                  sigma_scale: NDArray[np.float64] | None = None,
                  max_rejected_share: float = 0.10) -> FixAgreement:
    """Check every accepted fix against the fused track (times in the fixes' frame): its
    residual normalised by sqrt(sigma_fix^2 + sigma_track^2) per axis, and the share of fixes
    rejected."""
    used = np.ones(fixes.t_s.size, dtype=bool) if used is None else used
    scale = np.ones(3) if sigma_scale is None else np.asarray(sigma_scale, dtype=float)
    within = (fixes.t_s >= t_s[0]) & (fixes.t_s <= t_s[-1])
    inside = used & within
    x = np.column_stack([np.interp(fixes.t_s, t_s, enu_m[:, k]) for k in range(3)])
    sx = np.column_stack([np.interp(fixes.t_s, t_s, sigma_enu_m[:, k]) for k in range(3)])
    z = (fixes.enu_m - x) / np.sqrt((fixes.sigma_m * scale) ** 2 + sx**2)
    acc = inside & ~rejected
    warnings: list[str] = []
    agrees = True
    n_used = int(inside.sum())
    n_rejected = int((rejected & inside).sum())
    share = n_rejected / max(n_used, 1)
    if share > max_rejected_share:
        agrees = False
        warnings.append(f"{n_rejected} of {n_used} position fixes rejected as "
                        f"outliers ({share:.0%}, more than {max_rejected_share:.0%}): the fixes "
                        "hold many outliers, or the track misses a stretch of them (see the "
                        "rejected fixes in report.html)")
    worst = float(np.max(np.abs(z[acc]))) if acc.any() else 0.0
    n_far = int(np.sum(np.any(np.abs(z[acc]) > 3.0, axis=1))) if acc.any() else 0
    if acc.any() and (n_far > max(2, FIX_FAR_SHARE * acc.sum()) or worst > FIX_WORST_SIGMA):
        agrees = False
        warnings.append(f"{n_far} accepted position fixes lie more than 3 sigma from the fused "
                        f"track (worst {worst:.1f} sigma): the track or the fixes' stated "
                        "accuracy is wrong")
    dist = np.linalg.norm(fixes.enu_m - x, axis=1)
    lag1, factor = _correlation(fixes.t_s[acc], z[acc])
    summary = {
        "normalised_rms": round(float(np.sqrt(np.mean(z[acc] ** 2))), 4) if acc.any() else None,
        "max_normalised": round(worst, 4),
        "beyond_3_sigma": n_far,
        "max_distance_m": round(float(np.max(dist[acc])), 3) if acc.any() else None,
        "fixes_checked": n_used,
        # (before the fused track starts or after it ends: not checked)
        "fixes_outside_track": int(fixes.t_s.size - n_used),
        "rejected": n_rejected,
        "rejected_share": round(share, 4),
        "lag1_autocorrelation": lag1.round(4).tolist(),
        "sigma_factor": factor.round(4).tolist()}
    outside = ~within[:, None]
    return FixAgreement(agrees, warnings, summary,
                        np.where(outside, np.nan, fixes.enu_m - x), np.where(outside, np.nan, z),
                        lag1, factor)


#: the residuals' lag-1 autocorrelation must exceed this many of its white-noise sigmas
#: (1 / sqrt(n)) to count
CORRELATION_SIGNIFICANCE = 2.0
#: the largest lag-1 autocorrelation used (the factor is finite)
MAX_LAG1 = 0.99


def _correlation(t_s: NDArray[np.float64], z: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per axis, the lag-1 autocorrelation rho of normalised residuals ``z`` (fixes in time
    order; pairs across a gap over 3x the median spacing skipped) and the factor
    sqrt((1 + rho) / (1 - rho)) on the track's sigma (1 unless rho exceeds
    ``CORRELATION_SIGNIFICANCE`` / sqrt(n))."""
    lag1, factor = np.zeros(3), np.ones(3)
    if t_s.size < 10:
        return lag1, factor
    o = np.argsort(t_s)
    t, zz = t_s[o], z[o]
    dt = np.diff(t)
    pair = dt <= 3.0 * float(np.median(dt))
    if pair.sum() < 8:
        return lag1, factor
    for k in range(3):
        x = zz[:, k] - float(np.mean(zz[:, k]))
        den = float(np.sum(x * x))
        if den <= 0:
            continue
        rho = float(np.sum((x[1:] * x[:-1])[pair]) / den) * t.size / max(int(pair.sum()), 1)
        lag1[k] = rho
        if rho > CORRELATION_SIGNIFICANCE / np.sqrt(t.size):
            r = min(rho, MAX_LAG1)
            factor[k] = float(np.sqrt((1.0 + r) / (1.0 - r)))
    return lag1, factor


def widen_for_correlation(sigma_enu_m: NDArray[np.float64], check: FixAgreement,
                          fix_sigma_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """The track's sigma widened where its fixes' errors are correlated in time.

    The fusion takes the fixes' errors as independent; where they are not (a GNSS receiver's
    errors drift over tens of seconds; a GoPro's 18 Hz fixes are consecutive readings of one
    slowly moving error) its sigma counts (1 + rho) / (1 - rho) times too many independent
    fixes.  Their accepted residuals' lag-1 autocorrelation rho shows it (on fusemap's
    simulator, whose fixes are white, |rho| < 0.2 and nothing changes; the GoPro MAX walk has
    0.95-0.98).  Each axis is widened by sqrt of that factor, but never beyond one fix's own
    sigma (the fixes cannot say less than one of them)."""
    f = np.asarray(check.sigma_factor, dtype=float)
    if np.all(f <= 1.0):
        return sigma_enu_m
    cap = np.nanmedian(np.asarray(fix_sigma_m, dtype=float), axis=0) if len(fix_sigma_m) \
        else np.full(3, np.inf)
    # (an axis with factor 1 keeps its sigma: min(s, max(s, cap)) = s)
    return np.minimum(sigma_enu_m * f[None, :], np.maximum(sigma_enu_m, cap[None, :]))
