"""Camera clock offset and camera_from_device recovered from rotations (oracle: the simulator)."""

from __future__ import annotations

import numpy as np

from fusion_core.rotation import exp_so3, log_so3
from pipeline.simulate.walk import SimulationOptions, simulate
from pipeline.stages.timesync import estimate

max_offset_error_s = 0.02
max_camera_from_device_error_deg = 1.0
#: the phone's rear camera: x = device x, y = -device y, z = -device z
PHONE_CAMERA_FROM_DEVICE = np.diag([1.0, -1.0, -1.0])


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
