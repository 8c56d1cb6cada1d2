"""The fuse stage on simulated logs: accuracy against the truth (loose bars; the tight ones
live in benchmarks/bench_fusion.py)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_core.rotation import heading_of
from pipeline.simulate.walk import SimulationOptions, simulate
from pipeline.stages.fuse import FuseOptions, fuse_local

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


#: headings given at 0.5 Hz with 2 degrees each (as the georeferenced SfM cameras give them)
given_heading_sigma_deg = 2.0
given_heading_max_error_deg = 1.5


def test_given_headings_replace_the_motion_fit_and_hold_the_track():
    """Headings as constant nodes (the run's second fusion with the SfM cameras' headings):
    the fused heading follows them all along, and the track is at least as good as with the
    heading from motion."""
    from fusion_core import Headings

    sim = simulate(SimulationOptions(scenario="walk", duration_s=60.0, seed=7))
    ref = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    t = np.arange(1.0, 59.0, 2.0)
    ti = np.searchsorted(sim.truth_t_s, t)
    rng = np.random.default_rng(7)
    true_h = heading_of(sim.truth_world_from_device[ti])
    given = Headings(t, true_h + np.radians(given_heading_sigma_deg) * rng.normal(size=t.size),
                     np.full(t.size, np.radians(given_heading_sigma_deg)))
    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions(), headings=given,
                     headings_source="test headings")
    assert res.report["heading"]["source"] == "test headings"
    assert res.report["heading"]["constant_nodes"] == t.size
    ri = np.searchsorted(res.t_unix_s, t)
    err = np.degrees(np.angle(np.exp(1j * (heading_of(res.world_from_device[ri]) - true_h))))
    assert np.sqrt(np.mean(err**2)) < given_heading_max_error_deg
    rmse, _ = _rmse_at_fixes(sim, res)
    rmse_ref, _ = _rmse_at_fixes(sim, ref)
    assert rmse <= 1.05 * rmse_ref


def test_geotags_join_the_gnss_fixes_in_time_order():
    from pipeline.io import GnssFixes
    from pipeline.stages.fuse import with_geotags

    n = 5
    g = GnssFixes(np.arange(n, dtype=float), np.full(n, 55.7), np.full(n, 13.19),
                  np.full(n, 50.0), np.full(n, 4.0), np.full(n, 6.0), np.full(n, np.nan),
                  np.full(n, np.nan), "log")
    tags = {"t_s": [2.5, 0.5, 3.0, float("nan")], "lat_deg": [55.70001, 55.70002, 55.7, 55.7],
            "lon_deg": [13.19, 13.19, 13.19, 13.19], "h_m": [51.0, float("nan"), 50.0, 50.0],
            "accuracy_m": [5.0, 5.0, 5.0, 5.0]}
    m = with_geotags(g, tags)
    # the tag at a fix's own time (3.0) and the one without a time are left out
    assert m.t_s.tolist() == [0.0, 0.5, 1.0, 2.0, 2.5, 3.0, 4.0]
    assert np.all(np.diff(m.t_s) > 0)
    assert m.lat_deg[1] == 55.70002 and np.isnan(m.h_m[1]) and m.horizontal_accuracy_m[4] == 5.0
    assert "2 photo geotags" in m.source
    assert with_geotags(g, None) is g


def test_good_log_has_no_warnings_and_a_jump_is_reported():
    """No silent wrong answers: a clean simulated walk fuses without a warning; the same walk
    whose fixes jump 40 m for its second half (a datum or multipath step the IMU contradicts)
    is reported as disagreeing with its fixes."""
    sim = simulate(SimulationOptions(scenario="walk", duration_s=60.0, seed=9))
    good = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    assert good.report["warnings"] == []
    assert good.report["track_agrees_with_fixes"] is True
    half = sim.gnss.t_s > 30.0
    sim.gnss.enu_m[half, 0] += 40.0
    bad = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    assert bad.report["track_agrees_with_fixes"] is False
    assert any("position fixes" in w for w in bad.report["warnings"])
    # the counts come from the mask the result carries
    assert bad.report["gnss_fixes_rejected_3d"] == int(bad.fix_rejected.sum())



def test_many_true_outliers_are_not_called_a_divergence():
    """A walk whose GNSS holds 15 % outliers (no standing start, drifting IMU biases) fuses
    well: the fusion rejects exactly the moved fixes and the track agrees with the rest.  That
    is more than the 10 % the check allows, so the report says so, once, with the counts the
    summary and report.html show, but its status is "many fixes rejected", not "diverged"."""
    from pipeline.outputs.report import fix_counts
    from pipeline.stages.fuse_types import FusionStatus

    sim = simulate(SimulationOptions(
        scenario="walk", seed=4, outlier_fraction=0.15, start_still_s=0.0,
        accel_bias_m_s2=(0.05, -0.03, 0.02), gyro_bias_rad_s=tuple(np.radians([0.03, -0.02, 0.01])),
        accel_bias_rw=0.002, gyro_bias_rw=2e-5))
    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    rep = res.report
    assert res.status is FusionStatus.MANY_REJECTED
    assert rep["converged"] is True and rep["track_agrees_with_fixes"] is False
    rejected, checked = fix_counts(rep)
    assert rejected == int(res.fix_rejected.sum()) == rep["gnss_fixes_rejected_3d"]
    n_out = int(sim.gnss_outlier.sum())
    assert rejected / checked > 0.10 and n_out / checked > 0.10
    # the rejected fixes are the moved ones (at most one either way)
    assert int(np.sum(res.fix_rejected & ~sim.gnss_outlier)) <= 1
    assert int(np.sum(~res.fix_rejected & sim.gnss_outlier)) <= 1
    share = [w for w in rep["warnings"] if "rejected as outliers" in w]
    assert len(share) == 1 and share[0].startswith(f"{rejected} of {checked} ")
    assert not any("diverged" in w for w in rep["warnings"])
    truth = np.column_stack([np.interp(sim.gnss.t_s, sim.truth_t_s, sim.truth_enu_m[:, k])
                             for k in range(3)])
    x = np.column_stack([np.interp(sim.gnss.t_s, res.t_unix_s, res.enu_m[:, k])
                         for k in range(3)])
    raw = float(np.sqrt(np.mean(np.sum((sim.gnss.enu_m - truth) ** 2, axis=1))))
    assert float(np.sqrt(np.mean(np.sum((x - truth) ** 2, axis=1)))) < 0.3 * raw

#: residuals the result carries are the fix minus the track interpolated at the fix's time:
#: equal to float rounding
residual_atol_m = 1e-9


def _inputs(duration_s: float = 10.0, seed: int = 1):
    import pymap3d

    from pipeline.io import GnssFixes
    from pipeline.stages.fuse import FusionInputs

    sim = simulate(SimulationOptions(scenario="stationary", duration_s=duration_s, seed=seed))
    t0 = 1.78e9
    lat, lon, h = pymap3d.enu2geodetic(*sim.gnss.enu_m.T, -32.0, 115.9, 20.0)
    n = sim.gnss.t_s.size
    gnss = GnssFixes(sim.gnss.t_s + t0, lat, lon, h, np.full(n, 2.0), np.full(n, 3.0),
                     np.full(n, np.nan), np.full(n, np.nan), "test")
    return FusionInputs(accel=(sim.accel.t_s + t0, sim.accel.f_m_s2),
                        gyro=(sim.gyro.t_s + t0, sim.gyro.w_rad_s), gnss=gnss)


def test_fusion_inputs_are_a_dataclass_with_the_run_s_extras():
    streams = _inputs()
    assert streams.magnetometer is None and streams.orientation is None
    tags = {"t_s": [], "lat_deg": [], "lon_deg": [], "h_m": [], "accuracy_m": []}
    more = streams.with_extras(geotags=tags)
    assert more.geotags is tags and more.gyro is streams.gyro and streams.geotags is None


def test_engine_and_status_are_enums_with_the_report_strings():
    from pipeline.stages.fuse import (
        FUSE_MODES,
        FusionEngine,
        FusionMode,
        FusionStatus,
        fuse_streams,
    )

    assert FUSE_MODES == ("default", "blocks", "paper") == tuple(FusionMode)
    streams = _inputs()
    inertial = fuse_streams(streams, FuseOptions())
    assert inertial.engine is FusionEngine.INERTIAL
    assert inertial.report["engine"] == FusionEngine.INERTIAL
    assert inertial.status is FusionStatus(inertial.report["status"])
    blocks = fuse_streams(streams, FuseOptions(mode=FusionMode.BLOCKS.value))
    assert blocks.engine is FusionEngine.BLOCKS
    assert blocks.report["engine"].startswith(FusionEngine.BLOCKS)
    assert "status" not in blocks.report  # report.json as before: the blocks report none
    assert blocks.status is (FusionStatus.OK if blocks.report["converged"]
                             else FusionStatus.NOT_CONVERGED)
    for res in (inertial, blocks):
        n = res.fix_t_unix_s.size
        assert res.fix_enu_m.shape == res.fix_sigma_m.shape == res.fix_residual_m.shape == (n, 3)
        track = np.column_stack([np.interp(res.fix_t_unix_s, res.t_unix_s, res.enu_m[:, k])
                                 for k in range(3)])
        inside = np.isfinite(res.fix_residual_m[:, 0])
        assert inside.any()
        np.testing.assert_allclose(res.fix_residual_m[inside], (res.fix_enu_m - track)[inside],
                                   atol=residual_atol_m)


def test_a_cached_fusion_is_the_fusion(tmp_path):
    from pipeline.cache import StageCache
    from pipeline.project import Project
    from pipeline.stages.fuse import fuse_cached

    streams = _inputs()
    cache = StageCache(tmp_path / "cache")
    first = fuse_cached(Project(tmp_path), streams, FuseOptions(), cache, digest=["log"])
    again = fuse_cached(Project(tmp_path), streams, FuseOptions(), cache, digest=["log"])
    assert cache.hits == ["fusion"]
    for a in ("t_unix_s", "enu_m", "fix_rejected", "fix_enu_m", "fix_sigma_m",
              "fix_residual_m"):
        np.testing.assert_array_equal(getattr(again, a), getattr(first, a))
    assert (again.engine, again.status) == (first.engine, first.status)
    assert again.report == first.report


def test_heading_within_its_sigma_after_a_poor_first_smoothing_pass():
    """A walk with 10 % outliers, three of them in the standing start (seed 4): the smoothing's
    first pass (the chosen kernel with its widened prior) starts far off, and three
    Gauss-Newton passes left the heading 3-4 sigma off along the whole log (-16.8 degrees,
    sigma 3.8, at the start); run to convergence it lies within 2 sigma everywhere."""
    sim = simulate(SimulationOptions(scenario="walk", outlier_fraction=0.1, seed=4))
    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    i = np.clip(np.searchsorted(sim.truth_t_s, res.t_unix_s), 0, sim.truth_t_s.size - 1)
    d = heading_of(res.world_from_device) - heading_of(sim.truth_world_from_device[i])
    err = np.abs(np.angle(np.exp(1j * d)))
    assert res.report["heading"]["resolved"]
    assert np.max(err / res.heading_sigma_rad) < 2.0
    assert not any("Gauss-Newton" in w for w in res.report.get("warnings") or [])


def test_a_walker_standing_phone_in_hand_is_held_still_and_a_smooth_ride_is_not(with_tremor):
    """The inertial engine's near-zero-velocity nodes: a walk whose standing start shakes
    with hand tremor (the strict rest test sees none) gets them, with the heading within 3 of
    its sigmas; a smooth constant-velocity cruise (no steps, GNSS moving) never does."""
    sim = with_tremor(simulate(SimulationOptions(scenario="walk", duration_s=90.0, seed=7)),
                      until_s=5.0)
    res = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions())
    nodes = res.report["constant_nodes"]
    assert nodes["zero_velocity"] == 0 and nodes["hand_held_still"] >= 40
    ti = min(int(np.searchsorted(sim.truth_t_s, res.t_unix_s[-1])), sim.truth_t_s.size - 1)
    err = np.degrees(np.angle(np.exp(1j * (heading_of(res.world_from_device[-1])
                                           - heading_of(sim.truth_world_from_device[ti])))))
    assert abs(err) < 3 * res.report["heading"]["sigma_deg_end"]
    off = fuse_local(sim.gnss, sim.accel, sim.gyro, FuseOptions(hand_held_still=False))
    assert off.report["constant_nodes"]["hand_held_still"] == 0
    cruise = simulate(SimulationOptions(scenario="cruise", duration_s=60.0, seed=1))
    res = fuse_local(cruise.gnss, cruise.accel, cruise.gyro, FuseOptions())
    assert res.report["constant_nodes"]["hand_held_still"] == 0
    assert res.report["constant_nodes"]["zero_velocity"] == 0
