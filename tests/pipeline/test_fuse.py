"""The fuse stage on simulated logs: accuracy against the truth (loose bars; the tight ones
live in benchmarks/bench_fusion.py)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core.rotation import heading_of
from pipeline.fuse import FuseOptions, fuse_local
from pipeline.simulate import SimulationOptions, simulate

stationary_max_ratio_to_raw = 0.4
walk_max_ratio_to_raw = 0.35
walk_max_heading_error_deg = 10.0


def _rmse_at_fixes(sim, res):
    tg = sim.gnss.t_s
    est = np.column_stack([np.interp(tg, res.t_unix_s, res.enu_m[:, k]) for k in range(3)])
    ref = np.column_stack([np.interp(tg, sim.truth_t_s, sim.truth_enu_m[:, k])
                           for k in range(3)])
    raw = np.sqrt(np.mean(np.sum((sim.gnss.enu_m - ref) ** 2, axis=1)))
    return np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))), raw


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_stationary(mode):
    sim = simulate(SimulationOptions(scenario="stationary", duration_s=30.0, seed=5))
    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions(mode=mode))
    rmse, raw = _rmse_at_fixes(sim, res)
    assert rmse < stationary_max_ratio_to_raw * raw
    assert res.report["heading"]["source"].startswith("none")


def test_walk_resolves_heading_from_motion():
    sim = simulate(SimulationOptions(scenario="walk", duration_s=90.0, seed=6))
    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    rmse, raw = _rmse_at_fixes(sim, res)
    assert rmse < walk_max_ratio_to_raw * raw
    ti = np.searchsorted(sim.truth_t_s, res.t_unix_s[-1])
    ti = min(ti, sim.truth_t_s.size - 1)
    err = np.degrees(np.angle(np.exp(1j * (heading_of(res.world_from_device[-1])
                                           - heading_of(sim.truth_world_from_device[ti])))))
    assert abs(err) < walk_max_heading_error_deg
    assert res.report["heading"]["source"].startswith("motion")
    # the default graph has far fewer rigid bodies than samples
    assert res.t_unix_s.size < 0.1 * (sim.accel.t_s.size + sim.gyro.t_s.size)
