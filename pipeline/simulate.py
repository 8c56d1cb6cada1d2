"""Simulated phones: ground truth and sensor streams with the paper's noise (Table 1)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion_core.graph import AngularRate, PositionFixes, SpecificForce
from fusion_core.rotation import G, exp_so3

#: Table 1 of the paper: one-sigma noise of the simulated sensors
TABLE1_GNSS_SIGMA_M = np.array([1.0, 1.0, 2.0])
TABLE1_ACCEL_SIGMA_M_S2 = 0.030
TABLE1_GYRO_SIGMA_RAD_S = float(np.deg2rad(0.055))


@dataclass
class SimulatedLog:
    """Sensor streams and the truth they were drawn from (world = ENU about the start)."""

    gnss: PositionFixes
    accel: SpecificForce
    gyro: AngularRate
    truth_t_s: NDArray[np.float64]
    truth_enu_m: NDArray[np.float64]
    truth_world_from_device: NDArray[np.float64]


def simulate_stationary(duration_s: float = 60.0, rng: np.random.Generator | None = None,
                        gnss_hz: float = 1.0, accel_hz: float = 100.0, gyro_hz: float = 200.0,
                        accel_phase_s: float = 0.0013, gyro_phase_s: float = 0.0) -> SimulatedLog:
    """The paper's Section 4.3 set-up: a phone lying still, Table 1 noise, no offsets.

    The phone lies tilted a little (a random orientation near face-up) at the ENU origin.  The
    accelerometer reads f = R^T (a - g_w) with a = 0, g_w = (0, 0, -9.81); the gyro reads 0 (the
    earth's rotation is below the noise).  Sensor clocks are offset by a few ms (phones sample
    each sensor on its own clock), so every sample is its own rigid body in the paper's graph.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    R = exp_so3(np.array([0.1, -0.05, 0.0]) + rng.normal(0, 0.05, 3)) @ exp_so3(
        np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
    tg = np.arange(0.0, duration_s, 1.0 / gnss_hz)
    ta = np.arange(accel_phase_s, duration_s, 1.0 / accel_hz)
    tw = np.arange(gyro_phase_s, duration_s, 1.0 / gyro_hz)
    gnss = PositionFixes(tg, rng.normal(0.0, TABLE1_GNSS_SIGMA_M, (tg.size, 3)),
                         TABLE1_GNSS_SIGMA_M, outlier_prob=0.05)
    f_true = R.T @ np.array([0.0, 0.0, G])
    accel = SpecificForce(ta, f_true + rng.normal(0, TABLE1_ACCEL_SIGMA_M_S2, (ta.size, 3)),
                          TABLE1_ACCEL_SIGMA_M_S2)
    gyro = AngularRate(tw, rng.normal(0, TABLE1_GYRO_SIGMA_RAD_S, (tw.size, 3)),
                       TABLE1_GYRO_SIGMA_RAD_S)
    t = np.unique(np.concatenate([tg, ta, tw]))
    return SimulatedLog(gnss, accel, gyro, t, np.zeros((t.size, 3)),
                        np.broadcast_to(R, (t.size, 3, 3)).copy())
