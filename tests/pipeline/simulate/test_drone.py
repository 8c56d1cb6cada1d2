"""Drone photos (issue 11): DJI gimbal angles to world_from_camera, the simulator's DJI JPEGs
(EXIF + XMP) and truth, the gimbal attitude as up and heading priors in place of the
orientation flag, and a small rendered flight through SfM and the georeference (the fast
version of benchmarks/bench_drone.py)."""

from __future__ import annotations

import datetime as dt
import json
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pymap3d
import pytest

from cli.main import EXIT_OK, EXIT_USAGE, main
from fusion_core.rotation import exp_so3, log_so3
from pipeline import run as run_stage
from pipeline.photos import PhotoMeta, read_photo_meta, write_photo_exif
from pipeline.project import Project
from pipeline.simulate.dji_xmp import DJI_NAMESPACE, dji_xmp_packet, insert_xmp
from pipeline.simulate.drone import (
    DroneOptions,
    dji_angles,
    dji_heading_axis_camera,
    dji_up_camera,
    flight_plan,
    score_run,
    world_from_camera_dji,
    write_drone_project,
)
from pipeline.stages import sfm
from pipeline.stages.alignment import fit
from pipeline.stages.georef import CameraPriors, estimate_similarity
from pipeline.stages.priors import PriorSources, UpSource, camera_priors
from pipeline.stages.timesync import (
    PHONE_CAMERA_FROM_DEVICE,
    CameraFromDeviceSource,
    OffsetSource,
    TimeSync,
)

max_flying_height_error_m = 1.0  # the bar
max_up_error_deg = 0.5  # the bar, from the gimbal attitude
east, north, up = np.eye(3)


def _azimuth_deg(v: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(v[0], v[1])))


# ---------------------------------------------------------------------------- conventions
def test_nadir_heading_north_puts_the_image_top_north():
    R = world_from_camera_dji(0.0, -90.0, 0.0)
    np.testing.assert_allclose(R[:, 2], -up, atol=1e-12)  # looking down
    np.testing.assert_allclose(-R[:, 1], north, atol=1e-12)  # image top: the yaw's direction
    np.testing.assert_allclose(R[:, 0], east, atol=1e-12)  # image right: 90 deg clockwise


@pytest.mark.parametrize("yaw", [-150.0, -30.0, 0.0, 45.0, 90.0, 179.0])
def test_yaw_is_clockwise_from_north(yaw):
    R = world_from_camera_dji(yaw, -90.0, 0.0)
    assert _azimuth_deg(-R[:, 1]) == pytest.approx(yaw, abs=1e-9)
    level = world_from_camera_dji(yaw, 0.0, 0.0)  # a level camera looks along the yaw
    assert _azimuth_deg(level[:, 2]) == pytest.approx(yaw, abs=1e-9)
    np.testing.assert_allclose(level[:, 1], -up, atol=1e-12)


def test_pitch_raises_and_roll_lowers_the_right_side():
    R = world_from_camera_dji(0.0, 30.0, 0.0)
    assert R[2, 2] == pytest.approx(np.sin(np.radians(30.0)))  # looks 30 deg up
    R = world_from_camera_dji(0.0, 0.0, 10.0)
    assert R[2, 0] == pytest.approx(-np.sin(np.radians(10.0)))  # camera x (right) goes down
    R = world_from_camera_dji(0.0, -90.0, 10.0)  # at nadir the roll is a sideways tilt
    assert R[0, 2] == pytest.approx(-np.sin(np.radians(10.0)))  # the view swings west
    assert np.degrees(np.arccos(-R[2, 2])) == pytest.approx(10.0)


def test_angles_round_trip_and_the_priors_follow_from_them():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a = (rng.uniform(-180, 180), rng.uniform(-90, 30), rng.uniform(-30, 30))
        R = world_from_camera_dji(*a)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        b = dji_angles(R)
        np.testing.assert_allclose(world_from_camera_dji(*b), R, atol=1e-9)
        np.testing.assert_allclose(dji_up_camera(a[1], a[2]), R.T @ up, atol=1e-12)
        h = R @ dji_heading_axis_camera(a[1])
        assert abs(h[2]) < 1e-12  # horizontal
        assert np.angle(np.exp(1j * np.radians(_azimuth_deg(h) - a[0]))) == \
            pytest.approx(0.0, abs=1e-9)


