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

__all__ = ["FIX_FAR_SHARE", "FIX_WORST_SIGMA", "FixAgreement", "fix_agreement"]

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
    share = float((rejected & inside).sum() / max(n_used, 1))
    if share > max_rejected_share:
        agrees = False
        warnings.append(f"{int((rejected & inside).sum())} of {n_used} GNSS fixes rejected as "
                        f"outliers ({share:.0%}, more than {max_rejected_share:.0%}): the log "
                        "disagrees with its own fixes")
    worst = float(np.max(np.abs(z[acc]))) if acc.any() else 0.0
    n_far = int(np.sum(np.any(np.abs(z[acc]) > 3.0, axis=1))) if acc.any() else 0
    if acc.any() and (n_far > max(2, FIX_FAR_SHARE * acc.sum()) or worst > FIX_WORST_SIGMA):
        agrees = False
        warnings.append(f"{n_far} accepted GNSS fixes lie more than 3 sigma from the fused "
                        f"track (worst {worst:.1f} sigma): the track or the fixes' stated "
                        "accuracy is wrong")
    dist = np.linalg.norm(fixes.enu_m - x, axis=1)
    summary = {
        "normalised_rms": round(float(np.sqrt(np.mean(z[acc] ** 2))), 4) if acc.any() else None,
        "max_normalised": round(worst, 4),
        "beyond_3_sigma": n_far,
        "max_distance_m": round(float(np.max(dist[acc])), 3) if acc.any() else None,
        "rejected_share": round(share, 4)}
    outside = ~within[:, None]
    return FixAgreement(agrees, warnings, summary,
                        np.where(outside, np.nan, fixes.enu_m - x), np.where(outside, np.nan, z))
