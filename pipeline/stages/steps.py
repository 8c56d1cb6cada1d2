"""Pedestrian dead reckoning: the steps of a walking phone in its accelerometer, and the walking
velocity they give with the fused heading.

Steps.  A walker's every footfall is a peak of the specific force's norm at the step frequency
(1.2-2.6 Hz for walking; the norm needs no orientation).  :func:`detect_steps` band-passes the
norm (0.7-4 Hz: gravity, slow tilts and engine or road vibration removed), and calls a stretch
of it walking where, in windows of ``WINDOW_S``, the signal is both strong (standard deviation
>= ``MIN_STEP_STD_M_S2``) and regular (its normalised autocorrelation peaks above
``MIN_REGULARITY`` at a lag inside the step band).  A phone at rest has no signal; a smooth drive
and a car's vibration have no regular peaks in the band; so neither has steps.  The steps are
the band-passed norm's peaks inside the walking stretches, at least one shortest step period
apart.

Speed.  ``step length / step period``, the step length a documented default
(``DEFAULT_STEP_LENGTH_M``, 0.7 m: an adult's typical walking step) or the project's
``[fuse] step_length_m``; its one-sigma is ``STEP_LENGTH_SIGMA`` of it (walkers differ from the
default by some 10-15 %).  The fuse stage uses the steps only where the fixes are too poor to
bound the track (indoors): with good fixes the step model's own errors (a step length not
measured, a phone not held straight ahead) cost more than it adds (the simulator's walks).

Direction.  A hand-held phone's top (device +y, held flat) or back (device -z, held upright)
points where its walker goes: the walking direction is the horizontal part of
``R (e_y - e_z)`` with R the fused world_from_device (magnetometer + gyroscope), its sigma the
fused heading's and ``WALK_DIRECTION_SIGMA_DEG`` for how the hand holds the phone.  A phone in
a pocket breaks this assumption.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import butter, find_peaks, sosfiltfilt

from fusion_core.graph import VelocityFixes

__all__ = [
    "DEFAULT_STEP_LENGTH_M",
    "STEP_BAND_HZ",
    "Steps",
    "detect_steps",
    "step_velocities",
    "walking_speed",
]

#: the walking step frequency band, Hz (steps, not strides: every footfall)
STEP_BAND_HZ = (1.2, 2.6)
#: the band-pass of the accelerometer norm, Hz
FILTER_BAND_HZ = (0.7, 4.0)
#: the rate the norm is resampled to, Hz
RESAMPLE_HZ = 50.0
#: walking windows: length (s), the signal's least standard deviation (m/s^2) and its least
#: autocorrelation at the step period
WINDOW_S = 4.0
MIN_STEP_STD_M_S2 = 0.5
MIN_REGULARITY = 0.5
#: a typical adult walking step, m, and its relative one-sigma for a walker not measured
DEFAULT_STEP_LENGTH_M = 0.7
STEP_LENGTH_SIGMA = 0.15
#: how far the walking direction may be from the hand-held phone's forward axis, one sigma
WALK_DIRECTION_SIGMA_DEG = 10.0
#: one walking velocity per this many seconds (each is the mean over its own steps)
VELOCITY_INTERVAL_S = 1.0


@dataclass
class Steps:
    """The steps found in an accelerometer log: ``t_s`` the footfalls (s, the log's clock),
    ``walking`` the (start, end) stretches (s) called walking, ``rate_hz`` their median step
    rate (0 when none)."""

    t_s: NDArray[np.float64]
    walking: NDArray[np.float64]
    rate_hz: float

    @property
    def count(self) -> int:
        return int(self.t_s.size)


def _no_steps() -> Steps:
    return Steps(np.zeros(0), np.zeros((0, 2)), 0.0)


def _regular(seg: NDArray[np.float64], fs: float) -> bool:
    """Whether a window of the band-passed norm is a walk's: strong, and periodic in the step
    band."""
    seg = seg - seg.mean()
    if seg.std() < MIN_STEP_STD_M_S2:
        return False
    ac = np.correlate(seg, seg, "full")[seg.size - 1:]
    ac = ac / ac[0]
    lo, hi = int(math.floor(fs / STEP_BAND_HZ[1])), int(math.ceil(fs / STEP_BAND_HZ[0]))
    band = ac[lo:hi + 1]
    if band.size < 3:
        return False
    k = int(np.argmax(band))
    # a peak inside the band (not its edge, where a slower or faster rhythm leaks in)
    return bool(band[k] >= MIN_REGULARITY and 0 < k < band.size - 1)


def detect_steps(t_s: ArrayLike, f_m_s2: ArrayLike) -> Steps:
    """The steps of a walking phone (see the module docstring): ``t_s`` (n,) accelerometer
    times (s, non-decreasing), ``f_m_s2`` (n, 3) its specific force (gravity included, any
    frame)."""
    t = np.asarray(t_s, dtype=float)
    f = np.asarray(f_m_s2, dtype=float)
    if t.ndim != 1 or f.shape != (t.size, 3):
        raise ValueError(f"accelerometer: expected times (n,) and (n, 3) samples, got {t.shape} "
                         f"and {f.shape}")
    fs = RESAMPLE_HZ
    if t.size < 2 or t[-1] - t[0] < WINDOW_S or t.size / (t[-1] - t[0]) < 2 * FILTER_BAND_HZ[1]:
        return _no_steps()  # too short, or too slow a stream to see steps in
    grid = np.arange(t[0], t[-1], 1.0 / fs)
    norm = np.interp(grid, t, np.linalg.norm(f, axis=1))
    sos = butter(2, FILTER_BAND_HZ, btype="bandpass", fs=fs, output="sos")
    x = sosfiltfilt(sos, norm - norm.mean())
    # walking windows, half-overlapping; a sample is walking when a window holding it is
    w = int(WINDOW_S * fs)
    walk = np.zeros(grid.size, dtype=bool)
    for s in range(0, grid.size - w + 1, w // 2):
        if _regular(x[s:s + w], fs):
            walk[s:s + w] = True
    if not walk.any():
        return _no_steps()
    edges = np.flatnonzero(np.diff(np.concatenate([[0], walk.astype(np.int8), [0]])))
    stretches = np.column_stack([grid[edges[::2]], grid[edges[1::2] - 1]])
    peaks, _ = find_peaks(x, distance=max(1, int(fs / STEP_BAND_HZ[1] * 0.8)),
                          prominence=MIN_STEP_STD_M_S2)
    peaks = peaks[walk[peaks]]
    ts = grid[peaks]
    # the step rate of each stretch: steps per second between its first and last step
    rates = []
    for a, b in stretches:
        inside = ts[(ts >= a) & (ts <= b)]
        if inside.size >= 3:
            rates.append((inside.size - 1) / (inside[-1] - inside[0]))
    return Steps(ts, stretches, float(np.median(rates)) if rates else 0.0)


def walking_speed(steps: Steps, t_s: ArrayLike, step_length_m: float = DEFAULT_STEP_LENGTH_M
                  ) -> NDArray[np.float64]:
    """The walking speed (m/s) at times ``t_s``: the step length over the mean period of the
    three step intervals around each time; NaN outside the walking stretches and across a
    pause in the steps."""
    if not step_length_m > 0:
        raise ValueError(f"step_length_m must be > 0, got {step_length_m}")
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    out = np.full(t.size, np.nan)
    ts = steps.t_s
    if ts.size < 3:
        return out
    inside = np.zeros(t.size, dtype=bool)
    for a, b in steps.walking:
        inside |= (t >= a) & (t <= b)
    # steps k-2 .. k+1 around t (k the first step after t): three periods
    k = np.searchsorted(ts, t)
    lo, hi = np.clip(k - 2, 0, ts.size - 1), np.clip(k + 1, 0, ts.size - 1)
    span = ts[hi] - ts[lo]
    n = hi - lo
    # a gap in the steps (a pause, a stretch end) is no step period
    ok = inside & (n >= 2) & (span > 0) & (span <= n / STEP_BAND_HZ[0])
    out[ok] = step_length_m * n[ok] / span[ok]
    return out


def step_velocities(steps: Steps, node_t_s: NDArray[np.float64],
                    world_from_device: NDArray[np.float64],
                    heading_sigma_rad: NDArray[np.float64],
                    step_length_m: float = DEFAULT_STEP_LENGTH_M) -> VelocityFixes:
    """Horizontal walking velocities (ENU m/s) every ``VELOCITY_INTERVAL_S`` of the walking
    stretches: the speed of :func:`walking_speed` along the hand-held phone's forward
    direction, from the fused orientation ``world_from_device`` (N, 3, 3) and its heading
    sigma (N,) at the nodes ``node_t_s``.  Per axis sigma: the speed's
    (``STEP_LENGTH_SIGMA``) and the cross-track one of the direction (the heading sigma and
    ``WALK_DIRECTION_SIGMA_DEG``); the vertical is left free.  None are made where the heading
    is unknown or the phone's forward axis is near vertical."""
    if steps.count < 3 or node_t_s.size == 0:
        return VelocityFixes(np.zeros(0), np.zeros((0, 3)), np.ones(3))
    t = np.concatenate([np.arange(a, b, VELOCITY_INTERVAL_S) + VELOCITY_INTERVAL_S / 2
                        for a, b in steps.walking])
    t = t[(t >= node_t_s[0]) & (t <= node_t_s[-1])]
    # on the nodes themselves: a constant node at a new time would add a rigid body between
    # two that the IMU summaries join
    node = np.unique(np.clip(np.searchsorted(node_t_s, t), 0, node_t_s.size - 1))
    t = node_t_s[node]
    speed = walking_speed(steps, t, step_length_m)
    fwd = world_from_device[node] @ np.array([0.0, 1.0, -1.0])
    h = fwd[:, :2]
    h_norm = np.linalg.norm(h, axis=1)
    sig_psi = np.hypot(heading_sigma_rad[node], math.radians(WALK_DIRECTION_SIGMA_DEG))
    ok = (np.isfinite(speed) & (h_norm >= 0.5 * math.sqrt(2.0))
          & (heading_sigma_rad[node] < math.radians(45.0)))
    d = h[ok] / h_norm[ok, None]
    s = speed[ok]
    v = np.column_stack([s * d[:, 0], s * d[:, 1], np.zeros(s.size)])
    s_h = np.hypot(STEP_LENGTH_SIGMA * s, s * sig_psi[ok])
    sig = np.column_stack([s_h, s_h, np.full(s.size, 1e3)])
    return VelocityFixes(t[ok], v, sig if s.size else np.ones(3))
