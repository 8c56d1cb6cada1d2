"""A simulated calibration recording: a phone held still in several orientations (Section 3.3).

The phone (world = ENU, device = Android axes) rests in pose k for ``hold_s``, then turns to pose
k + 1 over ``move_s`` along the geodesic R(t) = R_k exp(s(t) v_k), with a minimum-jerk profile
s(u) = 10u^3 - 15u^4 + 6u^5, u = (t - t_start) / move_s, while being lifted by ``lift_m`` and
put down again.  The true readings are

    specific force  f = R^T (a - g_w),   g_w = (0, 0, -9.81)     (DESIGN errata 2)
    body rate       w = vee(R^T dR/dt) = s'(t) v_k

and the raw readings are those passed through the *inverse* of ``calibration`` (eq. 4):
raw_accel = (f - offset) / scale, raw_gyro = w - offset, plus white noise (Table 1).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion_core.rotation import G, exp_so3, log_so3, rz, tilt_from_up
from pipeline.stages.calibrate import TABLE2, Calibration

#: Table 1 of the paper: one-sigma white noise of the simulated sensors
TABLE1_ACCEL_SIGMA_M_S2 = 0.030
TABLE1_GYRO_SIGMA_RAD_S = float(np.deg2rad(0.055))

_S3 = 1.0 / np.sqrt(3.0)
#: device-frame up vectors: the six faces, ordered so no turn is 180 degrees, then two oblique
POSE_UPS = np.array([
    [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
    [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0],
    [_S3, _S3, _S3], [_S3, -_S3, -_S3],
])


def _pose_ups(rng: np.random.Generator, poses: int, jitter_rad: float) -> NDArray[np.float64]:
    ups = [u for u in POSE_UPS[:poses]]
    while len(ups) < poses:  # more poses than listed: random ones, no near-180-degree turn
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        if float(u @ ups[-1]) > -0.5:
            ups.append(u)
    out = []
    for u in ups:  # a hand does not place the phone exactly on a face
        u = exp_so3(rng.normal(0.0, jitter_rad, 3)) @ u
        out.append(u / np.linalg.norm(u))
    return np.array(out)


def simulate_static_poses(
    rng: np.random.Generator, *, poses: int = 8, hold_s: float = 10.0, move_s: float = 3.0,
    accel_hz: float = 100.0, gyro_hz: float = 200.0,
    accel_sigma: float = TABLE1_ACCEL_SIGMA_M_S2, gyro_sigma: float = TABLE1_GYRO_SIGMA_RAD_S,
    calibration: Calibration = TABLE2, t0_s: float = 0.0, lift_m: float = 0.1,
    jitter_deg: float = 3.0, gyro_phase_s: float = 0.0021,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
           dict[str, Any]]:
    """Raw accelerometer and gyro streams of a static-pose calibration recording.

    Parameters: rng the only source of randomness; poses >= 1 orientations (the first 8 are the
    six faces and two oblique ones, tilted by ~jitter_deg degrees); hold_s, move_s seconds; rates
    in Hz; accel_sigma m/s^2 and gyro_sigma rad/s white noise per axis; calibration the truth
    the raw data are distorted by (the inverse of eq. 4); t0_s start time, s; lift_m metres
    the phone is raised during each move.

    Returns (accel_t_s (n,), accel_raw (n, 3) m/s^2, gyro_t_s (m,), gyro_raw (m, 3) rad/s,
    truth) where truth holds ``calibration``, ``static_intervals_s`` [(t0, t1)] of each hold,
    ``up_device`` (poses, 3) and ``world_from_device`` (poses, 3, 3).
    """
    if poses < 1 or hold_s <= 0 or move_s <= 0 or accel_hz <= 0 or gyro_hz <= 0:
        raise ValueError("poses >= 1, hold_s > 0, move_s > 0, accel_hz > 0, gyro_hz > 0 required")
    ups = _pose_ups(rng, poses, np.deg2rad(jitter_deg))
    # R_0 with a random heading; R_{k+1} = R_k Q_k, Q_k = exp(angle * axis) exp(twist * u_{k+1})
    # maps u_{k+1} to u_k, so R_{k+1}^T e_z = Q_k^T u_k = u_{k+1} (the new up in the device frame)
    R = [rz(rng.uniform(-np.pi, np.pi)) @ tilt_from_up(ups[0])]
    v = []
    for k in range(poses - 1):
        axis = np.cross(ups[k + 1], ups[k])
        ang = np.arctan2(np.linalg.norm(axis), float(ups[k + 1] @ ups[k]))
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        Q = exp_so3(axis * ang) @ exp_so3(ups[k + 1] * rng.uniform(-0.5, 0.5))
        v.append(log_so3(Q))
        R.append(R[-1] @ exp_so3(v[-1]))  # exactly the end of the interpolated path
    Rk = np.array(R)
    vk = np.array(v).reshape(-1, 3)
    period = hold_s + move_s
    duration = poses * hold_s + (poses - 1) * move_s

    def motion(t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """True specific force (n, 3) m/s^2 and body rate (n, 3) rad/s at times t (from 0)."""
        k = np.minimum((t // period).astype(int), poses - 1)
        u = np.clip((t - k * period - hold_s) / move_s, 0.0, 1.0)  # 0 while holding
        moving = (t - k * period > hold_s) & (k < poses - 1)
        u = np.where(moving, u, 0.0)
        s = 10 * u**3 - 15 * u**4 + 6 * u**5
        ds_dt = (30 * u**2 - 60 * u**3 + 30 * u**4) / move_s
        kv = np.minimum(k, max(poses - 2, 0))
        vv = vk[kv] if poses > 1 else np.zeros((t.size, 3))
        Rt = Rk[k] @ exp_so3(s[:, None] * vv)  # world_from_device
        w_body = ds_dt[:, None] * vv  # R^T dR/dt = s' [v]x
        # lift p_z = lift (1 - cos 2 pi u) / 2  ->  a_z = lift 2 pi^2 / move^2 cos 2 pi u
        a_z = np.where(moving, lift_m * 2 * np.pi**2 / move_s**2 * np.cos(2 * np.pi * u), 0.0)
        a_minus_g = np.stack([np.zeros_like(a_z), np.zeros_like(a_z), a_z + G], axis=1)
        f = np.einsum("nji,nj->ni", Rt, a_minus_g)  # f = R^T (a - g_w)
        return f, w_body

    ta = np.arange(0.0, duration, 1.0 / accel_hz)
    tg = np.arange(gyro_phase_s, duration, 1.0 / gyro_hz)
    f_true, _ = motion(ta)
    _, w_true = motion(tg)
    cal = calibration
    accel_raw = (f_true - cal.accel_offset_m_s2) / cal.accel_scale  # inverse of eq. 4
    accel_raw += rng.normal(0.0, accel_sigma, accel_raw.shape)
    gyro_raw = w_true - cal.gyro_offset_rad_s
    gyro_raw += rng.normal(0.0, gyro_sigma, gyro_raw.shape)
    truth = {
        "calibration": cal,
        "static_intervals_s": [(t0_s + k * period, t0_s + k * period + hold_s)
                               for k in range(poses)],
        "up_device": ups,
        "world_from_device": Rk,
    }
    return ta + t0_s, accel_raw, tg + t0_s, gyro_raw, truth
