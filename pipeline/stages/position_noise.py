"""What the position priors' scatter about the similarity says of their errors
(:mod:`pipeline.stages.georef`): the part of the error that geotags share."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

#: geotags whose scatter about the fit is below this quantile of chi-square (for their stated
#: accuracy and independent errors) share their error: one stale fix, or a receiver's slowly
#: varying error read every few seconds
SHARED_ERROR_QUANTILE = 0.01
#: ... and below this share of their stated variance (an effect size as well as a test: the
#: robust fit pulls the residuals in, so that independent geotags of the rendered walk scatter
#: 0.55 of theirs, below the quantile, on one set of three)
SHARED_ERROR_MAX_SCATTER = 0.25


def shared_position_error(z: NDArray[np.float64], sigma: NDArray[np.float64]
                          ) -> NDArray[np.float64]:
    """Per axis, the variance of an error the position priors share (ENU m^2), from their
    normalised residuals about the fit ``z`` (n, 3) and stated sigmas (n, 3).

    Independent priors scatter about the fit as chi-square of their degrees of freedom dof.
    When they scatter far less (their sum of squares S below that chi-square's
    :data:`SHARED_ERROR_QUANTILE` quantile and below :data:`SHARED_ERROR_MAX_SCATTER` dof),
    their stated accuracy is taken as right for each one and the scatter as the part that
    is not shared: the rest, (1 - S / dof) of their variance, is common to all of them and
    no count of them averages it away.

    Only the horizontal axes are judged (together): a geotag states its horizontal accuracy,
    and its vertical sigma is a multiple of that (1.5x, often pessimistic: rendered geotags
    true to 0.3 m vertically scatter "too little" for 0.45 m).  A fit with fewer than 5
    priors is left alone (0)."""
    n = len(z)
    out = np.zeros(3)
    if n < 5:
        return out
    dof = 2.0 * n - 14.0 / 3.0  # the fit's 7 parameters, 2 of 3 on the horizontal rows
    S = float(np.sum(np.square(z[:, :2])))
    if S < min(chi2.ppf(SHARED_ERROR_QUANTILE, dof), SHARED_ERROR_MAX_SCATTER * dof):
        rho = float(np.clip(1.0 - S / dof, 0.0, 1.0))
        out[:2] = rho * np.median(np.square(sigma[:, :2]), axis=0)
    return out