def test_near_nadir_the_angles_read_as_opendronemap_reads_them():
    """ODM (opendm/photo.py, compute_opk) reads DJI angles as the aerospace Z-Y-X rotation of
    a nadir body (pitch + 90; body x = image up, y = image right, z = down): the same camera at
    nadir, and to second order in the tilt near it."""
    def zyx(yaw, pitch, roll):
        y, p, r = np.radians([yaw, pitch, roll])
        rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
        ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
        rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
        return rz @ ry @ rx

    # COLMAP camera (x right, y down, z forward) in ODM's nadir body frame, then NED -> ENU
    body_from_camera = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    enu_from_ned = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    for (yaw, pitch, roll), tol in (((30.0, -90.0, 0.0), 1e-9), ((30.0, -88.0, 1.0), 0.05),
                                    ((-120.0, -89.5, -0.7), 0.01)):
        odm = enu_from_ned @ zyx(yaw, pitch + 90.0, roll) @ body_from_camera
        ours = world_from_camera_dji(yaw, pitch, roll)
        assert np.degrees(np.linalg.norm(log_so3(ours.T @ odm))) < tol


def test_no_gimbal_lock_at_nadir():
    """Pitch -90 and any roll: yaw and roll stay distinct (roll tilts, yaw turns)."""
    for roll in (-3.0, 0.0, 2.5):
        y, p, r = dji_angles(world_from_camera_dji(70.0, -90.0, roll))
        assert (y, p, r) == pytest.approx((70.0, -90.0, roll), abs=1e-9)


# ------------------------------------------------------------------------------------ XMP
def _jpeg(w: int = 64, h: int = 48) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 128, np.uint8))
    assert ok
    return buf.tobytes()


def test_xmp_packet_is_djis_layout_and_reads_back(tmp_path):
    packet = dji_xmp_packet(gimbal_deg=(-63.1, -89.9, 0.0), flight_deg=(-62.4, -1.0, 1.6),
                            relative_altitude_m=39.8, absolute_altitude_m=291.8,
                            date=dt.date(2016, 8, 22))
    text = packet.decode("utf-8")
    assert text.startswith('<?xpacket begin="\ufeff"') and text.endswith('<?xpacket end="w"?>')
    for attr in ('drone-dji:GimbalPitchDegree="-89.90"', 'drone-dji:GimbalRollDegree="+0.00"',
                 'drone-dji:RelativeAltitude="+39.80"', 'drone-dji:FlightYawDegree="-62.40"'):
        assert attr in text
    xml = text[text.index("<x:xmpmeta"):text.index("</x:xmpmeta>") + len("</x:xmpmeta>")]
    desc = ET.fromstring(xml).find(".//{http://www.w3.org/1999/02/22-rdf-syntax-ns#}Description")
    assert desc is not None
    assert desc.attrib[f"{{{DJI_NAMESPACE}}}GimbalYawDegree"] == "-63.10"
    exif_jpeg = tmp_path / "exif.jpg"
    write_photo_exif(_jpeg(), exif_jpeg, lat_deg=30.0, lon_deg=-95.0, alt_m=291.8,
                     make="DJI", model="FC300S", focal_length_mm=3.61, focal_length_35mm=20)
    data = insert_xmp(insert_xmp(exif_jpeg.read_bytes(), packet), packet)  # replaced, not added
    assert data.count(b"http://ns.adobe.com/xap/1.0/\x00") == 1
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None
    path = tmp_path / "DJI_0001.JPG"
    path.write_bytes(data)
    m = read_photo_meta(path)
    assert (m.make, m.model, m.lat_deg, m.focal_length_mm) == ("DJI", "FC300S", 30.0, 3.61)
    assert (m.gimbal_yaw_deg, m.gimbal_pitch_deg, m.gimbal_roll_deg) == (-63.1, -89.9, 0.0)
    assert (m.flight_yaw_deg, m.flight_pitch_deg, m.flight_roll_deg) == (-62.4, -1.0, 1.6)
    assert (m.relative_altitude_m, m.absolute_altitude_m) == (39.8, 291.8)
    assert "drone-dji" in m.attitude_source
    bare = tmp_path / "bare.jpg"
    bare.write_bytes(insert_xmp(data, None))
    assert read_photo_meta(bare).gimbal_pitch_deg is None


