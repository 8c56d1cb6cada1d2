"""Rotations on SO(3) (vectorised) and the paper's up-vector / heading split.

Frames: world = local ENU; device = Android convention (x right, y up the screen, z out of it).
``world_from_device`` maps device coordinates to world coordinates.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

#: standard gravity, m/s^2 (g_w = (0, 0, -G) in ENU)
G = 9.81


def skew(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """[w]_x for w of shape (..., 3)."""
    w = np.asarray(w, dtype=float)
    z = np.zeros(w.shape[:-1])
    return np.stack([
        np.stack([z, -w[..., 2], w[..., 1]], -1),
        np.stack([w[..., 2], z, -w[..., 0]], -1),
        np.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def exp_so3(w: ArrayLike) -> NDArray[np.float64]:
    """Rodrigues: rotation matrices (..., 3, 3) from rotation vectors (..., 3) in radians."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R: ArrayLike) -> NDArray[np.float64]:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3); angle in [0, pi]."""
    R = np.asarray(R, dtype=float)
    tr = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(tr)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sin(th)
    small = th < 1e-6
    scale = np.where(small, 0.5 + th**2 / 12.0, th / (2.0 * np.where(small, 1.0, s)))
    out = v * scale[..., None]
    # near pi: use the symmetric part
    near_pi = th > np.pi - 1e-4
    if np.any(near_pi):
        Rp = R[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - np.eye(3) * 0.0
        axis = np.sqrt(np.clip((np.diagonal(B, axis1=-2, axis2=-1) + 1.0) / 2.0, 0.0, None))
        # fix signs from the off-diagonals relative to the largest component
        idx = np.argmax(axis, axis=-1)
        for r in range(len(Rp)):
            i = idx[r]
            for j in range(3):
                if j != i and B[r, i, j] < 0:
                    axis[r, j] = -axis[r, j]
        out[near_pi] = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * th[near_pi][:, None]
    return out


def up_angles_from_accel(A: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The paper's accelerometer angle steps (Section 3.2), vectorised over (..., 3):

        theta = asin(Az / |A|) + pi/2
        phi   = pi/2 if Ax^2 + Ay^2 = 0 else acos(-Ax / sqrt(Ax^2 + Ay^2))
        phi   = 2 pi - phi if Ay > 0

    With the Android convention (a phone at rest reads A = +9.81 along its up axis) these are the
    spherical angles (polar theta, azimuth phi) of the *down* direction -A/|A| in device
    coordinates (DESIGN.md errata 5); see :func:`up_from_angles`.
    """
    A = np.asarray(A, dtype=float)
    n = np.linalg.norm(A, axis=-1)
    if np.any(~(n > 0)):
        raise ValueError("accelerometer vector of zero or undefined length")
    theta = np.arcsin(np.clip(A[..., 2] / n, -1, 1)) + np.pi / 2
    rxy = np.hypot(A[..., 0], A[..., 1])
    phi = np.where(rxy > 0, np.arccos(np.clip(-A[..., 0] / np.where(rxy > 0, rxy, 1), -1, 1)),
                   np.pi / 2)
    phi = np.where(A[..., 1] > 0, 2 * np.pi - phi, phi)
    return theta, phi


def up_from_angles(theta: ArrayLike, phi: ArrayLike) -> NDArray[np.float64]:
    """Device-frame up vector from the paper's (theta, phi): minus the unit vector with polar
    angle theta and azimuth phi (the down direction)."""
    theta = np.asarray(theta, dtype=float)
    phi = np.asarray(phi, dtype=float)
    return -np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def rz(angle: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def ry(angle: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def world_from_device_angles(
    theta: ArrayLike, phi: ArrayLike, rho: ArrayLike
) -> NDArray[np.float64]:
    """Eq. 3 read so that it agrees with the angle steps (errata 5):

        world_from_device = Rz(rho) Ry(pi - theta) Rz(-phi)

    whose transpose maps world up e_z to :func:`up_from_angles` (theta, phi); rho is the heading.
    (The printed Rz(rho) Ry(phi) Rz(theta) swaps the roles of theta and phi.)
    """
    return rz(rho) @ ry(np.pi - np.asarray(theta, dtype=float)) @ rz(-np.asarray(phi, dtype=float))


def tilt_from_up(up_device: ArrayLike) -> NDArray[np.float64]:
    """The smallest rotation taking the device-frame up vector to world e_z (heading 0)."""
    u = np.asarray(up_device, dtype=float)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    ez = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, ez)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = u[..., 2:3]
    ang = np.arctan2(s, c)
    unit = np.where(s > 1e-12, axis / np.where(s > 1e-12, s, 1.0), np.array([1.0, 0.0, 0.0]))
    return exp_so3(unit * ang)


def heading_of(world_from_device: ArrayLike) -> NDArray[np.float64]:
    """rho in world_from_device = Rz(rho) tilt_from_up(R^T e_z); radians in (-pi, pi]."""
    R = np.asarray(world_from_device, dtype=float)
    up = R[..., 2, :]  # R^T e_z
    M = R @ np.swapaxes(tilt_from_up(up), -1, -2)
    return np.arctan2(M[..., 1, 0], M[..., 0, 0])


def quat_from_matrix(R: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternions (..., 4) = (w, x, y, z), w >= 0, of rotation matrices (..., 3, 3).

    Shepperd's method: the component of largest magnitude comes from the diagonal and the others
    from sums and differences of off-diagonal pairs divided by it, so it stays exact at 180
    degrees (e.g. a level camera looking due south), where signs taken from ``R - R'`` alone
    are lost.
    """
    R = np.asarray(R, dtype=float)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z: 1 + tr, 1 + R00 - R11 - R22, 1 - R00 + R11 - R22, ...
    four_q2 = np.stack([1.0 + tr, 1.0 + 2 * R[..., 0, 0] - tr, 1.0 + 2 * R[..., 1, 1] - tr,
                        1.0 + 2 * R[..., 2, 2] - tr], -1)
    k = np.argmax(four_q2, axis=-1)[..., None]  # the largest component
    big = np.sqrt(np.maximum(np.take_along_axis(four_q2, k, -1)[..., 0], 0.0)) / 2  # |q_k|
    f = 1.0 / (4.0 * big)
    r = {(i, j): R[..., i, j] for i in range(3) for j in range(3)}
    cand = np.stack([  # rows: chosen component w, x, y, z; columns: (w, x, y, z)
        np.stack([big, (r[2, 1] - r[1, 2]) * f, (r[0, 2] - r[2, 0]) * f,
                  (r[1, 0] - r[0, 1]) * f], -1),
        np.stack([(r[2, 1] - r[1, 2]) * f, big, (r[0, 1] + r[1, 0]) * f,
                  (r[0, 2] + r[2, 0]) * f], -1),
        np.stack([(r[0, 2] - r[2, 0]) * f, (r[0, 1] + r[1, 0]) * f, big,
                  (r[1, 2] + r[2, 1]) * f], -1),
        np.stack([(r[1, 0] - r[0, 1]) * f, (r[0, 2] + r[2, 0]) * f,
                  (r[1, 2] + r[2, 1]) * f, big], -1),
    ], -2)
    q = np.take_along_axis(cand, k[..., None], -2)[..., 0, :]
    q = np.where(q[..., :1] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)



def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Angles to (-pi, pi]."""
    a = np.asarray(a, dtype=float)
    return a - 2 * np.pi * np.floor((a + np.pi) / (2 * np.pi))


@njit(cache=True)
def compose_sequence(R0: NDArray[np.float64], inc: NDArray[np.float64]) -> NDArray[np.float64]:
    """R[0] = R0, R[k+1] = R[k] inc[k] (sequential composition), re-orthonormalised every 1000
    steps so long products stay rotations."""
    n = inc.shape[0] + 1
    out = np.empty((n, 3, 3))
    out[0] = R0
    for i in range(1, n):
        out[i] = out[i - 1] @ inc[i - 1]
        if i % 1000 == 0:
            u, _, vt = np.linalg.svd(out[i])
            out[i] = u @ vt
    return out


def interpolate_rotations(t_nodes: NDArray[np.float64], R: NDArray[np.float64],
                          t: ArrayLike) -> NDArray[np.float64]:
    """Rotations (n, 3, 3) at times t (s) on the geodesic between the bracketing nodes,
    R_k Exp(w Log(R_k^T R_k+1)), w = (t - t_k) / (t_k+1 - t_k) clipped to [0, 1]."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    k = np.clip(np.searchsorted(t_nodes, t, side="right") - 1, 0, t_nodes.size - 2)
    dt = t_nodes[k + 1] - t_nodes[k]
    frac = np.where(dt > 0, np.clip((t - t_nodes[k]) / np.where(dt > 0, dt, 1.0), 0.0, 1.0),
                    0.0)
    rel = log_so3(np.swapaxes(R[k], -1, -2) @ R[k + 1])
    return R[k] @ exp_so3(rel * frac[:, None])
