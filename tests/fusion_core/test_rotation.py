"""SO(3) helpers and the paper's up-vector angles (errata 5)."""

from __future__ import annotations

import numpy as np

from fusion_core.rotation import (
    exp_so3,
    heading_of,
    log_so3,
    quat_from_matrix,
    rz,
    tilt_from_up,
    up_angles_from_accel,
    up_from_angles,
    world_from_device_angles,
)

angle_tol = 1e-9


def random_rotations(rng, n):
    return exp_so3(rng.normal(0, 1.5, (n, 3)))


def test_exp_log_round_trip(rng):
    w = rng.normal(0, 1.0, (200, 3))
    w = w[np.linalg.norm(w, axis=1) < 3.0]
    assert np.allclose(log_so3(exp_so3(w)), w, atol=1e-9)


def test_paper_angle_steps_recover_the_device_up_vector(rng):
    # errata 5: random R, f = R^T (0, 0, 9.81); the angle steps give R^T e_z
    R = random_rotations(rng, 500)
    f = np.einsum("nji,j->ni", R, [0.0, 0.0, 9.81])
    theta, phi = up_angles_from_accel(f)
    assert np.all((theta >= 0) & (theta <= np.pi)) and np.all((phi >= 0) & (phi < 2 * np.pi))
    up = up_from_angles(theta, phi)
    assert np.allclose(up, R[:, 2, :], atol=angle_tol)
    # and eq. 3, read consistently, maps world up back onto it for any heading
    rho = rng.uniform(0, 2 * np.pi, theta.size)
    W = world_from_device_angles(theta, phi, rho)
    assert np.allclose(W[:, 2, :], up, atol=angle_tol)


def test_heading_split(rng):
    R = random_rotations(rng, 100)
    up = R[:, 2, :]
    rho = heading_of(R)
    assert np.allclose(rz(rho) @ tilt_from_up(up), R, atol=1e-9)


def test_quaternion_is_unit_and_matches(rng):
    R = random_rotations(rng, 50)
    q = quat_from_matrix(R)
    w, x, y, z = q.T
    R2 = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)
    assert np.allclose(R2, R, atol=1e-9)
