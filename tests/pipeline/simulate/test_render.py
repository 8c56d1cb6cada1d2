"""The synthetic street renderer: textured, deterministic, a true pinhole, and SfM-able."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from pipeline.simulate.render import (
    CAMERA_FROM_DEVICE,
    Marker,
    SceneOptions,
    build_scene,
    distort_normalized,
    photo_times,
    render,
    render_photos,
    render_radial,
    undistort_normalized,
)
from pipeline.simulate.walk import SimulationOptions, simulate
from pipeline.stages.georef import umeyama

min_image_std_dn = 20.0  # a textured frame, not a blank one
max_marker_error_px = 1.5  # marker centroid vs the pinhole projection of its centre
min_registered = 10  # of 12 photos, in one model
max_centre_rmse_m = 0.1  # SfM camera centres vs the truth after a similarity fit


def _street(length_m: float = 60.0) -> np.ndarray:
    """A straight path east along y = 0, 0.5 m apart, at the phone's height (u = 0)."""
    e = np.arange(0.0, length_m, 0.5)
    return np.column_stack([e, np.zeros_like(e), np.zeros_like(e)])


def _look_at(centre: np.ndarray, target: np.ndarray, yaw_deg: float = 0.0,
             roll_deg: float = 0.0) -> np.ndarray:
    """world_from_camera (x right, y down, z forward) looking at target, then turned by yaw
    (about world up) and rolled (about the optical axis)."""
    up = np.array([0.0, 0.0, 1.0])
    z = (target - centre) / np.linalg.norm(target - centre)
    a = np.deg2rad(yaw_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    z = Rz @ z
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    b = np.deg2rad(roll_deg)
    roll = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1.0]])
    return np.column_stack([x, y, z]) @ roll


def _project(K: np.ndarray, world_from_camera: np.ndarray, centre: np.ndarray,
             p: np.ndarray) -> np.ndarray:
    q = K @ (world_from_camera.T @ (p - centre))
    return q[:2] / q[2]


def test_camera_from_device_is_the_rear_camera():
    np.testing.assert_array_equal(CAMERA_FROM_DEVICE, np.diag([1.0, -1.0, -1.0]))
    assert np.linalg.det(CAMERA_FROM_DEVICE) == pytest.approx(1.0)


def test_photo_times():
    np.testing.assert_allclose(photo_times(0.0, 10.0, 2.0), [0, 2, 4, 6, 8])
    np.testing.assert_allclose(photo_times(7.0, 30.0), np.arange(7.0, 30.0, 2.0))
    assert photo_times(3.0, 3.0).size == 0
    with pytest.raises(ValueError, match="every_s"):
        photo_times(0.0, 10.0, 0.0)
    with pytest.raises(ValueError, match="t0_s <= t1_s"):
        photo_times(5.0, 1.0)


def test_facades_line_the_street_and_keep_clear_of_the_path():
    options = SceneOptions(seed=3)
    traj = _street()
    scene = build_scene(traj, options)
    ground = scene.planes[0]
    assert ground.kind == "ground"
    assert ground.origin_enu_m[2] == pytest.approx(options.ground_u_m)
    facades = scene.facades
    assert len(facades) >= 8  # both sides of a 60 m street
    for f in facades:
        a = f.origin_enu_m[:2]
        b = a + f.axis_a[:2] * f.size_a_m
        assert abs(a[1]) >= options.clearance_m and abs(b[1]) >= options.clearance_m
        assert np.sign(a[1]) == np.sign(b[1])  # never across the path
        assert options.facade_height_m[0] <= f.size_b_m <= options.facade_height_m[1]
    sides = {np.sign(f.origin_enu_m[1]) for f in facades}
    assert sides == {-1.0, 1.0}
    with pytest.raises(ValueError, match="shape"):
        build_scene(np.zeros((5, 2)), options)


def test_frame_is_textured_and_deterministic():
    options = SceneOptions(seed=5)
    scene = build_scene(_street(), options)
    R = _look_at(np.zeros(3), np.array([10.0, 0.0, -2.0]))
    t = time.perf_counter()
    image = render(scene, R, np.zeros(3), options)
    elapsed = time.perf_counter() - t
    assert image.shape == (options.height, options.width, 3) and image.dtype == np.uint8
    assert image.std() > min_image_std_dn
    again = render(scene, R, np.zeros(3), options)
    assert image.tobytes() == again.tobytes()
    other = render(build_scene(_street(), SceneOptions(seed=6)), R, np.zeros(3), options)
    assert other.tobytes() != image.tobytes()
    print(f"render {elapsed:.3f} s per {options.width}x{options.height} frame")


@pytest.mark.parametrize(("yaw_deg", "roll_deg", "lift_m"),
                         [(0.0, 0.0, 0.0), (12.0, 0.0, 0.4), (-9.0, 25.0, -0.3)])
