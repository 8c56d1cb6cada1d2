"""Camera clock offset and camera_from_device recovered from rotations (oracle: the simulator)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from fusion_core.rotation import exp_so3, log_so3
from pipeline.simulate.walk import SimulationOptions, simulate
from pipeline.stages.calibration import Calibration, write_calibration
from pipeline.stages.timesync import (
    PHONE_CAMERA_FROM_DEVICE,
    CameraFromDeviceSource,
    OffsetSource,
    TimeSync,
    estimate,
    synchronise,
)

max_offset_error_s = 0.02
max_camera_from_device_error_deg = 1.0


def test_offset_and_hand_eye(rng):
    sim = simulate(SimulationOptions(scenario="walk", seed=11, duration_s=70.0))
    C = exp_so3(np.radians([1.5, -2.0, 0.7])) @ PHONE_CAMERA_FROM_DEVICE
    offset = 3.217  # camera clock minus log clock
    t_log = np.arange(6.0, 64.0, 2.0)
    Rt = np.array([sim.truth_world_from_device[np.searchsorted(sim.truth_t_s, t)]
                   for t in t_log])
    sfm_from_world = exp_so3(rng.normal(0, 1, 3))  # SfM's arbitrary frame
    W = sfm_from_world @ Rt @ C.T
    # SfM rotation noise: 0.05 degrees
    W = W @ exp_so3(rng.normal(0, np.radians(0.05), (t_log.size, 3)))
    res = estimate(t_log + offset, W, sim.gyro)
    assert res is not None
    assert abs(res.time_offset_s - offset) < max_offset_error_s
    err = np.degrees(np.linalg.norm(log_so3(res.camera_from_device @ C.T)))
    assert err < max_camera_from_device_error_deg


# ------------------------------------------------------------------------ synchronise stage
def _walk_rotations(rng, offset_s: float):
    sim = simulate(SimulationOptions(scenario="walk", seed=11, duration_s=70.0))
    C = exp_so3(np.radians([1.5, -2.0, 0.7])) @ PHONE_CAMERA_FROM_DEVICE
    t_log = np.arange(6.0, 64.0, 2.0)
    Rt = np.array([sim.truth_world_from_device[np.searchsorted(sim.truth_t_s, t)]
                   for t in t_log])
    W = exp_so3(rng.normal(0, 1, 3)) @ Rt @ C.T
    return sim, t_log + offset_s, W


def test_synchronise_without_a_log_is_the_phone_default(tmp_path: Path) -> None:
    sync = synchronise(np.zeros(3), np.tile(np.eye(3), (3, 1, 1)), None, has_log=False,
                       calibration_path=tmp_path / "calibration.toml", search_s=10.0)
    assert sync.time_offset_s is None and sync.offset_source is OffsetSource.NOT_NEEDED
    assert sync.cfd_source is CameraFromDeviceSource.PHONE_DEFAULT
    # report.json's strings are the enums' values
    assert (sync.method, sync.cfd_method) == ("no log: not needed", "phone default")
    np.testing.assert_array_equal(sync.camera_from_device, PHONE_CAMERA_FROM_DEVICE)
    np.testing.assert_array_equal(sync.log_times(np.array([5.0])), [5.0])


def test_synchronise_reads_calibration_toml_when_there_is_no_estimate(tmp_path: Path) -> None:
    path = tmp_path / "calibration.toml"
    C = exp_so3(np.radians([0.0, 0.0, 90.0])) @ PHONE_CAMERA_FROM_DEVICE
    write_calibration(Calibration(camera_from_device=C, time_offset_s=1.5), path)
    # a log but no gyro: the file's offset and mounting
    sync = synchronise(np.array([10.0, 11.0]), np.tile(np.eye(3), (2, 1, 1)), None,
                       has_log=True, calibration_path=path, search_s=10.0)
    assert sync.time_offset_s == 1.5 and sync.method == "calibration.toml"
    assert sync.cfd_method == "calibration.toml"
    np.testing.assert_allclose(sync.camera_from_device, C, atol=1e-12)
    np.testing.assert_allclose(sync.log_times(np.array([10.0])), [8.5])
    # no file: an offset of 0 assumed, the phone default
    sync = synchronise(np.array([10.0, 11.0]), np.tile(np.eye(3), (2, 1, 1)), None,
                       has_log=True, calibration_path=tmp_path / "none.toml", search_s=10.0)
    assert (sync.time_offset_s, sync.method) == (0.0, "assumed 0 (no estimate)")


def test_synchronise_estimates_from_the_gyro(rng, tmp_path: Path) -> None:
    offset = 2.5
    sim, t_cam, W = _walk_rotations(rng, offset)
    sync = synchronise(t_cam, W, sim.gyro, has_log=True,
                       calibration_path=tmp_path / "calibration.toml", search_s=10.0)
    assert sync.offset_source is OffsetSource.ESTIMATED
    assert sync.cfd_source is CameraFromDeviceSource.HAND_EYE
    assert abs(sync.time_offset_s - offset) < max_offset_error_s
    assert sync.method.startswith("SfM relative rotations matched to the gyro (hand-eye")
    assert sync.cfd_method.startswith("hand-eye with the gyro (") and "photo pairs" in \
        sync.cfd_method


def test_up_from_a_photos_accelerometer_vector() -> None:
    """CoreMotion's reading (gravity down, g, device axes) to world up in camera axes: the
    pitch is the reading's whichever way the phone was turned; the turn about the screen
    normal is the one that matches the stored pixels' orientation flag."""
    default = TimeSync(None, OffsetSource.NOT_NEEDED, PHONE_CAMERA_FROM_DEVICE,
                       CameraFromDeviceSource.PHONE_DEFAULT)

    def up(a, orientation=1):
        return default.up_from_accelerometer(SimpleNamespace(accel_device_g=a,
                                                             orientation=orientation))

    tilt = np.sin(np.radians(10.0))
    # a phone lying face up reads (0, 0, -1): the rear camera looks straight down
    np.testing.assert_allclose(up((0.0, 0.0, -1.0)), [0.0, 0.0, -1.0], atol=1e-12)
    # held upright (portrait, top up: gravity along -y), its top tipped 10 degrees away from
    # the user (the screen toward the sky: gravity has a -z part): the camera looks 10
    # degrees down
    a = np.array([0.0, -np.cos(np.radians(10.0)), -tilt])
    np.testing.assert_allclose(up(a), [0.0, -np.cos(np.radians(10.0)), -tilt], atol=1e-12)
    # landscape either way round, the pixels stored upright (flag 1), the camera looking
    # 10 degrees up (screen toward the ground: gravity has a +z part): up has a +z part
    for x in (1.0, -1.0):
        u = up((x * np.cos(np.radians(10.0)), 0.0, tilt))
        np.testing.assert_allclose(u, [0.0, -np.cos(np.radians(10.0)), tilt], atol=1e-12)
    # the pixels stored sideways (flag 6: the image's up is the camera's -x)
    np.testing.assert_allclose(up((0.0, -1.0, 0.0), 6), [-1.0, 0.0, 0.0], atol=1e-12)
    assert up(None) is None and up((0.1, 0.0, 0.0)) is None  # none, or too short to say
    # an estimated or calibrated camera_from_device maps the device's up (minus the reading)
    C = exp_so3(np.radians([0.0, 0.0, 30.0]))
    cal = TimeSync(0.0, OffsetSource.CALIBRATION, C, CameraFromDeviceSource.CALIBRATION)
    np.testing.assert_allclose(
        cal.up_from_accelerometer(SimpleNamespace(accel_device_g=(0.0, -1.0, 0.0),
                                                  orientation=1)), C @ [0.0, 1.0, 0.0])

