"""The dense stage (pipeline/stages/dense.py and its dense_* modules) on a small rendered scene
with known geometry: a textured facade and the ground, seen by a few 160x120 cameras moving
sideways.

The cameras, the sparse points and their observations are the truth (no SfM), so the depth
maps, the fused points and the COLMAP files can be checked exactly: depth maps against the
ray-cast depth of the true planes, fused points against the planes, the normal-map layout
through COLMAP's own fusion, memory per photo while streaming, and the same bytes whatever the
thread count.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cache import StageCache
from pipeline.simulate.render import Plane, Scene, SceneOptions, render
from pipeline.stages import dense, dense_views, dense_workspace

pycolmap = pytest.importorskip("pycolmap")

#: depth maps of the rendered planes against the true depth
min_valid_share = 0.5  # of the pixels that see a surface, with a depth
max_median_rel_error = 0.005
min_within_2pct = 0.85  # of the pixels with a depth
#: fused points against the true planes, metres (the cameras stand 5 m from the facade)
max_fused_median_m = 0.01
min_fused_within_3cm = 0.9
min_fused_points = 2000
#: perfect maps through COLMAP's fusion: the share of them that becomes consistent points
min_perfect_fused_share = 0.02
#: streaming: the peak traced memory of the last photo against the first (no growth)
max_peak_growth = 1.15

W, H, F = 160, 120, 150.0


def _look(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """world_from_camera (x right, y down, z forward) looking along +y turned by yaw (about
    up) and tilted down by pitch."""
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    z = np.array([np.sin(a) * np.cos(b), np.cos(a) * np.cos(b), -np.sin(b)])
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _scene() -> Scene:
    ground = Plane(np.array([-20.0, -5.0, -1.4]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                   40.0, 30.0, seed=11, tint_rgb=np.array([0.6, 0.58, 0.5], np.float32),
                   kind="ground")
    facade = Plane(np.array([-20.0, 5.0, -1.4]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]),
                   40.0, 12.0, seed=12, tint_rgb=np.array([0.8, 0.7, 0.6], np.float32))
    return Scene(planes=[ground, facade])


def _true_depth(scene: Scene, R_wc: np.ndarray, c: np.ndarray, K: np.ndarray, w: int, h: int):
    """z-depth of the first plane on the ray through the point (col, row) of each pixel (the
    depth maps' grid), and that plane's index."""
    jj, ii = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1], np.ones_like(jj)], -1)
    dw = rays @ R_wc.T
    depth = np.full((h, w), np.inf)
    which = np.full((h, w), -1)
    for k, pl in enumerate(scene.planes):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((pl.origin_enu_m - c) @ pl.normal) / (dw @ pl.normal)
        X = c + t[..., None] * dw
        a = (X - pl.origin_enu_m) @ pl.axis_a
        b = (X - pl.origin_enu_m) @ pl.axis_b
        hit = (t > 0.05) & (t < depth) & (a >= 0) & (a <= pl.size_a_m) & (b >= 0) & (
            b <= pl.size_b_m)
        depth[hit] = t[hit]
        which[hit] = k
    return depth, which


def _distance_to_scene(scene: Scene, X: np.ndarray) -> np.ndarray:
    return np.min([np.linalg.norm(X - np.array([pl.closest_point(x) for x in X]), axis=1)
                   for pl in scene.planes], axis=0)


def _make_project(folder: Path, n_photos: int = 4, spacing_m: float = 0.4):
    """Rendered photos (PNG) and a pycolmap model with the true cameras and sparse points on
    the true planes (observed in every photo that sees them)."""
    scene = _scene()
    sopt = SceneOptions(width=W, height=H, focal_px=F, noise_sigma_dn=1.0)
    K = sopt.intrinsics()
    images = folder / "images"
    images.mkdir(parents=True)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2],
                          camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    xs = (np.arange(n_photos) - (n_photos - 1) / 2) * spacing_m
    poses = []
    for k, x in enumerate(xs):
        R_wc = _look(yaw_deg=4.0 * (k % 2) - 2.0, pitch_deg=12.0)
        c = np.array([x, 0.0, 0.0])
        img = render(scene, R_wc, c, sopt, rng=np.random.default_rng(k))
        cv2.imwrite(str(images / f"IMG_{k:02d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        poses.append((R_wc, c))
    # sparse points: a grid on the facade and the ground, projected into each photo
    rng = np.random.default_rng(5)
    pts = np.concatenate([
        np.column_stack([rng.uniform(-3, 3, 60), np.full(60, 5.0), rng.uniform(-1.2, 2.0, 60)]),
        np.column_stack([rng.uniform(-2, 2, 40), rng.uniform(2.5, 4.8, 40), np.full(40, -1.4)]),
    ])
    obs: list[list[tuple[int, int]]] = [[] for _ in pts]
    for k, (R_wc, c) in enumerate(poses):
        Xc = (pts - c) @ R_wc
        uv = Xc @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (Xc[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (
            uv[:, 1] < H)
        idx = np.nonzero(inside)[0]
        image = pycolmap.Image(name=f"IMG_{k:02d}.png", keypoints=uv[idx], camera_id=1,
                               image_id=k + 1)
        R = R_wc.T
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
        for j, p in enumerate(idx):
            obs[p].append((k + 1, j))
    for p, o in zip(pts, obs, strict=True):
        if len(o) >= 2:
            track = pycolmap.Track()
            for image_id, j in o:
                track.add_element(image_id, j)
            rec.add_point3D(p, track)
    return scene, rec, images, poses, K


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    return _make_project(tmp_path_factory.mktemp("dense"))


def _preset(**kw):
    return {**dense.DenseOptions(quality="fast", max_image_size=W).resolved(), **kw}


def _depth_map(rec, images, ref_name, preset, seed=0, threads=2):
    dense._set_threads(threads)
    views = dense_views.read_views(rec)
    points = {i: np.asarray(p.xyz) for i, p in rec.points3D.items()}
    ref = next(i for i, v in views.items() if v.name == ref_name)
    srcs = dense_views.select_sources(views, points, ref, preset["source_views"])
    cache = dense_views.ImageCache(images, 8)
    return dense.compute_depth_map(views[ref], [views[j] for j in srcs], cache,
                                   dense_views.depth_range(views[ref], points), preset, seed), \
        views[ref]


def test_depth_map_of_rendered_planes_matches_the_true_depth(project):
    scene, rec, images, poses, K = project
    (depth, normal, _, Ks), view = _depth_map(rec, images, "IMG_01.png", _preset())
    R_wc, c = poses[1]
    true, which = _true_depth(scene, R_wc, c, Ks, depth.shape[1], depth.shape[0])
    seen = np.isfinite(true)
    ok = depth > 0
    assert ok[seen].mean() >= min_valid_share
    rel = np.abs(depth[ok] - true[ok]) / true[ok]
    assert np.median(rel) <= max_median_rel_error
    assert np.mean(rel <= 0.02) >= min_within_2pct
    # the normals face the camera and are the planes' (facade: -y, ground: +z in the world)
    n_world = normal[ok] @ R_wc.T
    facade = which[ok] == 1
    assert np.median(n_world[facade, 1]) < -0.95
    assert np.median(n_world[~facade, 2]) > 0.9


@pytest.mark.parametrize("quality", ["fast", "high"])  # high: with the geometric pass
def test_fused_points_lie_on_the_true_surfaces(project, tmp_path, quality):
    scene, rec, images, _, _ = project
    opts = dense.DenseOptions(quality=quality, max_image_size=W)
    out = dense.run(rec, images, tmp_path, opts)
    assert len(out.points_xyz) >= min_fused_points
    d = _distance_to_scene(scene, out.points_xyz[::7])
    assert np.median(d) <= max_fused_median_m
    assert np.mean(d <= 0.03) >= min_fused_within_3cm
    # colours from the photos (the renderer's tints, not black), normals unit
    assert out.points_rgb.mean() > 40
    np.testing.assert_allclose(np.linalg.norm(out.points_normal, axis=1), 1.0, atol=1e-3)
    assert out.photos == len(rec.images)
    # the COLMAP workspace as COLMAP expects it
    stereo = tmp_path / "dense" / "stereo"
    for name in ("patch-match.cfg", "fusion.cfg"):
        assert (stereo / name).exists()
    assert len(list((stereo / "depth_maps").glob("*.geometric.bin"))) == len(rec.images)
    assert len(list((stereo / "normal_maps").glob("*.geometric.bin"))) == len(rec.images)
    geometric = dense.PRESETS[quality]["geom_iterations"] > 0
    assert bool(list((stereo / "depth_maps").glob("*.photometric.bin"))) == geometric


def test_normal_maps_reach_colmap_in_its_planar_layout(project, tmp_path):
    """Perfect depth and normal maps through COLMAP's fusion: with the layout COLMAP reads
    (planar) many pixels agree; the same normals written interleaved (what
    pycolmap.NormalMap.from_array does in 4.2.1) leave almost none."""
    scene, rec, images, poses, K = project
    ws = tmp_path / "ws"
    model = tmp_path / "model"
    model.mkdir()
    rec.write(str(model))
    pycolmap.undistort_images(str(ws), str(model), str(images))
    urec = pycolmap.Reconstruction(str(ws / "sparse"))
    names = []
    total = 0
    for im in urec.images.values():
        cam = urec.cameras[im.camera_id]
        Km = np.asarray(cam.calibration_matrix())
        R = np.asarray(im.cam_from_world().rotation.matrix())
        c = np.asarray(im.projection_center())
        depth, which = _true_depth(scene, R.T, c, Km, cam.width, cam.height)
        ok = np.isfinite(depth)
        n_cam = np.array([pl.normal for pl in scene.planes])[np.clip(which, 0, None)] @ R.T
        n_cam[~ok] = 0.0
        dense_workspace.write_depth_map(ws / "stereo/depth_maps" / f"{im.name}.geometric.bin",
                                        np.where(ok, depth, 0.0))
        dense_workspace.write_normal_map(ws / "stereo/normal_maps" / f"{im.name}.geometric.bin",
                                         n_cam)
        back = dense_workspace.read_mat(ws / "stereo/normal_maps" / f"{im.name}.geometric.bin")
        np.testing.assert_array_equal(back, n_cam.astype(np.float32))
        names.append(im.name)
        total += int(ok.sum())
    (ws / "stereo/fusion.cfg").write_text("".join(f"{n}\n" for n in names))
    opts = dense.DenseOptions(min_triangulation_deg=0.0, min_consistent_views=3,
                              max_normal_error_deg=10.0)
    planar = len(dense_workspace.fuse(ws, opts)[0])
    for name in names:  # the same normals, interleaved
        path = ws / "stereo/normal_maps" / f"{name}.geometric.bin"
        n = dense_workspace.read_mat(path)
        h, w, _ = n.shape
        path.write_bytes(f"{w}&{h}&3&".encode() + n.astype("<f4").tobytes())
    interleaved = len(dense_workspace.fuse(ws, opts)[0])
    assert planar >= min_perfect_fused_share * total
    assert interleaved < 0.5 * planar


def test_depth_maps_are_the_same_whatever_the_thread_count(project):
    _, rec, images, _, _ = project
    preset = _preset()
    (d1, n1, _, _), _ = _depth_map(rec, images, "IMG_02.png", preset, threads=1)
    (d2, n2, _, _), _ = _depth_map(rec, images, "IMG_02.png", preset, threads=2)
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(n1, n2)
    (d3, _, _, _), _ = _depth_map(rec, images, "IMG_02.png", preset, seed=1)
    assert not np.array_equal(d1, d3)  # the seed is used


def test_streaming_memory_does_not_grow_with_the_photos(tmp_path):
    """Depth maps of 8 photos one at a time: the peak memory traced while one photo is
    processed stays that of the first, and what is left between photos does not pile up."""
    scene, rec, images, _, _ = _make_project(tmp_path, n_photos=8, spacing_m=0.3)
    views = dense_views.read_views(rec)
    points = {i: np.asarray(p.xyz) for i, p in rec.points3D.items()}
    order = sorted(views, key=lambda i: views[i].name)
    preset = _preset()
    sources = {i: dense_views.select_sources(views, points, i, preset["source_views"])
               for i in order}
    ws = tmp_path / "ws"
    for sub in ("depth_maps", "normal_maps"):
        (ws / "stereo" / sub).mkdir(parents=True)
    (ws / "images").symlink_to(images)
    peaks, current = [], []
    real = dense.compute_depth_map

    def traced(*a, **k):
        tracemalloc.reset_peak()
        out = real(*a, **k)
        peaks.append(tracemalloc.get_traced_memory()[1])
        return out

    dense._set_threads(1)
    real(views[order[0]], [views[j] for j in sources[order[0]]], dense_views.ImageCache(images, 2),
         dense_views.depth_range(views[order[0]], points), preset, 0)
    tracemalloc.start()
    try:
        dense.compute_depth_map = traced
        before = tracemalloc.get_traced_memory()[0]
        dense._cpu_depth_maps(ws, views, points, order, sources, preset,
                              dense.DenseOptions(), lambda msg: None)
        current.append(tracemalloc.get_traced_memory()[0] - before)
    finally:
        dense.compute_depth_map = real
        tracemalloc.stop()
    assert len(peaks) == 8
    assert max(peaks[1:]) <= max_peak_growth * peaks[0]
    # after the loop only the bounded image cache remains (12 small photos at most)
    assert current[0] < dense.IMAGE_CACHE * W * H * 4 * 2 + 2_000_000


def test_sources_come_from_both_sides_and_share_points(project):
    _, rec, _, _, _ = project
    views = dense_views.read_views(rec)
    points = {i: np.asarray(p.xyz) for i, p in rec.points3D.items()}
    ref = next(i for i, v in views.items() if v.name == "IMG_01.png")
    two = dense_views.select_sources(views, points, ref, 2)
    # IMG_00 lies left of IMG_01, IMG_02 and IMG_03 right of it: one of each side first
    names = {views[j].name for j in two}
    assert "IMG_00.png" in names and names & {"IMG_02.png", "IMG_03.png"}
    assert len(dense_views.select_sources(views, points, ref, 10)) == 3
    assert ref not in dense_views.select_sources(views, points, ref, 10)


def test_options_presets_and_errors():
    o = dense.DenseOptions()
    assert o.enabled and o.quality == "default"
    assert o.resolved()["max_image_size"] == dense.PRESETS["default"]["max_image_size"]
    assert dense.DenseOptions(max_image_size=200, source_views=1).resolved()["top_k"] == 1
    with pytest.raises(dense.FusemapError, match="quality"):
        dense.DenseOptions(quality="best").resolved()


def test_density_over_occupied_cells_and_hull():
    g = np.stack(np.meshgrid(np.arange(0, 10, 0.1), np.arange(0, 4, 0.1)), -1).reshape(-1, 2)
    xyz = np.column_stack([g, np.zeros(len(g))])
    d = dense.density(xyz, cell_m=0.5)
    assert d["occupied_m2"] == pytest.approx(40.0)
    assert d["per_m2_occupied"] == pytest.approx(len(g) / 40.0)
    assert d["hull_m2"] == pytest.approx(9.9 * 3.9, rel=1e-6)
    assert dense.density(xyz[:2])["per_m2_hull"] == 0.0


def test_cached_stage_is_reused(project, tmp_path):
    _, rec, images, _, _ = project
    cache = StageCache(tmp_path / "cache")
    opts = dense.DenseOptions(quality="fast", max_image_size=96)
    first = dense.run(rec, images, tmp_path / "a", opts, cache=cache)
    again = dense.run(rec, images, tmp_path / "b", opts, cache=cache)
    assert cache.hits == ["dense"]
    np.testing.assert_array_equal(first.points_xyz, again.points_xyz)
    assert again.method == first.method and again.timings_s == first.timings_s


@pytest.mark.skipif(not getattr(pycolmap, "has_cuda", False), reason="needs CUDA")
def test_gpu_patch_match_on_the_rendered_planes(project, tmp_path):  # pragma: no cover
    scene, rec, images, _, _ = project
    out = dense.run(rec, images, tmp_path, dense.DenseOptions(quality="fast", gpu=True))
    assert "CUDA" in out.method
    d = _distance_to_scene(scene, out.points_xyz[::7])
    assert np.median(d) <= max_fused_median_m


def test_points_the_other_photos_see_through_are_dropped():
    """Three photos over a flat floor 4 m below them (their depth maps: the floor).  A point on
    the floor is seen by all three and kept; a point 1 m under the floor (what a wrong far
    depth fuses into) is occluded in all three and dropped; a point in the air above the floor
    is neither seen nor occluded and kept; a floor point that one photo sees behind a post
    (occluded there, seen by the other two) is kept."""
    w, h, f = 80, 60, 60.0
    K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    R = np.eye(3)  # cameras look along +z (the floor is z = 4 in the SfM frame)
    centres = [np.array([x, 0.0, 0.0]) for x in (-0.5, 0.0, 0.5)]
    maps = []
    for k, c in enumerate(centres):
        D = np.full((h, w), 4.0, np.float32)  # the floor: depth 4 at every pixel
        if k == 0:
            D[:, : w // 2] = 0.0  # no depth on this photo's left half
            D[20:31, 58:67] = 2.0  # a post 2 m away
        maps.append((D, K, R, -R @ c))
    xyz = np.array([[0.1, 0.2, 4.0],     # on the floor
                    [0.1, 0.2, 5.0],     # under it
                    [0.1, 0.2, 2.0],     # in the air
                    [1.0, -0.3, 4.0]])   # on the floor, behind the post in p0
    drop, seen, occluded = dense_workspace.occluded_points(xyz, maps)
    assert seen.tolist()[:3] == [3, 0, 0] and occluded.tolist()[:3] == [0, 3, 0]
    assert drop.tolist()[:3] == [False, True, False]
    assert (seen[3], occluded[3], drop[3]) == (2, 1, False)
