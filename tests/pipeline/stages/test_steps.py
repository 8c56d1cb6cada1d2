"""Step detection and the walking velocities of pedestrian dead reckoning
(pipeline.stages.steps)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion_core import Headings, PositionFixes
from fusion_core.rotation import heading_of
from pipeline.simulate.walk import SimulationOptions, simulate
from pipeline.stages.fuse import FuseOptions, fuse_local
from pipeline.stages.steps import (
    DEFAULT_STEP_LENGTH_M,
    detect_steps,
    step_velocities,
    walking_speed,
)

FS = 100.0


def _walk(rate_hz: float, duration_s: float = 30.0, seed: int = 0):
    """A phone held flat by a walker: gravity on z, a footfall peak per step on the norm (the
    step's fundamental and a harmonic), sensor noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / FS)
    w = 2 * np.pi * rate_hz * t
    bump = 2.0 * np.sin(w) + 0.6 * np.sin(2 * w + 0.5)
    f = np.column_stack([0.3 * np.sin(w / 2), 0.5 * np.cos(w), 9.81 + bump])
    return t, f + rng.normal(0.0, 0.1, f.shape)


@pytest.mark.parametrize("rate_hz", [1.5, 1.8, 2.2])
def test_a_walk_has_its_steps(rate_hz):
    t, f = _walk(rate_hz)
    steps = detect_steps(t, f)
    assert abs(steps.count - rate_hz * 30.0) <= 3
    assert steps.rate_hz == pytest.approx(rate_hz, rel=0.02)
    assert steps.walking.shape == (1, 2)
    assert steps.walking[0, 0] < 1.0 and steps.walking[0, 1] > 29.0
    speed = walking_speed(steps, np.arange(2.0, 28.0, 1.0))
    np.testing.assert_allclose(speed, DEFAULT_STEP_LENGTH_M * rate_hz, rtol=0.03)


def test_a_still_phone_has_no_steps():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 60.0, 1.0 / FS)
    f = np.array([0.2, -0.4, 9.8]) + rng.normal(0.0, 0.03, (t.size, 3))
    steps = detect_steps(t, f)
    assert steps.count == 0 and steps.walking.shape == (0, 2) and steps.rate_hz == 0.0


def test_a_smooth_drive_has_no_steps():
    # a car: slow accelerations and turns (0.02-0.2 Hz, up to 2.5 m/s^2), engine vibration
    # (30 Hz) and road noise
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 120.0, 1.0 / FS)
    f = np.column_stack([2.5 * np.sin(2 * np.pi * 0.05 * t), 1.5 * np.sin(2 * np.pi * 0.2 * t),
                         9.81 + 0.4 * np.sin(2 * np.pi * 30.0 * t)])
    f += rng.normal(0.0, 0.3, f.shape)
    assert detect_steps(t, f).count == 0


def test_a_pause_ends_the_walking_stretch():
    t1, f1 = _walk(1.8, 20.0)
    t = np.concatenate([t1, t1[-1] + 1.0 / FS + np.arange(0.0, 20.0, 1.0 / FS)])
    f = np.vstack([f1, np.tile([0.0, 0.0, 9.81], (t.size - t1.size, 1))])
    steps = detect_steps(t, f)
    assert steps.walking[-1, 1] < 24.0
    assert np.isnan(walking_speed(steps, [30.0, 35.0])).all()


def test_a_short_or_slow_stream_has_no_steps():
    t, f = _walk(1.8, 3.0)
    assert detect_steps(t, f).count == 0
    t, f = _walk(1.8)
    assert detect_steps(t[::20], f[::20]).count == 0  # 5 Hz: too slow to see a step in
    with pytest.raises(ValueError):
        detect_steps(t, f[:, :2])


def test_step_velocities_along_the_phones_forward_axis():
    t, f = _walk(2.0)
    steps = detect_steps(t, f)
    nodes = np.arange(0.0, 30.0, 0.1)
    # device y to the east, z up: the phone held flat, its top to the east
    R = np.tile(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                (nodes.size, 1, 1))
    sig = np.full(nodes.size, math.radians(2.0))
    v = step_velocities(steps, nodes, R, sig, 0.7)
    assert v.t_s.size >= 25 and np.all(np.isin(v.t_s, nodes))
    np.testing.assert_allclose(v.enu_m_s[:, 0], 1.4, rtol=0.03)
    np.testing.assert_allclose(v.enu_m_s[:, 1:], 0.0, atol=1e-9)
    s_expected = 1.4 * math.hypot(0.15, math.hypot(math.radians(2.0), math.radians(10.0)))
    np.testing.assert_allclose(v.sigma_m_s[:, 0], s_expected, rtol=0.05)
    assert np.all(v.sigma_m_s[:, 2] >= 100.0)  # the vertical is free
    # the heading unknown: no velocity
    none = step_velocities(steps, nodes, R, np.full(nodes.size, np.inf), 0.7)
    assert none.t_s.size == 0


def test_fusion_uses_the_steps_of_a_walk_with_poor_fixes_and_none_of_a_drive():
    walk = simulate(SimulationOptions(scenario="walk", seed=0))
    res = fuse_local(walk.gnss, walk.accel, walk.gyro, FuseOptions(mode="blocks"))
    part = res.report["steps"]
    # 3 m fixes bound the track: the steps are counted, not used
    assert part["detected"] > 150 and not part["used"]
    assert "bound the track" in part["why_unused"]
    # indoors: the same walk with 30 m fixes and a compass (10 deg, 1 Hz)
    poor = PositionFixes(walk.gnss.t_s, walk.gnss.enu_m, np.full_like(walk.gnss.sigma_m, 30.0))
    k = np.arange(0, walk.truth_t_s.size, max(1, int(walk.truth_t_s.size / 120)))
    compass = Headings(walk.truth_t_s[k], heading_of(walk.truth_world_from_device[k]),
                       np.full(k.size, math.radians(10.0)), 0.05)
    res = fuse_local(poor, walk.accel, walk.gyro, FuseOptions(mode="blocks"),
                     headings=compass)
    part = res.report["steps"]
    assert part["used"] and part["velocity_constant_nodes"] > 100
    assert part["step_length_m"] == DEFAULT_STEP_LENGTH_M
    assert res.report["constant_nodes"]["VelocityFixes"] >= part["velocity_constant_nodes"]
    off = fuse_local(poor, walk.accel, walk.gyro, FuseOptions(mode="blocks", steps=False))
    assert off.report["steps"] == {"used": False}
    drive = simulate(SimulationOptions(scenario="drive", seed=0))
    res = fuse_local(drive.gnss, drive.accel, drive.gyro, FuseOptions(mode="blocks"))
    assert res.report["steps"]["detected"] == 0 and not res.report["steps"]["used"]
