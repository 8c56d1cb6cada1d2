"""Gyroscope constant nodes: the angular rate that carries the orientation between nodes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion_core.nodes.base import ConstantNode, GyroRates, as_samples


@dataclass
class AngularRate(ConstantNode):
    """Gyroscope samples (device frame, rad/s); sigma_rad_s: one-sigma noise per axis.

    interval_rates: False for samples of a continuous rate (the engine integrates each interval
    with the rate interpolated at its midpoint); True when w[k] is the constant rate over
    [t_k, t_k+1) (summarised streams, :func:`fusion_core.summarise.summarise_gyro`)."""

    t_s: NDArray[np.float64]
    w_rad_s: NDArray[np.float64]
    sigma_rad_s: float = np.deg2rad(0.055)
    interval_rates: bool = False

    def __post_init__(self) -> None:
        self.t_s = as_samples(self.t_s, (), "t_s")
        self.w_rad_s = as_samples(self.w_rad_s, (3,), "w_rad_s")

    def gyro_rates(self, t_s: NDArray[np.float64], walk_floor_rad2_s: float) -> GyroRates | None:
        """The rate over the interval after each rigid body inside the stream's span, and the
        angle walk density there: the white noise integrated, sigma^2 * sample period."""
        if self.t_s.size == 0:
            return None
        t = t_s
        N = t.size
        order = np.argsort(self.t_s)
        ts, ws = self.t_s[order], self.w_rad_s[order]
        k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.size - 1)
        inside = (t >= ts[0]) & (t < ts[-1])
        period = float(np.median(np.diff(ts))) if ts.size > 1 else 0.01
        if self.interval_rates or N < 2:
            w = ws[k[inside]]
        else:
            # the rate at each interval's midpoint (a zero-order hold lags by half a sample)
            mid = np.r_[(t[:-1] + t[1:]) / 2, t[-1]]
            w_mid = np.column_stack([np.interp(mid, ts, ws[:, j]) for j in range(3)])
            w = w_mid[inside]
        return GyroRates(inside, w, self.sigma_rad_s**2 * period + walk_floor_rad2_s)