# ------------------------------------------------------------------------------ simulator
def _small(seed: int = 0, **kw) -> DroneOptions:
    base = dict(seed=seed, lines=3, photos_per_line=4, buildings=3)
    base.update(kw)
    return DroneOptions(**base)


def test_lawnmower_alternates_and_keeps_the_altitude():
    c, yaw, t = flight_plan(_small())
    assert c.shape == (12, 3) and np.all(c[:, 2] == 40.0)
    np.testing.assert_allclose(yaw[:4], 30.0)
    np.testing.assert_allclose(yaw[4:8], -150.0)
    assert np.all(np.diff(t) > 0)
    step = np.linalg.norm(np.diff(c[:4, :2], axis=0), axis=1)
    np.testing.assert_allclose(step, 12.0)


def test_simulated_photos_carry_dji_metadata_and_the_truth(tmp_path):
    opts = _small(width=320, height=240, lines=2, photos_per_line=3, buildings=2)
    proj = Project(tmp_path / "drone")
    summary = write_drone_project(proj, opts)
    names = sorted(p.name for p in proj.images_dir.iterdir())
    assert names == [f"DJI_{k:04d}.JPG" for k in range(1, 7)]
    truth = json.loads((proj.truth_dir() / "cameras.json").read_text())
    assert truth == json.loads(json.dumps(summary))
    assert truth["focal_px"] == pytest.approx(3.61 / 6.17 * 320)
    info = json.loads((proj.truth_dir() / "truth.json").read_text())
    for cam in truth["cameras"]:
        m = read_photo_meta(proj.images_dir / cam["image"])
        assert (m.make, m.model, m.orientation) == ("DJI", "FC300S", 1)
        assert m.focal_length_mm == 3.61 and m.focal_length_35mm == 20.0
        assert m.time_unix_s is not None
        geo = pymap3d.geodetic2enu(m.lat_deg, m.lon_deg, m.alt_m,
                                   *info["enu_origin"].values())
        assert np.all(np.abs(np.subtract(geo, cam["centre_enu_m"])) < 5 * np.array([1.5, 1.5,
                                                                                   2.5]))
        assert m.relative_altitude_m == pytest.approx(40.0, abs=1.0)
        assert m.gimbal_pitch_deg is not None and -90.0 <= m.gimbal_pitch_deg < -85.0
        # the XMP attitude is the truth's within its reading error (0.2 + 0.3 deg tilt)
        W = np.asarray(cam["world_from_camera"])
        xmp = world_from_camera_dji(m.gimbal_yaw_deg, m.gimbal_pitch_deg, m.gimbal_roll_deg)
        tilt = np.degrees(np.arccos(np.clip(dji_up_camera(m.gimbal_pitch_deg,
                                                          m.gimbal_roll_deg) @ (W.T @ up),
                                            -1, 1)))
        assert tilt < 2.0
        assert np.degrees(np.linalg.norm(log_so3(W @ xmp.T))) < 15.0  # yaw: 4 + 2 deg
        assert np.degrees(np.arccos(-W[2, 2])) < 5.0  # the camera looks (nearly) down
        image = cv2.imread(str(proj.images_dir / cam["image"]))
        assert image.shape == (240, 320, 3) and image.std() > 20.0


# --------------------------------------------------------------------------------- priors
def _meta(**kw) -> PhotoMeta:
    return PhotoMeta(path="x.jpg", width=640, height=480, orientation=1, lat_deg=-32.0,
                     lon_deg=115.9, alt_m=60.0, **kw)


def _priors(metas: list[PhotoMeta]):
    names = [f"P{k}.JPG" for k in range(len(metas))]
    sync = TimeSync(None, OffsetSource.NOT_NEEDED, PHONE_CAMERA_FROM_DEVICE,
                    CameraFromDeviceSource.PHONE_DEFAULT)
    origin = {"lat_deg": -32.0, "lon_deg": 115.9, "h_m": 20.0}
    opts = run_stage.RunOptions()
    priors, sources = camera_priors(
        names, dict(zip(names, metas, strict=True)), None, sync, origin,
        np.full(len(metas), np.nan), default_geotag_accuracy_m=opts.default_geotag_accuracy_m,
        compass_default_sigma_deg=opts.compass_default_sigma_deg)
    return priors, sources.report()


