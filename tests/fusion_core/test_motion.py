"""The heading from motion (fusion_core.motion): when it cannot give one, the reason it states
is the one that holds (too few accelerometer samples, too sparse fixes, too little motion)."""

from __future__ import annotations

import numpy as np

from fusion_core.motion import TOO_LITTLE_MOTION, MotionHeadingOptions, motion_headings
from fusion_core.rotation import G


def _still(n_accel: int, accel_span_s: float, fix_every_s: float, duration_s: float, rng):
    """A phone at rest (level, specific force up) with GNSS fixes scattering 3 m about it."""
    ta = np.linspace(0.0, accel_span_s, n_accel)
    f = np.tile([0.0, 0.0, G], (n_accel, 1)) + rng.normal(0.0, 0.03, (n_accel, 3))
    R = np.tile(np.eye(3), (n_accel, 1, 1))
    tf = np.arange(0.0, duration_s, fix_every_s)
    en = rng.normal(0.0, 3.0, (tf.size, 2))
    return ta, f, R, tf, en, np.full((tf.size, 2), 3.0)


def test_no_heading_says_why(rng):
    o = MotionHeadingOptions(window_s=30.0)  # [fuse] motion_window_s
    # a GnssLogger file: a handful of IMU rows over a long drive
    hd, summ = motion_headings(*_still(10, 500.0, 1.0, 500.0, rng), o)
    assert hd.t_s.size == 0
    assert summ["why"].startswith("the accelerometer has 10 samples over 500.0 s")
    # fixes every 6 s: at most 5 in a 30 s window, 8 needed
    hd, summ = motion_headings(*_still(30000, 300.0, 6.0, 300.0, rng), o)
    assert hd.t_s.size == 0
    assert summ["why"].startswith("the GNSS fixes are too sparse: at most 5 in any 30 s window")
    # dense data from a phone that does not move: the motion itself is missing
    hd, summ = motion_headings(*_still(12000, 120.0, 1.0, 120.0, rng), o)
    assert hd.t_s.size == 0 and summ["why"] == TOO_LITTLE_MOTION
    # too few fixes at all
    hd, summ = motion_headings(*_still(1000, 10.0, 2.0, 10.0, rng), o)
    assert summ["why"].startswith("only 5 GNSS fixes")
