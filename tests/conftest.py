"""Shared seeded fixtures and helpers."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fusion_core import AngularRate, SpecificForce


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20161011)


def _shake(t: np.ndarray, amp: float, until_s: float, seed: int) -> np.ndarray:
    """Zero-mean tremor: three sinusoids per axis at 6-10 Hz with random phases, amplitude
    ``amp`` each (the motion they stand for is sub-millimetre), before ``until_s``."""
    rng = np.random.default_rng(seed)
    out = np.zeros((t.size, 3))
    for ax in range(3):
        for f in rng.uniform(6.0, 10.0, 3):
            out[:, ax] += amp * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    out[t >= until_s] = 0.0
    return out


def _with_tremor(sim, until_s: float, accel_m_s2: float = 0.06, gyro_deg_s: float = 1.5,
                seed: int = 0):
    """``sim`` with a hand's tremor on its accelerometer and gyro before ``until_s`` (the
    walker standing, phone in hand: 10-30x the sensors' noise, as the independent log's
    standing start shows)."""
    a, g = sim.accel, sim.gyro
    acc = SpecificForce(a.t_s, a.f_m_s2 + _shake(a.t_s - a.t_s[0], accel_m_s2, until_s, seed),
                        a.sigma_m_s2)
    gyr = AngularRate(g.t_s, g.w_rad_s + _shake(g.t_s - g.t_s[0], np.radians(gyro_deg_s),
                                                until_s, seed + 1), g.sigma_rad_s)
    return replace(sim, accel=acc, gyro=gyr)


@pytest.fixture
def with_tremor():
    """:func:`_with_tremor`: a simulated log with hand tremor on its standing start."""
    return _with_tremor