def test_gimbal_attitude_levels_and_heads_instead_of_the_flag():
    dji = dict(gimbal_yaw_deg=30.0, gimbal_pitch_deg=-89.9, gimbal_roll_deg=0.5,
               attitude_source="drone-dji XMP")
    priors, how = _priors([_meta(**dji), _meta(**dji)])
    assert how["up"] == "drone gimbal attitude (XMP)"
    assert how["heading"] == "drone gimbal yaw (XMP, 2 photos)"
    np.testing.assert_allclose(priors.up_cam[0], dji_up_camera(-89.9, 0.5))
    np.testing.assert_allclose(priors.up_sigma_rad, np.radians(2.0))
    np.testing.assert_allclose(priors.heading_rad, np.radians(30.0))
    np.testing.assert_allclose(priors.heading_axis_cam[0], dji_heading_axis_camera(-89.9))
    # the flight's common yaw error counts once: sqrt(3^2 + 2 * 7^2) degrees a photo
    np.testing.assert_allclose(np.degrees(priors.heading_sigma_rad), np.sqrt(9 + 2 * 49))


def test_the_flag_prior_only_for_photos_taken_level():
    nadir_other = _meta(gimbal_pitch_deg=0.0, gimbal_yaw_deg=10.0, gimbal_roll_deg=0.0,
                        attitude_source="Camera XMP")  # Pix4D's convention: not read
    pitch_only = _meta(gimbal_pitch_deg=-80.0, attitude_source="drone-dji XMP")
    level_dji = _meta(gimbal_pitch_deg=-10.0, attitude_source="drone-dji XMP")
    phone = _meta()
    priors, how = _priors([nadir_other, pitch_only, level_dji, phone])
    assert not np.isfinite(priors.up_cam[0]).any() and not np.isfinite(priors.up_cam[1]).any()
    np.testing.assert_allclose(priors.up_cam[2:], [[0, -1, 0], [0, -1, 0]])
    np.testing.assert_allclose(priors.up_sigma_rad[2:], np.radians(45.0))
    assert how["up"] == ("EXIF orientation flag (45 degrees), none for 2 photos pitched beyond "
                         "45 degrees (no orientation-flag prior)")
    assert "heading" not in how  # no DJI yaw with a pitch


def test_a_photo_accelerometer_pitched_down_gets_no_flag_either():
    # Mapillary's vector is CoreMotion's (gravity down): a phone lying face up, its camera
    # looking straight down, reads (0, 0, -1): the accelerometer prior is used, not the flag
    down = _meta(accel_device_g=(0.0, 0.0, -1.0))
    priors, how = _priors([down])
    assert how["up"] == "photo accelerometer vector (Mapillary)"
    np.testing.assert_allclose(priors.up_cam[0], [0.0, 0.0, -1.0])


# ---------------------------------------------------------------------------------- georef
def _nadir_rig(n: int = 8, yaw_deg: float = 30.0, seed: int = 0):
    """n nadir cameras in a line 40 m up, their SfM frame a rotation + scale of ENU."""
    rng = np.random.default_rng(seed)
    c = np.column_stack([np.linspace(0, 60, n), np.zeros(n), np.full(n, 40.0)])
    W = np.array([world_from_camera_dji(yaw_deg + rng.normal(0, 1), -90.0, rng.normal(0, 1))
                  for _ in range(n)])
    R_sfm = exp_so3(np.array([0.3, -0.2, 1.1]))  # sfm_from_enu
    return c, W, R_sfm, (c @ R_sfm.T) / 7.0, R_sfm @ W


def _heading_priors(W: np.ndarray, offset_deg: float = 0.0, sigma_deg: float = 5.0) -> dict:
    yaw = np.array([dji_angles(w)[0] for w in W]) + offset_deg
    axis = np.array([dji_heading_axis_camera(dji_angles(w)[1]) for w in W])
    return dict(heading_rad=np.radians(yaw), heading_sigma_rad=np.full(len(W),
                                                                       np.radians(sigma_deg)),
                heading_axis_cam=axis)


