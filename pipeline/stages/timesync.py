"""Camera clock offset and camera_from_device from SfM and the gyro (rotation-only hand-eye).

SfM gives each photo's orientation in its own frame, W_i = world_from_camera.  The gyro,
integrated, gives the device's orientation G(t) up to a constant.  The relative rotations agree
through the fixed camera_from_device rotation C:

    camera_i_from_camera_j = W_i^T W_j = C (G(t_i)^T G(t_j)) C^T,    t_i = tau_i - offset,

with tau_i the photo's time on the camera clock and ``offset`` = camera clock minus log clock.
So their rotation vectors satisfy a_ij = C b_ij: for a trial offset, C is the orthogonal
Procrustes (Kabsch) fit of the b's onto the a's, and the misfit sum |a - C b|^2 is the cost.
The offset is searched on a grid over +-``search_s`` and refined by golden-section search.
Pairs of nearby photos carry the information (the phone's sway and turns between them); the fit
is trimmed (the worst quarter of the pairs left out) so a badly registered photo does not spoil
it.

:func:`synchronise` is the stage of ``fusemap run``: the estimate when the log's gyro and the
photos allow it, else calibration.toml, else the phone default; its :class:`TimeSync` says
which (:class:`OffsetSource`, :class:`CameraFromDeviceSource`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion_core.graph import AngularRate
from fusion_core.rotation import log_so3
from fusion_core.summarise import GyroTrack
from pipeline.stages.calibration import read_calibration

#: share of the photo pairs kept by the trimmed fit
TRIM_KEEP = 0.75
#: an estimate whose relative rotations misfit by more than this (RMS, degrees) is not used
MAX_RESIDUAL_DEG = 2.0
#: the fewest photos with a time for an estimate
MIN_PHOTOS = 4
#: the phone's rear camera: camera x = device x, y = -device y, z = -device z
PHONE_CAMERA_FROM_DEVICE = np.diag([1.0, -1.0, -1.0])
#: up in COLMAP camera axes of a photo taken level, per EXIF orientation flag (COLMAP's gravity
#: prior, negated)
FLAG_UP_CAMERA = {1: (0.0, -1.0, 0.0), 3: (0.0, 1.0, 0.0), 6: (-1.0, 0.0, 0.0),
                  8: (1.0, 0.0, 0.0)}
#: an accelerometer vector shorter than this (g) says nothing of the up
MIN_ACCEL_G = 0.5


def flag_up(meta: Any) -> tuple[float, float, float]:
    """The up of a photo's EXIF orientation flag, in camera axes (flag 1 when it has none)."""
    return FLAG_UP_CAMERA.get(meta.orientation, FLAG_UP_CAMERA[1])


def _quarter_turn(k: int) -> NDArray[np.float64]:
    """k quarter turns about the device's z axis (the screen normal)."""
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[k % 4]
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=float)


class OffsetSource(enum.StrEnum):
    """Where the camera clock offset came from (report.json's ``time_offset_method`` is the
    value, or the estimate's own description)."""

    NOT_NEEDED = "no log: not needed"
    CALIBRATION = "calibration.toml"
    ASSUMED_ZERO = "assumed 0 (no estimate)"
    ESTIMATED = "SfM relative rotations matched to the gyro"


class CameraFromDeviceSource(enum.StrEnum):
    """Where camera_from_device came from (report.json's ``camera_from_device_method`` is the
    value, with the pair count and residual for the estimate)."""

    PHONE_DEFAULT = "phone default"
    CALIBRATION = "calibration.toml"
    HAND_EYE = "hand-eye with the gyro"


@dataclass
class TimeSyncResult:
    time_offset_s: float  # camera clock minus log clock
    camera_from_device: NDArray[np.float64]  # rows = camera axes in device coordinates
    residual_deg: float  # RMS misfit of the relative rotations at the optimum
    pairs: int
    method: str