def test_marker_lands_where_the_pinhole_model_puts_it(yaw_deg, roll_deg, lift_m):
    options = SceneOptions(seed=2)
    scene = build_scene(_street(), options)
    facade = min(scene.facades, key=lambda f: abs(f.origin_enu_m[0] + f.size_a_m / 2 - 30.0))
    n = facade.normal * np.sign(-facade.origin_enu_m[1] * facade.normal[1])  # towards the path
    # a known point on the facade, 2.2 m above the ground, two thirds along it
    p = facade.origin_enu_m + facade.axis_a * facade.size_a_m * 2 / 3 + facade.axis_b * 2.2
    scene.markers.append(Marker(p, radius_m=0.06))
    centre = p + 3.5 * n + np.array([-1.0, 0.0, lift_m])
    R = _look_at(centre, p, yaw_deg, roll_deg)
    image = render(scene, R, centre, options).astype(int)
    magenta = (image[..., 0] > 200) & (image[..., 1] < 60) & (image[..., 2] > 200)
    assert magenta.sum() > 50
    rows, cols = np.nonzero(magenta)
    centroid = np.array([cols.mean(), rows.mean()]) + 0.5  # pixel (i, j) is centred at +0.5
    predicted = _project(options.intrinsics(), R, centre, p)
    assert np.linalg.norm(centroid - predicted) < max_marker_error_px


def test_a_distorted_lens_puts_the_marker_where_colmaps_simple_radial_model_does():
    """render_radial against pycolmap's own SIMPLE_RADIAL camera: a marker off the image
    centre (where k1 = -0.1 moves it ~8 px) lands where COLMAP projects it; k1 = 0 is the
    pinhole renderer to the byte."""
    pycolmap = pytest.importorskip("pycolmap")
    options = SceneOptions(seed=2)
    scene = build_scene(_street(), options)
    facade = min(scene.facades, key=lambda f: abs(f.origin_enu_m[0] + f.size_a_m / 2 - 30.0))
    n = facade.normal * np.sign(-facade.origin_enu_m[1] * facade.normal[1])
    p = facade.origin_enu_m + facade.axis_a * facade.size_a_m * 2 / 3 + facade.axis_b * 2.2
    scene.markers.append(Marker(p, radius_m=0.06))
    centre = p + 3.5 * n + np.array([-1.0, 0.0, 0.3])
    R = _look_at(centre, p, 27.0, 14.0)  # the marker towards a corner
    k1 = -0.1
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=options.width, height=options.height,
                          params=[options.focal_px, options.width / 2, options.height / 2, k1])
    xc = R.T @ (p - centre)
    predicted = cam.img_from_cam(xc[None, :] / xc[2])[0]
    pinhole = _project(options.intrinsics(), R, centre, p)
    assert np.linalg.norm(predicted - pinhole) > 5.0  # the distortion matters here
    image = render_radial(scene, R, centre, options, k1).astype(int)
    magenta = (image[..., 0] > 200) & (image[..., 1] < 60) & (image[..., 2] > 200)
    assert magenta.sum() > 30
    rows, cols = np.nonzero(magenta)
    centroid = np.array([cols.mean(), rows.mean()]) + 0.5
    assert np.linalg.norm(centroid - predicted) < max_marker_error_px
    # the inverse model against COLMAP's, and k1 = 0 is render itself
    xy = np.array([[0.41, -0.3], [-0.2, 0.35], [0.0, 0.0]])
    xd, yd = undistort_normalized(xy[:, 0], xy[:, 1], k1)
    img = np.column_stack([xy[:, 0] * options.focal_px + options.width / 2,
                           xy[:, 1] * options.focal_px + options.height / 2])
    assert np.allclose(np.column_stack([xd, yd]), cam.cam_from_img(img), atol=1e-9)
    assert np.allclose(np.column_stack(distort_normalized(xd, yd, k1)), xy, atol=1e-9)
    assert render_radial(scene, R, centre, options, 0.0).tobytes() == render(
        scene, R, centre, options).tobytes()