def test_heading_prior_turns_nadir_cameras_the_compass_cannot():
    """Geotags that hardly say which way the line runs (horizontal sigma 1 km, and turned by
    10 degrees), up from the gimbal, and the gimbal yaw: the heading prior fixes the yaw; the
    viewing-direction compass, weighted by its horizontal part (nil for nadir), cannot."""
    c, W, R_sfm, c_sfm, W_sfm = _nadir_rig()
    n = len(c)
    turned = (c - c.mean(0)) @ exp_so3(np.array([0.0, 0.0, np.radians(10.0)])).T + c.mean(0)
    base = dict(pos_enu_m=turned, pos_sigma_m=np.tile([1e3, 1e3, 0.5], (n, 1)),
                up_cam=np.einsum("nji,j->ni", W, up), up_sigma_rad=np.full(n, np.radians(2.0)))
    fit = estimate_similarity(c_sfm, W_sfm, CameraPriors(**base, **_heading_priors(W)))
    assert np.degrees(np.linalg.norm(log_so3(fit.R @ R_sfm))) < 0.1
    assert fit.report["cameras_with_heading"] == n
    assert fit.report["heading_residual_rms_deg"] < 0.1
    yaw = np.radians([dji_angles(w)[0] for w in W])
    compass = estimate_similarity(c_sfm, W_sfm, CameraPriors(
        **base, compass_rad=yaw, compass_sigma_rad=np.full(n, np.radians(5.0))))
    assert np.degrees(np.linalg.norm(log_so3(compass.R @ R_sfm))) > 5.0
    assert compass.report["heading_residual_rms_deg"] is None
    both = estimate_similarity(c_sfm, W_sfm, CameraPriors(
        **base, compass_rad=yaw, compass_sigma_rad=np.full(n, np.radians(5.0)),
        **_heading_priors(W)))
    assert both.report["cameras_with_compass"] == both.report["cameras_with_heading"] == n
    assert both.report["heading_residual_rms_deg"] < 0.1


def test_disagreeing_gimbal_yaws_are_dropped_with_a_warning():
    c, W, R_sfm, _, W_sfm = _nadir_rig(n=10)
    n = len(c)
    c[:, 1] += np.linspace(0.0, 30.0, n) ** 2 / 30.0  # a curve: the positions fix the yaw
    c_sfm = (c @ R_sfm.T) / 7.0
    priors = CameraPriors(c.copy(), np.full((n, 3), 0.5), np.einsum("nji,j->ni", W, up),
                          np.full(n, np.radians(2.0)),
                          **_heading_priors(W, offset_deg=120.0, sigma_deg=30.0))
    how = PriorSources(up=[UpSource.GIMBAL], gimbal_yaw_photos=10)
    geo = fit(c_sfm, W_sfm, np.zeros((0, 3)), priors, how)
    sim3, warnings = geo.similarity, geo.warnings
    assert "heading" not in how.report() and len(warnings) == 1 and "gimbal yaws" in warnings[0]
    assert priors.heading_rad is None
    assert np.degrees(np.linalg.norm(log_so3(sim3.R @ R_sfm))) < 0.1


def test_relative_heights_level_the_flight_and_leave_the_absolute_height_to_the_geotags():
    """A 4 x 5 lawnmower 40 m up, geotags 1.5 m / 2.5 m, no up priors: the barometer's heights
    relative to one another (0.3 m) level the model where the geotags' altitudes alone tilt
    it; their common offset (here 1 km off) moves nothing, the mean height stays the geotags'."""
    c, _, _ = flight_plan(DroneOptions())
    n = len(c)
    rng = np.random.default_rng(3)
    W = np.array([world_from_camera_dji(30.0, -90.0, 0.0) for _ in range(n)])
    R_sfm = exp_so3(np.array([0.3, -0.2, 1.1]))  # sfm_from_enu
    c_sfm, W_sfm = (c @ R_sfm.T) / 7.0, R_sfm @ W
    geotags = c + rng.normal(0.0, 1.0, (n, 3)) * [1.5, 1.5, 2.5]
    base = dict(pos_enu_m=geotags, pos_sigma_m=np.tile([1.5, 1.5, 2.5], (n, 1)),
                up_cam=np.full((n, 3), np.nan), up_sigma_rad=np.full(n, np.pi))
    baro = c[:, 2] + rng.normal(0.0, 0.3, n)

    def tilt_deg(fit) -> float:
        return float(np.degrees(np.arccos(np.clip((fit.R @ R_sfm)[2, 2], -1.0, 1.0))))

    alone = estimate_similarity(c_sfm, W_sfm, CameraPriors(**base))
    fits = [estimate_similarity(c_sfm, W_sfm, CameraPriors(
        **base, rel_height_m=baro + offset, rel_height_sigma_m=np.full(n, 0.3)))
        for offset in (0.0, 1000.0)]
    assert tilt_deg(alone) > 5.0 * tilt_deg(fits[0]) and tilt_deg(fits[0]) < 0.3
    assert fits[0].report["cameras_with_relative_height"] == n
    assert fits[0].report["relative_height_residual_rms_m"] < 0.5
    assert "cameras_with_relative_height" not in alone.report
    np.testing.assert_allclose(fits[1].R, fits[0].R, atol=1e-7)
    np.testing.assert_allclose(fits[1].t, fits[0].t, atol=1e-6)
    heights = fits[0].apply(c_sfm)[:, 2]
    assert heights.mean() == pytest.approx(geotags[:, 2].mean(), abs=0.05)


