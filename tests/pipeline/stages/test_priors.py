"""The cameras' priors for the georeferencing fit (pipeline.stages.priors), unit by unit."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.errors import BadInputError, FusemapError
from pipeline.photos import PhotoMeta
from pipeline.stages.control_fit import ControlTargets
from pipeline.stages.priors import (
    BARO_RELATIVE_SIGMA_M,
    FUSED_UP_SIGMA_RAD,
    LEVER_ARM_SIGMA_M,
    ORIENTATION_FLAG_SIGMA_RAD,
    GeotagFixes,
    HeadingSource,
    PositionSource,
    PriorSources,
    UpSource,
    camera_priors,
    enu_origin,
    geotag_fixes,
    geotags_repeat_fixes,
    relative_heights,
)
from pipeline.stages.timesync import (
    PHONE_CAMERA_FROM_DEVICE,
    CameraFromDeviceSource,
    OffsetSource,
    TimeSync,
)

ORIGIN = {"lat_deg": -32.0, "lon_deg": 115.9, "h_m": 20.0}
#: float agreement of interpolated positions, m
POSITION_ATOL_M = 1e-9


def _sync(offset: float | None) -> TimeSync:
    return TimeSync(offset, OffsetSource.CALIBRATION if offset is not None
                    else OffsetSource.NOT_NEEDED, PHONE_CAMERA_FROM_DEVICE,
                    CameraFromDeviceSource.PHONE_DEFAULT)


def _meta(**kw) -> PhotoMeta:
    base = dict(path="x.jpg", width=640, height=480, orientation=1, lat_deg=-32.0,
                lon_deg=115.9, alt_m=60.0)
    return PhotoMeta(**{**base, **kw})


def _priors(metas, fused=None, photo_t=None, offset=None, lines_up=None):
    names = [f"P{k}.JPG" for k in range(len(metas))]
    t = np.full(len(metas), np.nan) if photo_t is None else photo_t
    return camera_priors(names, dict(zip(names, metas, strict=True)), fused, _sync(offset),
                         ORIGIN, t, default_geotag_accuracy_m=10.0,
                         compass_default_sigma_deg=15.0, lines_up=lines_up)


def test_prior_sources_report_is_the_former_strings() -> None:
    s = PriorSources([PositionSource.FUSED, PositionSource.GEOTAGS],
                     [UpSource.FUSED, UpSource.GIMBAL, UpSource.FLAG], pitched=2,
                     compass_photos=3, gimbal_yaw_photos=4)
    assert s.report() == {
        "positions": "fused trajectory at the photo times; EXIF geotags",
        "up": "fused device orientation x camera_from_device; EXIF orientation flag "
              "(45 degrees), drone gimbal attitude (XMP), none for 2 photos pitched beyond 45 "
              "degrees (no orientation-flag prior)",
        "heading": "photo compass (3 photos); drone gimbal yaw (XMP, 4 photos)"}
    s.drop(HeadingSource.COMPASS)
    assert s.report()["heading"] == "drone gimbal yaw (XMP, 4 photos)"
    s.drop(HeadingSource.GIMBAL_YAW)
    assert "heading" not in s.report()


def test_geotags_alone_give_positions_and_flags() -> None:
    priors, sources = _priors([_meta(), _meta(lat_deg=-32.0001, gps_accuracy_m=4.0)])
    assert sources.report() == {"positions": "EXIF geotags",
                                "up": "EXIF orientation flag (45 degrees)"}
    assert np.all(np.isfinite(priors.pos_enu_m))
    assert priors.pos_sigma_m[1, 0] < priors.pos_sigma_m[0, 0]  # 4 m against the default 10
    np.testing.assert_allclose(priors.up_sigma_rad, ORIENTATION_FLAG_SIGMA_RAD)


def test_vertical_lines_stand_in_for_the_flag_not_for_the_photos_own_up() -> None:
    """A photo without an accelerometer vector or a gimbal attitude is levelled by its
    vertical lines (2 degrees) where they were found, by its flag where not; a photo with an
    accelerometer vector keeps it."""
    from pipeline.stages.priors import LINES_UP_SIGMA_RAD, needs_lines

    lines = np.array([0.0, -np.cos(0.1), np.sin(0.1)])
    metas = [_meta(), _meta(), _meta(accel_device_g=(0.0, -1.0, 0.0))]
    priors, sources = _priors(metas, lines_up={"P0.JPG": lines, "P2.JPG": -lines})
    assert set(sources.up) == {UpSource.ACCELEROMETER, UpSource.LINES, UpSource.FLAG}
    np.testing.assert_allclose(priors.up_cam[0], lines)
    np.testing.assert_allclose(priors.up_cam[1], [0.0, -1.0, 0.0])
    np.testing.assert_allclose(priors.up_cam[2], [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(priors.up_sigma_rad, [LINES_UP_SIGMA_RAD,
                                                     ORIENTATION_FLAG_SIGMA_RAD,
                                                     np.radians(3.0)])
    assert [needs_lines(m, _sync(None)) for m in metas] == [True, True, False]


def test_no_position_prior_is_an_error() -> None:
    with pytest.raises(FusemapError, match="no camera has a position prior"):
        _priors([_meta(lat_deg=None, lon_deg=None)])


def test_a_fused_track_gives_positions_and_up() -> None:
    t = np.linspace(0.0, 10.0, 11)
    fused = SimpleNamespace(t_unix_s=t, enu_m=np.c_[t, 2 * t, 0 * t],
                            sigma_enu_m=np.full((11, 3), 0.01),
                            world_from_device=np.tile(np.eye(3), (11, 1, 1)))
    photo_t = np.array([3.5, 5.5])  # camera clock, 1 s ahead of the log
    priors, sources = _priors([_meta(), _meta()], fused, photo_t, offset=1.0)
    assert sources.positions == [PositionSource.FUSED] and sources.up == [UpSource.FUSED]
    np.testing.assert_allclose(priors.pos_enu_m, [[2.5, 5.0, 0.0], [4.5, 9.0, 0.0]],
                               atol=POSITION_ATOL_M)
    np.testing.assert_allclose(priors.pos_sigma_m, LEVER_ARM_SIGMA_M)  # the floor
    # a level phone: the device's z is up, the rear camera's -z
    np.testing.assert_allclose(priors.up_cam, [[0.0, 0.0, -1.0]] * 2, atol=POSITION_ATOL_M)
    np.testing.assert_allclose(priors.up_sigma_rad, FUSED_UP_SIGMA_RAD)


def test_geotag_fixes_and_origin() -> None:
    metas = {"a": _meta(gps_accuracy_m=3.0), "b": _meta(lat_deg=None, lon_deg=None),
             "c": _meta(alt_m=None)}
    fixes = geotag_fixes(["a", "b", "c"], metas, np.array([1.0, 2.0, np.nan]), 10.0)
    assert fixes == GeotagFixes([1.0], [-32.0], [115.9], [60.0], [3.0])
    assert list(fixes.as_dict()) == ["t_s", "lat_deg", "lon_deg", "h_m", "accuracy_m"]
    assert enu_origin(None, [metas["b"], metas["c"]]) == {"lat_deg": -32.0, "lon_deg": 115.9,
                                                          "h_m": 0.0}
    assert enu_origin(SimpleNamespace(origin=ORIGIN), []) == ORIGIN
    with pytest.raises(BadInputError, match="nothing to georeference with"):
        enu_origin(None, [metas["b"]])


def test_dji_relative_altitude_gives_relative_heights_and_the_report_names_it() -> None:
    """RelativeAltitude (XMP) becomes a relative-height prior at the barometer's sigma; the
    positions (their vertical: each photo's geotag altitude) are the geotags' as before, so the
    absolute height is counted once, not once per photo."""
    dji = [_meta(alt_m=60.0 + dz, relative_altitude_m=rel, attitude_source="drone-dji XMP")
           for dz, rel in ((2.0, 39.8), (-3.0, 40.1), (0.5, 40.3))]
    priors, sources = _priors(dji + [_meta()])  # and one photo without XMP
    np.testing.assert_allclose(priors.rel_height_m[:3], [39.8, 40.1, 40.3])
    assert np.isnan(priors.rel_height_m[3]) and np.isnan(priors.rel_height_sigma_m[3])
    np.testing.assert_allclose(priors.rel_height_sigma_m[:3], BARO_RELATIVE_SIGMA_M)
    np.testing.assert_allclose(priors.pos_enu_m[:4, 2], [42.0, 37.0, 40.5, 40.0], atol=1e-3)
    np.testing.assert_allclose(priors.pos_sigma_m[:, 2], 15.0)  # 1.5 x the default 10 m
    assert sources.relative_altitude_photos == 3
    assert sources.report() == {
        "positions": "EXIF geotags", "up": "EXIF orientation flag (45 degrees)",
        "heights": "DJI RelativeAltitude (XMP, 3 photos, barometric, 0.3 m): the heights "
                   "relative to one another; their common offset from the EXIF geotags"}
    assert PositionSource.RELATIVE_ALTITUDE.value == "DJI RelativeAltitude"


def test_photos_without_relative_altitude_keep_the_geotags_heights() -> None:
    plain, sources = _priors([_meta(), _meta(alt_m=55.0)])
    assert plain.rel_height_m is None and plain.rel_height_sigma_m is None
    assert "heights" not in sources.report()
    one, sources = _priors([_meta(relative_altitude_m=40.0), _meta()])  # one says nothing
    assert one.rel_height_m is None and "heights" not in sources.report()
    assert relative_heights([]) == (None, None)


def test_absolute_altitude_stands_in_for_a_geotag_without_altitude() -> None:
    metas = [_meta(alt_m=None, absolute_altitude_m=62.0, relative_altitude_m=40.0),
             _meta(alt_m=None, absolute_altitude_m=61.0, relative_altitude_m=39.5),
             _meta(alt_m=None)]
    priors, sources = _priors(metas)
    np.testing.assert_allclose(priors.pos_enu_m[:2, 2], [42.0, 41.0], atol=1e-3)
    np.testing.assert_allclose(priors.pos_sigma_m[:, 2], [15.0, 15.0, 1e3])
    assert sources.report()["heights"].endswith(
        "their common offset from the EXIF geotags + XMP AbsoluteAltitude (2 photos)")


def _targets(xyz_sfm) -> ControlTargets:
    xyz = np.asarray(xyz_sfm, dtype=float)
    m = len(xyz)
    return ControlTargets([f"gcp{k}" for k in range(m)], xyz, np.tile(np.eye(3) * 1e-4, (m, 1, 1)),
                          xyz * 10.0, np.tile([0.02, 0.02, 0.05], (m, 1)), "gcp_list.txt")


def test_control_points_alone_must_span_a_plane() -> None:
    """No geotags and no log: three control points off a line stand in for the cameras'
    positions; the same points on a line are a bad input naming the control file (a
    similarity cannot be fixed about that line), not a failure deep in the fit."""
    names = ["P0.JPG", "P1.JPG"]
    metas = dict(zip(names, [_meta(lat_deg=None, lon_deg=None, alt_m=None)] * 2, strict=True))

    def priors(ctl):
        return camera_priors(names, metas, None, _sync(None), ORIGIN, np.full(2, np.nan),
                             default_geotag_accuracy_m=10.0, compass_default_sigma_deg=15.0,
                             control=ctl)

    _, sources = priors(_targets([[0, 0, 0], [1, 0, 0], [0, 1, 0]]))
    assert PositionSource.CONTROL in sources.positions
    with pytest.raises(BadInputError, match="lie on a line") as e:
        priors(_targets([[0, 0, 0], [1, 1, 0], [2, 2, 0], [3, 3, 0]]))
    assert str(e.value).startswith("gcp_list.txt")
    with pytest.raises(FusemapError, match="fewer than three"):
        priors(_targets([[0, 0, 0], [1, 0, 0]]))


# ------------------------------------------------------------- real photos: the oracle of lines
REAL = Path(__file__).resolve().parents[2] / "data" / "real"
#: the largest angle between a real photo's accelerometer up and the up its buildings' vertical
#: edges give (the hand moves at the shot; the vanishing point's own error is ~1 degree)
max_accel_vs_lines_deg = 4.0


@pytest.mark.parametrize("photo", ["mapillary_berlin/01.jpg", "mapillary_berlin/02.jpg",
                                   "mapillary_berlin/03.jpg", "mapillary_lund/12.jpg",
                                   "mapillary_lund/13.jpg"])
def test_a_real_photos_accelerometer_up_agrees_with_its_buildings_verticals(photo):
    """Real iPhone photos (Mapillary app): the up read from MAPAccelerometerVector points where
    the vertical edges of the buildings in the photo meet.  The Berlin photos look up at the
    cathedral 12-27 degrees (the columns converge upward): reading the vector with the
    opposite sign of its z, as fusemap once did, puts those cameras 25-50 degrees off."""
    import cv2

    from pipeline.photos.exif import read_photo_meta
    from pipeline.photos.vertical import vertical_up

    meta = read_photo_meta(REAL / photo)
    up = _sync(None).up_from_accelerometer(meta)
    lines = vertical_up(cv2.imread(str(REAL / photo), cv2.IMREAD_GRAYSCALE), meta.focal_px)
    assert lines is not None and lines.inliers >= 40, photo
    off = np.degrees(np.arccos(np.clip(up @ lines.up, -1.0, 1.0)))
    assert off < max_accel_vs_lines_deg, (photo, off)
    if photo.startswith("mapillary_berlin"):
        assert np.degrees(np.arcsin(lines.up[2])) > 10.0  # looking up at the building


# ------------------------------------------------------------- geotags from the log's receiver
def _track_and_geotags(noise_m: float, offset_s: float = 0.0, n_photos: int = 12,
                       seed: int = 5):
    """A 1 Hz GNSS log walking east at 1.4 m/s with 3 m per-axis errors (accuracy 4.5 m), and
    photos every 5 s whose geotags are the log's fix at that second plus noise_m of their own
    (0: the camera app read the logger's receiver; 3: independent readings)."""
    import pymap3d

    from pipeline.io.model import GnssFixes

    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.arange(120.0)
    e = 1.4 * (t - t[0]) + rng.normal(0, 3.0, t.size)
    n = rng.normal(0, 3.0, t.size)
    lat, lon, h = pymap3d.enu2geodetic(e, n, 0.0, ORIGIN["lat_deg"], ORIGIN["lon_deg"], 0.0)
    nan = np.full(t.size, np.nan)
    gnss = GnssFixes(t, lat, lon, h, np.full(t.size, 4.5), nan, nan, nan, "test")
    k = np.arange(n_photos) * 5 + 3
    ge, gn = e[k] + rng.normal(0, 1, k.size) * noise_m, n[k] + rng.normal(0, 1, k.size) * noise_m
    glat, glon, _ = pymap3d.enu2geodetic(ge, gn, 0.0, ORIGIN["lat_deg"], ORIGIN["lon_deg"], 0.0)
    tags = GeotagFixes(t_s=list(t[k] + offset_s), lat_deg=list(glat), lon_deg=list(glon),
                       h_m=[0.0] * k.size, accuracy_m=[4.5] * k.size)
    return gnss, tags


def test_geotags_that_repeat_the_logs_fixes_are_found():
    """The camera app's geotag is the logger's fix again (to rounding, 5 cm): found, with the
    photos compared and the median distance; the photo's time within a second of the fix."""
    gnss, tags = _track_and_geotags(0.05)
    same = geotags_repeat_fixes(tags, gnss)
    assert same is not None and same["photos"] == 12
    assert same["median_distance_m"] < 0.2 and same["median_accuracy_m"] == 4.5
    gnss, tags = _track_and_geotags(0.05, offset_s=0.4)  # the photo 0.4 s after its fix
    assert geotags_repeat_fixes(tags, gnss) is not None


def test_independent_geotags_are_kept():
    """Geotags with errors of their own (3 m per axis, the simulator's), photos away from any
    fix's time, or too few photos: nothing is left out."""
    for seed in range(5):
        gnss, tags = _track_and_geotags(3.0, seed=seed)
        assert geotags_repeat_fixes(tags, gnss) is None
    gnss, tags = _track_and_geotags(0.0, offset_s=300.0)  # after the log ended
    assert geotags_repeat_fixes(tags, gnss) is None
    gnss, tags = _track_and_geotags(0.0, n_photos=2)
    assert geotags_repeat_fixes(tags, gnss) is None
    assert geotags_repeat_fixes(GeotagFixes(), gnss) is None
    assert geotags_repeat_fixes(tags, None) is None