def _kabsch(b: NDArray[np.float64], a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation C minimising sum |a_k - C b_k|^2."""
    H = b.T @ a
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    if np.linalg.det(Vt.T @ U.T) < 0:
        D[2, 2] = -1
    return Vt.T @ D @ U.T


def _pairs(n: int, max_gap: int = 3) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    i, j = [], []
    for k in range(1, max_gap + 1):
        i += list(range(n - k))
        j += list(range(k, n))
    return np.asarray(i), np.asarray(j)


def estimate(photo_t_s: NDArray[np.float64], world_from_camera: NDArray[np.float64],
             gyro: AngularRate, search_s: float = 10.0, step_s: float = 0.02,
             tol_s: float = 1e-4) -> TimeSyncResult | None:
    """Offset and camera_from_device (see the module docstring); None when there are too few
    photos inside the gyro's span or too little rotation between them."""
    order = np.argsort(photo_t_s)
    tau, W = photo_t_s[order], world_from_camera[order]
    i, j = _pairs(tau.size)
    if i.size < 4:
        return None
    A = np.swapaxes(W[i], -1, -2) @ W[j]
    a = log_so3(A)
    if np.degrees(np.linalg.norm(a, axis=1)).max() < 2.0:
        return None

    track = GyroTrack.of(gyro)

    def cost(off: float) -> tuple[float, NDArray[np.float64], int]:
        t = tau - off
        inside = (t >= gyro.t_s.min()) & (t <= gyro.t_s.max())
        ok = inside[i] & inside[j]
        if ok.sum() < 4:
            return np.inf, np.eye(3), 0
        G = track.at(t)
        B = np.swapaxes(G[i[ok]], -1, -2) @ G[j[ok]]
        b = log_so3(B)
        aa = a[ok]
        C = _kabsch(b, aa)
        # trimmed least squares: a badly registered photo spoils the pairs it is in, so the
        # worst quarter of the pairs is left out and C refitted (twice)
        keep = np.ones(len(b), dtype=bool)
        for _ in range(2):
            r2 = np.sum((aa - b @ C.T) ** 2, axis=1)
            keep = r2 <= np.quantile(r2, TRIM_KEEP)
            C = _kabsch(b[keep], aa[keep])
        r2 = np.sum((aa[keep] - b[keep] @ C.T) ** 2, axis=1)
        return float(np.mean(r2)), C, int(keep.sum())

    grid = np.arange(-search_s, search_s + step_s / 2, step_s)
    costs = np.array([cost(float(o))[0] for o in grid])
    k = int(np.argmin(costs))
    if not np.isfinite(costs[k]):
        return None
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    g = (np.sqrt(5) - 1) / 2
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = cost(x1)[0], cost(x2)[0]
    while hi - lo > tol_s:
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - g * (hi - lo)
            f1 = cost(x1)[0]
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + g * (hi - lo)
            f2 = cost(x2)[0]
    best = (lo + hi) / 2
    c, C, npairs = cost(best)
    return TimeSyncResult(float(best), C, float(np.degrees(np.sqrt(c))), npairs,
                          f"{OffsetSource.ESTIMATED.value} (hand-eye, grid "
                          f"+-{search_s:g} s then golden section)")


@dataclass
class TimeSync:
    """The camera clock offset (camera clock minus log clock; None without a log) and
    camera_from_device, with where each came from."""

    time_offset_s: float | None
    offset_source: OffsetSource
    camera_from_device: NDArray[np.float64]
    cfd_source: CameraFromDeviceSource
    estimate: TimeSyncResult | None = None  # the hand-eye fit, when it was used

    @property
    def method(self) -> str:
        """report.json's ``time_offset_method``."""
        if self.offset_source is OffsetSource.ESTIMATED and self.estimate is not None:
            return self.estimate.method
        return self.offset_source.value

    @property
    def cfd_method(self) -> str:
        """report.json's ``camera_from_device_method``."""
        if self.cfd_source is CameraFromDeviceSource.HAND_EYE and self.estimate is not None:
            return (f"{self.cfd_source.value} ({self.estimate.pairs} photo pairs, "
                    f"residual {self.estimate.residual_deg:.3f} deg)")
        return self.cfd_source.value

    def log_times(self, photo_t: NDArray[np.float64]) -> NDArray[np.float64]:
        """Photo times (camera clock) on the log's clock (unchanged without an offset)."""
        return photo_t - (self.time_offset_s or 0.0)

    def up_from_accelerometer(self, meta: Any) -> NDArray[np.float64] | None:
        """World up in a photo's camera axes from its own accelerometer vector, or None
        without one (or one shorter than ``MIN_ACCEL_G``).

        The vector (``meta.accel_device_g``, Mapillary's MAPAccelerometerVector) is iOS
        CoreMotion's reading: g, device axes, gravity pointing down (a phone lying face up
        reads (0, 0, -1)), so the device's up is minus it.  An estimated or calibrated
        camera_from_device maps it to the camera.  Else the rear camera looks along -device z
        and the question is how the phone was turned about its screen normal against the
        stored pixels (camera apps store them upright and flag the rest): the quarter turn
        that puts the up nearest the EXIF orientation flag's up.  The turn never changes the
        pitch, which is the reading's own (checked against the vertical vanishing points of
        real street photos: tests/pipeline/stages/test_priors.py)."""
        a = meta.accel_device_g
        if a is None:
            return None
        a = np.asarray(a, dtype=float)
        norm = float(np.linalg.norm(a))
        if not norm > MIN_ACCEL_G:
            return None
        up_device = -a / norm
        if self.cfd_source is not CameraFromDeviceSource.PHONE_DEFAULT:
            return np.asarray(self.camera_from_device, dtype=float) @ up_device
        hint = np.asarray(flag_up(meta))
        turns = [PHONE_CAMERA_FROM_DEVICE @ _quarter_turn(k) @ up_device for k in range(4)]
        return max(turns, key=lambda u: float(u @ hint))


def synchronise(photo_t: NDArray[np.float64], world_from_camera: NDArray[np.float64],
                gyro: AngularRate | None, *, has_log: bool, calibration_path: Path,
                search_s: float) -> TimeSync:
    """time_offset_s and camera_from_device: estimated from SfM + gyro (:func:`estimate`),
    else calibration.toml, else the phone default (no offset without a log)."""
    cal = read_calibration(calibration_path) if calibration_path.exists() else None
    out = TimeSync(None, OffsetSource.NOT_NEEDED, PHONE_CAMERA_FROM_DEVICE,
                   CameraFromDeviceSource.PHONE_DEFAULT)
    if cal is not None and cal.camera_from_device is not None:
        out.camera_from_device = cal.camera_from_device
        out.cfd_source = CameraFromDeviceSource.CALIBRATION
    if not has_log:
        return out
    if cal is not None and cal.time_offset_s is not None:
        out.time_offset_s, out.offset_source = cal.time_offset_s, OffsetSource.CALIBRATION
    else:
        out.time_offset_s, out.offset_source = 0.0, OffsetSource.ASSUMED_ZERO
    ok = np.isfinite(photo_t)
    if gyro is not None and ok.sum() >= MIN_PHOTOS:
        est = estimate(photo_t[ok], world_from_camera[ok], gyro, search_s=search_s)
        if est is not None and est.residual_deg < MAX_RESIDUAL_DEG:
            out = TimeSync(est.time_offset_s, OffsetSource.ESTIMATED, est.camera_from_device,
                           CameraFromDeviceSource.HAND_EYE, est)
    return out