# ------------------------------------------------------------------------------ end to end
def test_rendered_flight_is_levelled_by_the_gimbal_to_the_bars(tmp_path):
    """12 nadir photos (3 lines of 4), pycolmap SfM, fusemap's georeference: the cameras'
    height above the cloud's ground within 1 m of the truth, up within 0.5 degrees, the
    heights relative to one another from DJI's RelativeAltitude (named in the report)."""
    pytest.importorskip("pycolmap")
    proj = Project(tmp_path / "drone")
    write_drone_project(proj, _small(seed=1))
    names = sorted(p.name for p in proj.images_dir.iterdir())
    res = sfm.run(proj.images_dir, names, tmp_path / "work",
                  sfm.SfmOptions(threads=2, mapping_attempts=1))
    assert len(res.names) >= 11
    rep = run_stage.run(proj, run_stage.RunOptions(render_view=False), sfm_result=res,
                        use_log=False, use_cache=False)
    assert rep["georeference"]["priors"]["up"] == "drone gimbal attitude (XMP)"
    assert rep["georeference"]["priors"]["heading"].startswith("drone gimbal yaw (XMP")
    geo = rep["georeference"]
    assert geo["priors"]["heights"].startswith(
        f"DJI RelativeAltitude (XMP, {len(res.names)} photos, barometric")
    assert geo["priors"]["heights"].endswith("their common offset from the EXIF geotags")
    assert geo["cameras_with_relative_height"] == len(res.names)
    assert geo["relative_height_residual_rms_m"] < 0.6  # the barometer's 0.2 m, and SfM's
    score = score_run(proj.out_dir, proj.truth_dir())
    print("drone score:", json.dumps(score))
    assert abs(score["flying_height_error_m"]) <= max_flying_height_error_m
    assert score["up_error_deg"] <= max_up_error_deg
    assert score["ground_points"] > 1000


def test_simulate_drone_command(tmp_path):
    out = tmp_path / "drone"
    assert main(["--quiet", "simulate", "drone", "--out", str(out), "--seed", "2",
                 "--gnss-sigma", "1", "1", "2"]) == EXIT_OK
    assert len(list((out / "images").iterdir())) == 20
    info = json.loads((tmp_path / "drone_truth" / "truth.json").read_text())
    assert info["scenario"] == "drone" and info["options"]["gps_sigma_m"] == [1.0, 1.0, 2.0]
    cams = json.loads((tmp_path / "drone_truth" / "cameras.json").read_text())
    assert cams["photos"] == 20 and len(cams["buildings"]) == 5
    # a second run into the same folder would mix two flights
    assert main(["--quiet", "simulate", "drone", "--out", str(out)]) == EXIT_USAGE
    assert info["options"]["radial_k1"] == 0.0 and cams["radial_k1"] == 0.0
    # a lens with radial distortion; an impossible one is refused before anything is written
    assert main(["--quiet", "simulate", "drone", "--out", str(tmp_path / "bad"),
                 "--radial-k1", "0.5"]) == EXIT_USAGE
    assert not (tmp_path / "bad").exists()