def test_render_photos_follow_the_truth_through_the_rear_camera():
    sim = simulate(SimulationOptions(scenario="walk", duration_s=12.0, seed=4))
    options = SceneOptions(seed=4, width=96, height=72, focal_px=75.0)
    scene = build_scene(sim.truth_enu_m, options)
    photos = render_photos(sim, scene, options, every_s=2.5, time_offset_s=1.0)
    np.testing.assert_allclose([p["t_s"] for p in photos], [1.0, 3.5, 6.0, 8.5, 11.0])
    for p in photos:
        k = int(np.argmin(np.abs(sim.truth_t_s - p["t_s"])))
        assert np.linalg.norm(p["centre_enu_m"] - sim.truth_enu_m[k]) < 0.02
        R_wd, R_wc = p["world_from_device"], p["world_from_camera"]
        np.testing.assert_allclose(R_wc, R_wd @ CAMERA_FROM_DEVICE.T, atol=1e-12)
        cos = np.clip(np.trace(sim.truth_world_from_device[k].T @ R_wd) / 2 - 0.5, -1, 1)
        assert np.rad2deg(np.arccos(cos)) < 1.0  # within 5 ms of the truth
        # the walk's reading hold: the rear camera (-device z) looks ~35 degrees down, and the
        # image's y axis points down
        elevation = np.rad2deg(np.arcsin(R_wc[2, 2]))
        assert -42.0 < elevation < -28.0
        assert R_wc[2, 1] < -0.5
        assert p["image"].shape == (72, 96, 3)
    lifted = render_photos(sim, scene, options, every_s=2.5, time_offset_s=1.0, lift_deg=25.0)
    for p, q in zip(photos, lifted, strict=True):
        assert np.rad2deg(np.arcsin(q["world_from_camera"][2, 2])) == pytest.approx(
            np.rad2deg(np.arcsin(p["world_from_camera"][2, 2])) + 25.0, abs=5.0)
        np.testing.assert_allclose(q["world_from_camera"][:, 0], p["world_from_camera"][:, 0],
                                   atol=1e-9)  # lifting turns about device (= camera) x


def test_sfm_reconstructs_the_rendered_walk(tmp_path):
    """12 photos along the first straight leg of a walk (seed 1) -> pycolmap -> camera centres
    that match the truth up to a similarity.

    Two departures from "12 photos at 2 s along the first 30 s", both forced by the walk's
    geometry (measured): the reading hold looks 35 degrees down and sees only the ground within
    ~9 m, so no two photos but neighbours share a point and incremental mapping builds no model
    (not even at 1 s spacing); the phone is lifted 25 degrees for the shots.  And the 90 degree
    turn at 17-21 s, sampled every 2 s, turns the 65 degree field of view by 45 degrees a shot,
    which splits the model in two; the photos are 1 s apart on the straight leg (5.5-16.5 s).
    """
    pycolmap = pytest.importorskip("pycolmap")
    pycolmap.logging.minloglevel = 2
    sim = simulate(SimulationOptions(scenario="walk", duration_s=18.0, seed=1))
    options = SceneOptions(seed=1)
    scene = build_scene(sim.truth_enu_m, options)
    photos = render_photos(sim, scene, options, every_s=1.0, time_offset_s=5.5, t1_s=17.0,
                           lift_deg=25.0)
    assert len(photos) == 12
    images = tmp_path / "images"
    images.mkdir()
    names = []
    for k, p in enumerate(photos):
        names.append(f"IMG_{k:03d}.jpg")
        cv2.imwrite(str(images / names[-1]), p["image"][:, :, ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 92])
    database = tmp_path / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_PINHOLE"
    reader.camera_params = f"{options.focal_px},{options.width / 2},{options.height / 2}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 640
    extraction.num_threads = 2
    extraction.sift.max_num_features = 2048
    extraction.sift.first_octave = 0  # no upsampling: 3x faster, plenty of features here
    timings = {}
    t = time.perf_counter()
    pycolmap.extract_features(database, images, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    timings["extract"] = time.perf_counter() - t
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 5
    t = time.perf_counter()
    pycolmap.match_sequential(database, pairing_options=pairing, device=pycolmap.Device.cpu)
    timings["match"] = time.perf_counter() - t
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.ba_refine_focal_length = False  # the intrinsics are exact
    mapping.ba_refine_principal_point = False
    mapping.ba_refine_extra_params = False
    # a walk looking ahead is forward motion with small triangulation angles: COLMAP's default
    # initial-pair rules (forward motion <= 0.95, angle >= 16 deg) fail on seed 4 of 1-6
    mapping.mapper.init_max_forward_motion = 1.0
    mapping.mapper.init_min_tri_angle = 4.0
    mapping.random_seed = 0
    mapping.num_threads = 2
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(database, images, tmp_path / "sparse", options=mapping)
    timings["map"] = time.perf_counter() - t
    print("SfM timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items()))
    assert models, "pycolmap built no model"
    model = max(models.values(), key=lambda m: m.num_reg_images())
    registered = sorted(im.name for im in model.images.values())
    assert len(registered) >= min_registered
    by_name = {im.name: im for im in model.images.values()}
    sfm = np.array([by_name[n].projection_center() for n in registered])
    truth = np.array([photos[names.index(n)]["centre_enu_m"] for n in registered])
    s, R, t_enu = umeyama(sfm, truth)
    residual = truth - (s * sfm @ R.T + t_enu)
    rmse = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    print(f"SfM: {len(registered)}/12 registered, centre RMSE {rmse:.4f} m")
    assert rmse < max_centre_rmse_m
