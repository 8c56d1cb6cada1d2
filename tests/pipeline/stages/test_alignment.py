"""The georeference stage (pipeline.stages.alignment): the fit with the disagreeing photo
compasses dropped, the distortion warning and the agreement statistics."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from fusion_core.rotation import exp_so3
from pipeline.stages.alignment import (
    Georeference,
    agreement,
    distortion_warning,
    fit,
    stats,
)
from pipeline.stages.georef import CameraPriors
from pipeline.stages.priors import PositionSource, PriorSources, UpSource
from pipeline.stages.timesync import (
    PHONE_CAMERA_FROM_DEVICE,
    CameraFromDeviceSource,
    OffsetSource,
    TimeSync,
)

#: rotation recovered to this, degrees
ROTATION_ATOL_DEG = 0.5


def _rig(n: int = 12):
    """Cameras on a curve looking north, level; their ENU centres and rotations."""
    rng = np.random.default_rng(3)
    c = np.c_[np.linspace(0, 30, n), np.linspace(0, 30, n) ** 2 / 30, np.full(n, 1.5)]
    # camera looking north: z = north, x = east, y = down
    W = np.tile(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]), (n, 1, 1))
    R_sfm = exp_so3(rng.normal(0, 1, 3))
    return c, W, R_sfm


def test_fit_drops_a_disagreeing_compass_with_a_warning() -> None:
    c, W, R_sfm = _rig()
    n = len(c)
    up_cam = np.einsum("nji,j->ni", W, [0.0, 0.0, 1.0])
    priors = CameraPriors(c.copy(), np.full((n, 3), 0.5), up_cam, np.full(n, np.radians(2.0)),
                          compass_rad=np.full(n, np.radians(180.0)),  # facing south: wrong
                          compass_sigma_rad=np.full(n, np.radians(5.0)))
    sources = PriorSources([PositionSource.GEOTAGS], [UpSource.ACCELEROMETER],
                           compass_photos=n)
    geo = fit((c @ R_sfm.T) / 3.0, R_sfm @ W, None, priors, sources)
    assert isinstance(geo, Georeference)
    assert len(geo.warnings) == 1 and "compass headings disagree" in geo.warnings[0]
    assert priors.compass_rad is None and "heading" not in geo.report()["priors"]
    assert geo.report()["priors"] == {"positions": "EXIF geotags",
                                      "up": "photo accelerometer vector (Mapillary)"}
    R = geo.similarity.R @ R_sfm
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < ROTATION_ATOL_DEG
    assert geo.scale_observable and geo.scale_sigma_rel < 0.3
    assert distortion_warning(geo) is None


def test_distortion_warning_names_the_residual() -> None:
    sim = SimpleNamespace(report={"position_residual_rms_m": 12.0})
    pos = np.zeros((3, 3))
    priors = CameraPriors(pos, np.full((3, 3), 1.0), pos, np.zeros(3))
    w = distortion_warning(Georeference(sim, priors, PriorSources()))  # type: ignore[arg-type]
    assert w is not None and "12.0 m RMS against a prior sigma of 1.0 m" in w


def test_stats_and_agreement() -> None:
    assert stats([]) == {"n": 0}
    assert stats([3.0, 4.0]) == {"n": 2, "median": 3.5, "rms": 3.5355, "max": 4.0}
    sync = TimeSync(None, OffsetSource.NOT_NEEDED, PHONE_CAMERA_FROM_DEVICE,
                    CameraFromDeviceSource.PHONE_DEFAULT)
    origin = {"lat_deg": 55.7, "lon_deg": 13.2, "h_m": 10.0}
    meta = SimpleNamespace(accel_device_g=None, lat_deg=55.7, lon_deg=13.2, alt_m=12.0)
    W_enu = np.tile(np.eye(3), (1, 1, 1))
    part = agreement(["a"], {"a": meta}, np.array([[3.0, 4.0, 2.0]]), W_enu, origin, sync)
    assert part["centre_vs_geotag_horizontal_m"]["median"] == 5.0
    assert part["centre_vs_geotag_vertical_m"]["max"] < 1e-3
    assert part["up_vs_photo_accelerometer_deg"] == {"n": 0}


def test_the_levelling_is_checked_against_the_photos_vertical_lines():
    """Cameras levelled 8 degrees off their photos' verticals are warned about; 2 degrees
    (the real streets' figure) is not; photos levelled by their own lines are left out."""
    from fusion_core.rotation import exp_so3
    from pipeline.stages.alignment import LINES_DISAGREE_DEG, lines_agreement

    names = [f"P{k}.JPG" for k in range(6)]
    W = np.tile(np.eye(3), (6, 1, 1))  # each camera's ENU up in its axes: W[i, 2, :] = e_z
    for tilt, warned in ((8.0, True), (2.0, False)):
        lines = {n: exp_so3(np.radians([tilt, 0.0, 0.0])) @ [0.0, 0.0, 1.0] for n in names}
        out, warning = lines_agreement(names, lines, W, set())
        assert out["n"] == 6 and out["median"] == pytest.approx(tilt)
        assert (warning is not None) == warned and (tilt > LINES_DISAGREE_DEG) == warned
    out, warning = lines_agreement(names, lines, W, set(names[:2]))  # levelled by them
    assert out["n"] == 4 and warning is None
    lines8 = {n: exp_so3(np.radians([8.0, 0.0, 0.0])) @ [0.0, 0.0, 1.0] for n in names[:4]}
    assert lines_agreement(names, lines8, W, set())[1] is None  # 4 photos: too few to say
    # ... unless every one of them is beyond 10 degrees (a sign error: 25-50 on Berlin)
    for tilts, warned in (((12.0, 30.0, 45.0), True), ((12.0, 3.0, 40.0), False),
                          ((30.0,), False)):
        few = {n: exp_so3(np.radians([t, 0.0, 0.0])) @ [0.0, 0.0, 1.0]
               for n, t in zip(names, tilts, strict=False)}
        out, warning = lines_agreement(names, few, W, set())
        assert (warning is not None) == warned, tilts
        if warned:
            assert "12.0 deg or more in every one of its 3 photos" in warning
