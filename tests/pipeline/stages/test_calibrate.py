"""Sensor calibration (paper Section 3.3, eq. 4, Table 2): estimation, file round trip, bad
input."""

from __future__ import annotations

import math
import tomllib
from types import SimpleNamespace

import numpy as np
import pytest

from fusion_core.rotation import G, exp_so3
from pipeline.errors import BadInputError
from pipeline.simulate.static import simulate_static_poses
from pipeline.stages.calibrate import (
    TABLE2,
    Calibration,
    detect_static_segments,
    estimate,
    read_calibration,
    run,
    write_calibration,
)

max_scale_error = 1e-3
max_accel_offset_error_m_s2 = 0.01
max_gyro_offset_error_rad_s = 1e-4
max_segment_edge_error_s = 1.5  # detected segments lie inside the true holds, shrunk < this
round_trip_tol = 1e-12
max_rms_residual_m_s2 = 0.01
max_noise_sd_error = 0.2  # relative error of the measured static noise SD vs the simulated one
max_rate_integration_error = 1e-3  # rectangle rule at 1 kHz, |R - R_true| elementwise


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_estimate_recovers_table2(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ta, a, tg, w, truth = simulate_static_poses(rng, t0_s=1.7e9)
    cal, report = estimate(ta, a, tg, w)

    assert len(report.static_segments) == 8
    assert report.poses_used == 8
    assert report.distinct_orientations == 8
    for (d0, d1), (h0, h1) in zip(report.static_segments, truth["static_intervals_s"],
                                  strict=True):
        assert h0 <= d0 < h0 + max_segment_edge_error_s
        assert h1 - max_segment_edge_error_s < d1 <= h1
    np.testing.assert_allclose(cal.accel_scale, TABLE2.accel_scale, rtol=0,
                               atol=max_scale_error)
    np.testing.assert_allclose(cal.accel_offset_m_s2, TABLE2.accel_offset_m_s2, rtol=0,
                               atol=max_accel_offset_error_m_s2)
    np.testing.assert_allclose(cal.gyro_offset_rad_s, TABLE2.gyro_offset_rad_s, rtol=0,
                               atol=max_gyro_offset_error_rad_s)
    assert report.accel_rms_residual_m_s2 < max_rms_residual_m_s2
    assert report.gyro_samples > 0
    assert report.warnings == []
    # Table 3 analogue: the static noise SD per axis (raw units; scale ~1)
    np.testing.assert_allclose(report.accel_sigma_m_s2, 0.03, rtol=max_noise_sd_error)
    np.testing.assert_allclose(report.gyro_sigma_rad_s, np.deg2rad(0.055),
                               rtol=max_noise_sd_error)
    # the calibrated static readings have length g
    sel = (ta >= report.static_segments[0][0]) & (ta <= report.static_segments[0][1])
    assert abs(np.linalg.norm(cal.apply_accel(a[sel]).mean(axis=0)) - G) < max_rms_residual_m_s2


def test_simulator_is_physical() -> None:
    """Noise-free and uncalibrated, the simulator reads g at rest and its rates integrate to the
    pose changes (w_body = vee(R^T dR/dt))."""
    rng = np.random.default_rng(7)
    ta, a, tg, w, truth = simulate_static_poses(rng, accel_sigma=0.0, gyro_sigma=0.0,
                                                calibration=Calibration(), gyro_hz=1000.0)
    R = truth["world_from_device"]
    for (h0, h1), u, Rk in zip(truth["static_intervals_s"], truth["up_device"], R, strict=True):
        sel = (ta >= h0) & (ta < h1)
        np.testing.assert_allclose(a[sel], np.broadcast_to(G * u, a[sel].shape), atol=1e-9)
        np.testing.assert_allclose(Rk.T @ [0.0, 0.0, 1.0], u, atol=1e-12)
    # integrate the body rate over each move on SO(3): R_{k+1} = R_k prod exp(w dt)
    dt = tg[1] - tg[0]
    for k in range(len(R) - 1):
        holds = truth["static_intervals_s"]
        sel = (tg >= holds[k][1]) & (tg < holds[k + 1][0])
        Rt = R[k].copy()
        for E in exp_so3(w[sel] * dt):
            Rt = Rt @ E
        assert np.max(np.abs(Rt - R[k + 1])) < max_rate_integration_error


def test_too_few_poses() -> None:
    ta, a, tg, w, _ = simulate_static_poses(np.random.default_rng(4), poses=5)
    with pytest.raises(BadInputError, match=r"need >= 6 static poses in different orientations,"
                                            r" found 5"):
        estimate(ta, a, tg, w)


def test_repeated_orientation_is_not_a_new_pose() -> None:
    """Eight still segments but the phone went back to the same four faces."""
    rng = np.random.default_rng(5)
    ta, a, tg, w, _ = simulate_static_poses(rng, poses=4)
    period = ta[-1] + 1.0
    ta2, a2 = np.concatenate([ta, ta + period]), np.vstack([a, a[::-1]])
    tg2, w2 = np.concatenate([tg, tg + period]), np.vstack([w, w[::-1]])
    with pytest.raises(BadInputError, match="found 4"):
        estimate(ta2, a2, tg2, w2)


def test_detector_sees_a_slow_steady_turn() -> None:
    """A steady 1 deg/s turn about the up axis keeps |a| and the gyro constant; the bias check
    still calls it motion."""
    rng = np.random.default_rng(6)
    hz = 100.0
    t = np.arange(0.0, 30.0, 1 / hz)
    a = np.array([0.0, 0.0, G]) + rng.normal(0, 0.03, (t.size, 3))
    w = rng.normal(0, 1e-3, (t.size, 3))
    turning = (t >= 10.0) & (t < 20.0)
    w[turning, 2] += np.deg2rad(1.0)
    segs = detect_static_segments(t, a, t, w)
    assert len(segs) == 2
    assert segs[0][1] <= 10.0 and segs[1][0] >= 20.0


def test_run_on_a_log_object(tmp_path) -> None:
    ta, a, tg, w, _ = simulate_static_poses(np.random.default_rng(8))
    log = SimpleNamespace(accelerometer=SimpleNamespace(t_s=ta, xyz=a),
                          gyroscope=SimpleNamespace(t_s=tg, xyz=w))
    out = tmp_path / "calibration.toml"
    report = run(log, out)
    assert report.poses_used == 8
    cal = read_calibration(out)
    np.testing.assert_allclose(cal.accel_scale, TABLE2.accel_scale, atol=max_scale_error)
    with pytest.raises(BadInputError, match="no accelerometer"):
        run(SimpleNamespace(accelerometer=None, gyroscope=None), tmp_path / "x.toml")
    assert not (tmp_path / "x.toml").exists()


# ------------------------------------------------------------------------------------------------
# calibration.toml


def _camera_cal() -> Calibration:
    R = exp_so3(np.array([0.3, -0.2, 1.1]))
    return Calibration(accel_scale=TABLE2.accel_scale, accel_offset_m_s2=TABLE2.accel_offset_m_s2,
                       gyro_offset_rad_s=TABLE2.gyro_offset_rad_s, camera_from_device=R,
                       time_offset_s=-0.123456789)


@pytest.mark.parametrize("cal", [TABLE2, _camera_cal(), Calibration()],
                         ids=["table2", "with_camera", "identity"])
def test_round_trip(tmp_path, cal: Calibration) -> None:
    path = tmp_path / "calibration.toml"
    write_calibration(cal, path)
    back = read_calibration(path)
    assert back.allclose(cal, atol=round_trip_tol)
    assert back.is_identity() == cal.is_identity()
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind

    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    expected = {"accelerometer": {"scale", "offset_m_s2"}, "gyroscope": {"offset_rad_s"}}
    if cal.camera_from_device is not None:
        expected["camera"] = {"camera_from_device", "time_offset_s"}
    assert {k: set(v) for k, v in doc.items()} == expected
    assert doc["accelerometer"]["scale"] == cal.accel_scale.tolist()
    assert doc["accelerometer"]["offset_m_s2"] == cal.accel_offset_m_s2.tolist()
    assert doc["gyroscope"]["offset_rad_s"] == cal.gyro_offset_rad_s.tolist()


def test_table2_file_text(tmp_path) -> None:
    path = tmp_path / "calibration.toml"
    write_calibration(TABLE2, path)
    lines = [ln.split("#")[0].strip() for ln in path.read_text().splitlines()]
    lines = [ln for ln in lines if ln]
    assert lines == ["[accelerometer]", "scale = [1.0023, 0.9904, 0.9888]",
                     "offset_m_s2 = [0.1149, 0.0889, 0.5064]", "[gyroscope]",
                     "offset_rad_s = [0.0019, -0.0032, 0.0017]"]


def test_write_is_atomic_and_refuses_invalid(tmp_path) -> None:
    path = tmp_path / "calibration.toml"
    write_calibration(TABLE2, path)
    before = path.read_bytes()
    bad = Calibration(accel_offset_m_s2=[math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="offset_m_s2"):
        write_calibration(bad, path)
    assert path.read_bytes() == before
    assert list(tmp_path.iterdir()) == [path]


def test_partial_and_empty_files(tmp_path, caplog) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text("[gyroscope]\noffset_rad_s = [0.001, 0, -0.002]\n")
    cal = read_calibration(path)
    np.testing.assert_array_equal(cal.accel_scale, np.ones(3))
    np.testing.assert_array_equal(cal.gyro_offset_rad_s, [0.001, 0.0, -0.002])
    path.write_text("")
    with caplog.at_level("WARNING", logger="pipeline.stages.calibration"):
        assert read_calibration(path).is_identity()
    assert "empty" in caplog.text


GOOD_ACCEL = "[accelerometer]\nscale = [1.0, 1.0, 1.0]\n"
BAD_FILES = {
    "unknown_key": (GOOD_ACCEL + "offset = [0, 0, 0]\n", r"accelerometer\.offset.*unknown key"),
    "unknown_section": ("[magnetometer]\nscale = [1, 1, 1]\n", "magnetometer"),
    "top_level_key": ("scale = [1, 1, 1]\n", "scale"),
    "wrong_length": ("[accelerometer]\nscale = [1.0, 1.0]\n", "3 numbers"),
    "string_value": ("[gyroscope]\noffset_rad_s = ['0', 0, 0]\n", "3 numbers"),
    "scale_zero": ("[accelerometer]\nscale = [0.0, 1.0, 1.0]\n", r"0\.5 <= scale <= 2"),
    "scale_far_from_1": ("[accelerometer]\nscale = [1.0, 9.81, 1.0]\n", "scale"),
    "nan": ("[accelerometer]\noffset_m_s2 = [nan, 0.0, 0.0]\n", "non-finite"),
    "inf_gyro": ("[gyroscope]\noffset_rad_s = [0.0, inf, 0.0]\n", "non-finite"),
    "accel_offset_in_mg": ("[accelerometer]\noffset_m_s2 = [114.9, 0, 0]\n", "m/s\\^2"),
    "gyro_offset_in_deg": ("[gyroscope]\noffset_rad_s = [0.0, 0.0, 0.6]\n", "rad/s"),
    "camera_not_rotation": ("[camera]\ncamera_from_device = [[1,0,0],[0,1,0],[0,0,2]]\n",
                            "not a rotation"),
    "camera_not_3x3": ("[camera]\ncamera_from_device = [[1,0,0],[0,1,0]]\n", "3 rows"),
    "time_offset_string": ("[camera]\ntime_offset_s = '0.2'\n", "time_offset_s"),
    "syntax_error": (GOOD_ACCEL + "offset_m_s2 = [0.1, 0.2\n", r"TOML syntax error.*line"),
}


@pytest.mark.parametrize("text,match", BAD_FILES.values(), ids=BAD_FILES.keys())
def test_bad_calibration_file(tmp_path, text: str, match: str) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(BadInputError, match=match) as e:
        read_calibration(path)
    assert "calibration.toml" in str(e.value)
    assert "\n" not in str(e.value)


def test_non_utf8_file(tmp_path) -> None:
    path = tmp_path / "calibration.toml"
    path.write_bytes(b"[accelerometer]\n# caf\xe9\nscale = [1.0, 1.0, 1.0]\n")
    with pytest.raises(BadInputError, match="UTF-8") as e:
        read_calibration(path)
    assert "calibration.toml" in str(e.value)
    assert "line 2" in str(e.value)


def test_missing_file(tmp_path) -> None:
    with pytest.raises(BadInputError, match="nope.toml"):
        read_calibration(tmp_path / "nope.toml")


def test_poses_that_never_excite_an_axis() -> None:
    """Six orientations all with z level (the phone stood on its edges): gamma is unobservable."""
    rng = np.random.default_rng(9)
    hz, hold_s = 100.0, 5.0
    ts, xs, segs = [], [], []
    for k, ang in enumerate(np.deg2rad(np.arange(0.0, 360.0, 60.0))):
        t = k * 2 * hold_s + np.arange(0.0, hold_s, 1 / hz)
        f = G * np.array([np.cos(ang), np.sin(ang), 0.0])
        ts.append(t)
        xs.append(f + rng.normal(0, 0.03, (t.size, 3)))
        segs.append((t[0], t[-1]))
    with pytest.raises(BadInputError, match="do not determine"):
        estimate(np.concatenate(ts), np.vstack(xs), None, None, segments=segs)
