"""The OpenCV SfM front end (pipeline.stages.sfm_frontend, its matcher sfm_matching): features
in a COLMAP database that pycolmap reads back, keypoints where pycolmap's own SIFT puts them
(EXIF orientation included), the unrounded descriptors (sfm_sift) against OpenCV's rounded
ones, the block matcher against a brute-force reference, the right pairs
(sfm_options.image_pairs) verified on a rendered sequence, and the whole SfM registering the
sample walk's photos."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.options import apply_section
from pipeline.photos import read_photo_meta, write_photo_exif
from pipeline.stages import sfm, sfm_frontend, sfm_matching, sfm_options, sfm_sift

pycolmap = pytest.importorskip("pycolmap")

ROOT = Path(__file__).resolve().parents[3]
WALK = ROOT / "sample_projects" / "walk" / "images"
TRUTH = ROOT / "sample_projects" / "walk_truth" / "cameras.json"
NAMES = sorted(p.name for p in WALK.iterdir())


def _db(path: Path):
    return pycolmap.Database.open(str(path))


def _names_ids(path: Path) -> dict[str, int]:
    db = _db(path)
    try:
        return {im.name: im.image_id for im in db.read_all_images()}
    finally:
        db.close()


def _camera(c) -> tuple:
    return (str(c.model), c.width, c.height, tuple(np.round(c.params, 9)),
            c.has_prior_focal_length)


def _colmap_features(images: Path, names: list[str], work: Path, **kw) -> Path:
    """pycolmap's own extraction of ``names``, for reference."""
    sfm.quiet_pycolmap()
    db = work / "colmap.db"
    sfm.extract_colmap(db, images, names, sfm.SfmOptions(threads=1, **kw))
    return db


def _median_offset(ref: np.ndarray, got: np.ndarray) -> tuple[np.ndarray, int]:
    """Median position offset of ``got``'s keypoints from the same keypoints in ``ref``
    (nearest within 1 px at a similar scale) and how many were paired."""
    from scipy.spatial import cKDTree

    s_ref = np.hypot(ref[:, 2], ref[:, 3])
    s_got = np.hypot(got[:, 2], got[:, 3])
    d, i = cKDTree(ref[:, :2]).query(got[:, :2])
    ok = (d < 1.0) & (np.abs(np.log(s_got / s_ref[i])) < 0.2)
    return np.median(got[ok, :2] - ref[i[ok], :2], axis=0), int(ok.sum())


def test_sizes_and_decode_factors():
    assert sfm_frontend.extraction_size(4032, 3024, 1024) == (1024, 768)
    assert sfm_frontend.extraction_size(640, 480, 1024) == (640, 480)  # never upscaled
    assert sfm_frontend.extraction_size(3024, 4032, 1000) == (750, 1000)  # int(), as COLMAP
    # the largest reduction that still gives the extraction size (libjpeg: ceil(side / f))
    assert sfm_frontend.decode_factor(4032, 3024, (1024, 768)) == 2
    assert sfm_frontend.decode_factor(4032, 3024, (1008, 756)) == 4
    assert sfm_frontend.decode_factor(4032, 3024, (504, 378)) == 8
    assert sfm_frontend.decode_factor(641, 479, (320, 239)) == 2
    assert sfm_frontend.decode_factor(640, 480, (640, 480)) == 1


def test_features_are_capped_as_colmap_caps_its_own():
    """Whole DoG levels from the coarsest down until the detections exceed the cap (the level
    that crosses it kept whole), at most two orientations per detection (the smallest angles),
    OpenCV's packed octave (octave & 255, layer << 8) read as a level."""
    def packed(octave, layer):
        return (octave & 255) | (layer << 8) | (17 << 16)

    rows = []  # (packed octave, x, y, angle)
    for (octave, layer), n in (((1, 2), 5), ((0, 3), 4), ((-1, 1), 3)):
        for i in range(n):
            rows.append((packed(octave, layer), 10.0 * i, 3.0 * layer + octave, 40.0))
    rows.append((packed(0, 3), 0.0, 3.0 * 3, 300.0))  # detection 0 of (0, 3): 3 orientations
    rows.append((packed(0, 3), 0.0, 3.0 * 3, 10.0))
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(rows))  # OpenCV's order does not matter
    a = np.array(rows, dtype=np.float64)[perm]
    keep = sfm_frontend.colmap_selection(a[:, 0].astype(np.int64), a[:, 1:3], a[:, 3], 6)
    kept = a[keep]
    levels = {int(o) for o in kept[:, 0]}
    assert levels == {packed(1, 2), packed(0, 3)}  # 5 detections, then 4 more: over 6, kept
    assert len(kept) == 5 + 4 + 1  # one detection with two of its three orientations
    triple = kept[(kept[:, 0] == packed(0, 3)) & (kept[:, 1] == 0.0)]
    assert sorted(triple[:, 3]) == [10.0, 40.0]
    assert list(kept[:5, 0]) == [packed(1, 2)] * 5  # coarsest first
    # under the cap everything is kept (each detection at most twice)
    assert len(sfm_frontend.colmap_selection(a[:, 0].astype(np.int64), a[:, 1:3], a[:, 3],
                                             100)) == 12 + 1


def test_root_sift_is_stored_as_colmap_stores_its_own(rng):
    d = rng.uniform(0, 200, (50, 128)).astype(np.float32)
    u = sfm_frontend.root_sift_uint8(d)
    assert u.dtype == np.uint8 and u.shape == (50, 128)
    ref = np.sqrt(d / d.sum(1, keepdims=True))  # unit L2 norm
    assert np.allclose(np.linalg.norm(ref, axis=1), 1.0, atol=1e-5)
    assert np.array_equal(u, np.minimum(np.round(512 * ref), 255).astype(np.uint8))
    # one dominant bin: clipped at 255, as COLMAP's FeatureDescriptorsToUnsignedByte
    one = np.zeros((1, 128), np.float32)
    one[0, 3] = 1.0
    assert sfm_frontend.root_sift_uint8(one)[0, 3] == 255


def test_float_descriptors_are_opencvs_unrounded():
    """sfm_sift's descriptors of OpenCV's keypoints, rounded at norm 512, are OpenCV's own
    (which come out rounded); unrounded they are unit vectors with fractional bins."""
    img = cv2.imread(str(WALK / NAMES[0]), cv2.IMREAD_GRAYSCALE)
    sift = cv2.SIFT_create(nOctaveLayers=sfm_frontend.SIFT_OCTAVE_LAYERS,
                           contrastThreshold=sfm_frontend.SIFT_CONTRAST_THRESHOLD,
                           edgeThreshold=sfm_frontend.SIFT_EDGE_THRESHOLD,
                           enable_precise_upscale=sfm_frontend.SIFT_PRECISE_UPSCALE)
    kps, ref = sift.detectAndCompute(img, None)
    assert np.array_equal(ref, np.round(ref))  # OpenCV's float32 descriptors: integers
    a = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], np.float64)
    octave = np.array([k.octave for k in kps], np.int64)
    assert len(np.unique(octave & 255)) >= 3  # octaves -1 (doubled), 0, 1, ...
    got = sfm_sift.descriptors(img, octave, a[:, :2], a[:, 2], a[:, 3],
                               sfm_frontend.SIFT_OCTAVE_LAYERS, sfm_frontend.SIFT_PRECISE_UPSCALE)
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-4)
    diff = np.abs(np.round(512 * got) - ref)
    assert diff.max() <= 1 and (diff == 0).mean() > 0.999
    assert np.mean(np.abs(512 * got - np.round(512 * got)) > 0.1) > 0.5  # not integers


def test_extraction_writes_what_pycolmap_reads_back(tmp_path):
    names = NAMES[:3]
    db = tmp_path / "database.db"
    # 320 px: the JPEG decoded at half size, keypoints scaled back to the 640x480 camera
    opt = sfm.SfmOptions(max_image_size=320, max_num_features=1500, threads=2)
    stats = sfm_frontend.extract(db, WALK, names, opt)
    assert stats["photos"] == 3 and stats["decode_factors"] == {"2": 3}
    ref = _colmap_features(WALK, names, tmp_path, max_image_size=320)
    d, r = _db(db), _db(ref)
    try:
        # cameras, images, frames and pose priors as pycolmap's own extraction makes them
        assert [_camera(c) for c in d.read_all_cameras()] == \
            [_camera(c) for c in r.read_all_cameras()]
        assert sorted(im.name for im in d.read_all_images()) == names
        assert d.num_frames() == r.num_frames() == 3 and d.num_rigs() == r.num_rigs() == 1
        by_name_r = {im.name: im.image_id for im in r.read_all_images()}
        priors_r = {pp.corr_data_id.id: pp for pp in r.read_all_pose_priors()}
        for pp in d.read_all_pose_priors():
            name = d.read_image(pp.corr_data_id.id).name
            ref_pp = priors_r[by_name_r[name]]
            assert pp.coordinate_system == ref_pp.coordinate_system
            assert np.allclose(pp.position, ref_pp.position)
            assert np.allclose(pp.gravity, ref_pp.gravity)
        cam = d.read_all_cameras()[0]
        for im in d.read_all_images():
            kp = d.read_keypoints(im.image_id)
            desc = d.read_descriptors(im.image_id)
            assert kp.dtype == np.float32 and kp.shape[1] == 6 and 300 < len(kp) <= 1500
            assert desc.type == pycolmap.FeatureExtractorType.SIFT
            assert desc.data.dtype == np.uint8 and desc.data.shape == (len(kp), 128)
            # in the camera's (full-size) pixels, not the decoded half-size ones
            assert kp[:, 0].min() >= 0 and kp[:, 0].max() <= cam.width
            assert kp[:, 1].min() >= 0 and kp[:, 1].max() <= cam.height
            assert kp[:, 0].max() > 0.9 * cam.width
            # RootSIFT at COLMAP's scale: unit vectors times 512
            norms = np.linalg.norm(desc.data.astype(float), axis=1)
            assert np.all(np.abs(norms - 512) < 20)
            # where pycolmap's own SIFT finds the same keypoints (pixel-centre convention)
            off, paired = _median_offset(r.read_keypoints(by_name_r[im.name]), kp)
            assert paired > 200 and np.all(np.abs(off) < 0.1), off
    finally:
        d.close()
        r.close()


@pytest.mark.parametrize("orientation", [6, 8])
def test_exif_orientation_keeps_colmaps_camera(tmp_path, orientation):
    """COLMAP's camera is the stored pixel grid (a portrait-stored photo of Orientation 6 or 8 has
    a portrait camera, its keypoints in stored pixels; the flag only sets the gravity prior):
    OpenCV must not apply the rotation either."""
    img = cv2.imread(str(WALK / NAMES[4]))
    assert img is not None
    rot = cv2.ROTATE_90_COUNTERCLOCKWISE if orientation == 6 else cv2.ROTATE_90_CLOCKWISE
    stored = cv2.rotate(img, rot)  # 480 wide, 640 high, to be shown rotated back
    ok, jpg = cv2.imencode(".jpg", stored, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    src = tmp_path / "images"
    src.mkdir()
    write_photo_exif(jpg.tobytes(), src / "rot.jpg", orientation=orientation,
                     focal_length_35mm=26, lat_deg=10.0, lon_deg=20.0, alt_m=5.0)
    db = tmp_path / "database.db"
    sfm_frontend.extract(db, src, ["rot.jpg"], sfm.SfmOptions(threads=1))
    ref = _colmap_features(src, ["rot.jpg"], tmp_path)
    d, r = _db(db), _db(ref)
    try:
        cam, ref_cam = d.read_all_cameras()[0], r.read_all_cameras()[0]
        assert (cam.width, cam.height) == (ref_cam.width, ref_cam.height) == (480, 640)
        assert _camera(cam) == _camera(ref_cam)
        assert np.allclose(d.read_all_pose_priors()[0].gravity,
                           r.read_all_pose_priors()[0].gravity)
        kp = d.read_keypoints(1)
        assert kp[:, 0].max() <= 480 and kp[:, 1].max() <= 640 and kp[:, 1].max() > 600
        off, paired = _median_offset(r.read_keypoints(1), kp)
        assert paired > 500 and np.all(np.abs(off) < 0.1), off
    finally:
        d.close()
        r.close()


def _reference_matches(a: np.ndarray, b: np.ndarray) -> set[tuple[int, int]]:
    """COLMAP's SIFT matching rules by brute force (float64 angles, argmax ties first)."""
    S = a.astype(np.float64) @ b.astype(np.float64).T

    def one_way(S):
        srt = np.sort(S, axis=1)
        d1 = np.arccos(np.clip(srt[:, -1] / 512**2, 0, 1))
        d2 = np.arccos(np.clip(srt[:, -2] / 512**2, 0, 1)) if S.shape[1] > 1 else np.pi / 2
        return S.argmax(1), (d1 <= 0.7) & (d1 < 0.8 * d2)

    j, ok12 = one_way(S)
    i, ok21 = one_way(S.T)
    return {(r, int(j[r])) for r in range(len(a)) if ok12[r] and ok21[j[r]] and i[j[r]] == r}


def test_block_matcher_equals_brute_force(rng):
    """Planted matches (noisy copies) among random RootSIFT descriptors, several partners in one
    block, an empty partner, ties: the same matches as the rules applied by brute force."""
    def desc(n):
        return sfm_frontend.root_sift_uint8(rng.gamma(0.6, 30.0, (n, 128)).astype(np.float32))

    a = desc(300)
    partners = []
    for n in (250, 0, 401, 17):
        b = desc(n)
        if n:
            k = min(n, 120)
            rows = rng.choice(len(a), k, replace=False)
            noisy = a[rows].astype(np.float32) + rng.normal(0, 6, (k, 128))
            b[:k] = sfm_frontend.root_sift_uint8(np.clip(noisy, 0, None) ** 2)
        partners.append(b)
    partners[2][200] = partners[2][0]  # an exact tie: no match survives the ratio test
    got = sfm_matching.match_block(a.astype(np.float32),
                                   [p.astype(np.float32) for p in partners])
    for b, m in zip(partners, got, strict=True):
        assert m.dtype == np.uint32 and m.shape[1] == 2
        assert {(int(x), int(y)) for x, y in m} == \
            (_reference_matches(a, b) if len(b) else set())
    assert len(got[0]) > 80 and len(got[1]) == 0


def test_matching_finds_the_right_pairs_on_a_rendered_sequence(tmp_path):
    """The start and the end of the walk: neighbours are verified, the two ends are not; the
    matches do not depend on the thread count."""
    names = NAMES[:4] + NAMES[-3:]
    pairs = [(a, b) for k, a in enumerate(names) for b in names[k + 1:]]
    stats = {}
    dbs = {}
    for threads in (1, 2):
        work = tmp_path / f"t{threads}"
        work.mkdir()
        db = work / "database.db"
        opt = sfm.SfmOptions(threads=threads)
        sfm_frontend.extract(db, WALK, names, opt)
        stats[threads] = sfm_frontend.match(db, pairs, opt, work)
        dbs[threads] = db
    assert stats[1] == stats[2] and stats[1]["pairs"] == len(pairs)
    ids = _names_ids(dbs[1])
    d1, d2 = _db(dbs[1]), _db(dbs[2])
    try:
        verified = set()
        for a, b in pairs:
            i, j = ids[a], ids[b]
            assert np.array_equal(d1.read_matches(i, j), d2.read_matches(i, j))
            g1, g2 = d1.read_two_view_geometry(i, j), d2.read_two_view_geometry(i, j)
            assert np.array_equal(g1.inlier_matches, g2.inlier_matches)
            if len(g1.inlier_matches) >= 15:
                verified.add((a, b))
    finally:
        d1.close()
        d2.close()
    # the two-view geometries are those pycolmap.verify_matches writes for the same matches
    ref = tmp_path / "verified.db"
    shutil.copyfile(dbs[1], ref)
    d = _db(ref)
    d.clear_two_view_geometries()
    d.close()
    listing = tmp_path / "pairs.txt"
    listing.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    pycolmap.verify_matches(str(ref), str(listing),
                            options=sfm_frontend.verification_options(0))
    d, d1 = _db(ref), _db(dbs[1])
    try:
        for a, b in pairs:
            g, g1 = (x.read_two_view_geometry(ids[a], ids[b]) for x in (d, d1))
            assert int(g.config) == int(g1.config)
            assert np.array_equal(g.inlier_matches, g1.inlier_matches)
    finally:
        d.close()
        d1.close()
    start, end = set(names[:4]), set(names[-3:])
    for group in (names[:4], names[-3:]):
        for a, b in zip(group, group[1:], strict=False):
            assert (a, b) in verified
    assert not any((a in start) != (b in start) for a, b in verified), verified
    assert not any((a in end) != (b in end) for a, b in verified)


def test_pairs_for_a_geotagged_sequence():
    names = [f"{i:03d}.jpg" for i in range(30)]
    tags: list[tuple[float, float] | None] = [(55.0 + 2e-5 * i, 13.0) for i in range(30)]
    # the OpenCV front end's "auto": overlap 10, 8 spatial neighbours, no quadratic offsets
    opt = sfm.SfmOptions(extractor="opencv")
    how, pairs = sfm.image_pairs(names, opt, tags)
    assert how.startswith("sequential (overlap 10, nearest first") and "spatial" in how
    offsets = {int(b[:3]) - int(a[:3]) for a, b in pairs}
    assert offsets == set(range(1, 11))
    assert len(pairs) == sum(min(10, 29 - i) for i in range(30))
    # pycolmap's matcher gets the same pairs, all at once (its matcher is not staged)
    assert sfm.image_pairs(names, sfm.SfmOptions(extractor="colmap", pairing="geotagged"),
                           tags) == ("sequential (overlap 10) + spatial (8 nearest geotags, "
                                     "0 more pairs)", pairs)
    # pycolmap's front end as before: a set of up to 40 photos matched exhaustively; so is a set
    # without geotags, a short one (not beyond 2 x overlap) and with "exhaustive"
    assert sfm.image_pairs(names, sfm.SfmOptions(extractor="colmap"), tags)[0] == "exhaustive"
    assert sfm.image_pairs(names, opt)[0] == "exhaustive"
    assert sfm.image_pairs(names[:20], opt, tags[:20])[0] == "exhaustive"
    assert sfm.image_pairs(names, sfm.SfmOptions(extractor="opencv", pairing="exhaustive"),
                           tags)[0] == "exhaustive"
    # a longer set as before: sequential with quadratic offsets plus the spatial neighbours
    long = [f"{i:03d}.jpg" for i in range(60)]
    how, pairs = sfm.image_pairs(long, sfm.SfmOptions(extractor="colmap"),
                                 [(55.0 + 2e-5 * i, 13.0) for i in range(60)])
    assert how.startswith("sequential (overlap 10, quadratic) + spatial")
    assert {int(b[:3]) - int(a[:3]) for a, b in pairs} >= {16, 32}


def test_extractor_option_is_checked(tmp_path):
    opt = apply_section(sfm.SfmOptions(), {"extractor": "colmap"}, tmp_path / "f.toml", "sfm")
    assert opt.extractor == "colmap"
    from pipeline.errors import BadInputError

    with pytest.raises(BadInputError, match="opencv"):
        apply_section(sfm.SfmOptions(), {"extractor": "sift"}, tmp_path / "f.toml", "sfm")
    with pytest.raises(BadInputError, match="geotagged"):
        apply_section(sfm.SfmOptions(), {"pairing": "all"}, tmp_path / "f.toml", "sfm")


def test_sfm_with_the_opencv_front_end_registers_the_walk(tmp_path):
    """Ten photos of the sample walk through the whole SfM (OpenCV features and matches,
    pycolmap's verification and mapper): all registered, the cameras where the truth has them
    (after a similarity), the same model twice on one thread.  (The walk's first ten photos are
    not used: there the mapper's focal length collapses to ~330 px with either front end, the
    cameras 3.6 m off, so they test the mapper rather than the front end.)"""
    from pipeline.stages.georef import umeyama

    names = NAMES[10:20]
    metas = [read_photo_meta(WALK / n) for n in names]
    geotags: list[tuple[float, float] | None] = [
        (m.lat_deg, m.lon_deg) if m.lat_deg is not None and m.lon_deg is not None else None
        for m in metas]
    opt = sfm.SfmOptions(extractor="opencv", threads=1)
    res = sfm.run(WALK, names, tmp_path / "a", opt, geotags=geotags)
    assert res.names == names and not res.unregistered
    assert set(res.timings_s) == {"extract", "match", "map"}
    # the pairs matched and verified, counted in the database (10 photos: every pair)
    n_pairs = int(res.matching.split("; ")[1].split()[0])
    assert res.matching.startswith("exhaustive; ") and n_pairs == 45, res.matching
    truth = {c["image"]: c["centre_enu_m"] for c in json.loads(TRUTH.read_text())["cameras"]}
    dst = np.array([truth[n] for n in res.names])
    s, R, t = umeyama(res.centres, dst)
    rmse = float(np.sqrt(np.mean(np.sum((s * res.centres @ R.T + t - dst) ** 2, axis=1))))
    assert rmse < 0.25, rmse  # metres, over a 25 m stretch (0.013 m when written)
    again = sfm.run(WALK, names, tmp_path / "b", opt, geotags=geotags)
    assert again.matching == res.matching
    assert np.array_equal(again.centres, res.centres)
    assert np.array_equal(again.points_xyz, res.points_xyz)
    shutil.rmtree(tmp_path / "a")


def test_staged_sequential_pairs_are_a_prefix_that_stops_at_a_failed_step(tmp_path):
    """A walk's sequential pairs matched nearest first: every pair matched has the result it
    has when every pair is matched, and a photo's step is matched exactly when the farthest
    pair of its previous step had enough inliers to go on (checked against matching every
    pair)."""
    names = NAMES[::3]  # photos 3 apart: the farther steps fail
    tags = [(m.lat_deg, m.lon_deg) for m in (read_photo_meta(WALK / n) for n in names)]
    opt = sfm.SfmOptions(extractor="opencv", sequential_overlap=4, spatial_neighbours=1)
    plan = sfm.pair_plan(names, opt, tags)
    step = sfm_options.SEQUENTIAL_STEP
    go_on = max(15, sfm_options.SEQUENTIAL_GO_ON_INLIERS)
    assert plan.overlap == 4 and plan.sequence == names
    assert plan.steps() == [(lo, min(lo + step - 1, 4)) for lo in range(1, 5, step)]
    assert "nearest first" in plan.how
    # the union is what image_pairs (and pycolmap's matcher) gets, and unstaged the same pairs
    assert set(sfm.image_pairs(names, opt, tags)[1]) == set(plan.all_pairs())
    unstaged = sfm.pair_plan(names, sfm.SfmOptions(extractor="opencv", sequential_overlap=4,
                                                   spatial_neighbours=1, sequential_stop=False),
                             tags)
    assert unstaged.overlap == 0 and set(unstaged.pairs) == set(plan.all_pairs())
    full_db, staged_db = tmp_path / "full.db", tmp_path / "staged.db"
    sfm_frontend.extract(full_db, WALK, names, opt)
    shutil.copyfile(full_db, staged_db)
    full = sfm_frontend.match(full_db, plan.all_pairs(), opt, tmp_path)
    staged = sfm_frontend.match(staged_db, plan, opt, tmp_path)
    assert full["pairs"] == len(plan.all_pairs()) and full["pairs_skipped"] == 0
    assert staged["pairs"] + staged["pairs_skipped"] == full["pairs"]
    assert staged["pairs_skipped"] > 0
    ids = _names_ids(full_db)

    def inliers(path: Path) -> dict[tuple[str, str], int]:
        d = _db(path)
        try:
            out = {}
            for a, b in plan.all_pairs():
                i, j = sorted((ids[a], ids[b]))
                if d.exists_matches(i, j):
                    out[(a, b)] = len(d.read_two_view_geometry(i, j).inlier_matches)
            return out
        finally:
            d.close()

    got, ref = inliers(staged_db), inliers(full_db)
    assert len(ref) == full["pairs"] and len(got) == staged["pairs"]
    assert all(ref[p] == n for p, n in got.items())  # a pair's result is its own
    assert sum(n >= 15 for n in got.values()) == staged["verified_pairs"]
    always = set(plan.pairs)
    for i in range(len(names)):
        reach = True  # the photo's next step is matched
        for lo, hi in plan.steps():
            for d in range(lo, hi + 1):
                if i + d < len(names) and (names[i], names[i + d]) not in always:
                    assert ((names[i], names[i + d]) in got) == reach, (i, d)
            far = (names[i], names[i + hi]) if i + hi < len(names) else None
            reach = reach and far is not None and ref[far] >= go_on
    # what it saves: the pairs skipped are (nearly all) pairs too weak to go on from
    skipped = [p for p in ref if p not in got]
    assert sum(ref[p] >= go_on for p in skipped) <= len(skipped) // 4


def test_keypoints_are_where_colmaps_sift_finds_them(tmp_path):
    """The front end's keypoints against pycolmap's own SIFT on the same photos: as many
    (within 3 %), nearly all at the same place and scale, at the same orientation; OpenCV's
    detect, for contrast, finds 14 % fewer and misses a quarter of COLMAP's places."""
    from scipy.spatial import cKDTree

    names = NAMES[5:7]
    ref_db = _colmap_features(WALK, names, tmp_path)
    r = _db(ref_db)
    try:
        ref = {im.name: np.asarray(r.read_keypoints(im.image_id)) for im in r.read_all_images()}
    finally:
        r.close()
    for name in names:
        gray, _ = sfm_frontend.read_gray(WALK / name, 640, 480, 1024)
        kp, _ = sfm_frontend.sift_features(gray, (1.0, 1.0), 4096)
        k = ref[name]
        assert abs(len(kp) / len(k) - 1) < 0.03, (len(kp), len(k))
        d, i = cKDTree(kp[:, :2]).query(k[:, :2])
        assert np.mean(d < 0.01) > 0.85 and np.mean(d < 0.5) > 0.92
        near = d < 0.01
        s_ref, s_got = np.hypot(k[:, 2], k[:, 4]), np.hypot(kp[:, 2], kp[:, 4])
        assert np.median(np.abs(s_got[i[near]] / s_ref[near] - 1)) < 1e-3
        # orientation: the angle of the first affine column (COLMAP's convention)
        t_ref = np.arctan2(k[near, 2 + 2], k[near, 2])
        t_got = np.arctan2(kp[i[near], 4], kp[i[near], 2])
        dt = np.degrees(np.abs(np.angle(np.exp(1j * (t_got - t_ref)))))
        # a detection with two orientations pairs with either: the nearest of them counts
        assert np.median(dt) < 0.5
        # OpenCV's own detect on the same grey levels, for contrast
        import cv2

        sift = cv2.SIFT_create(nfeatures=0, nOctaveLayers=3, contrastThreshold=0.02,
                               edgeThreshold=10, enable_precise_upscale=True)
        pts = np.array([kq.pt for kq in sift.detect(gray, None)]) + 0.5
        d_cv, _ = cKDTree(pts).query(k[:, :2])
        assert len(pts) < 0.9 * len(k) and np.mean(d_cv < 0.01) < np.mean(d < 0.01) - 0.1


def test_cameras_imported_beside_the_features_make_the_same_database(tmp_path, monkeypatch):
    """Large photos have their cameras made by pycolmap in a second process while the
    features are computed: the database is the one made in line."""
    names = NAMES[:3]
    opt = sfm.SfmOptions(threads=2)
    got = {}
    for mode, least in (("inline", 10**15), ("beside", 0)):
        monkeypatch.setattr(sfm_frontend, "CONCURRENT_IMPORT_MIN_PIXELS", least)
        db = tmp_path / f"{mode}.db"
        stats = sfm_frontend.extract(db, WALK, names, opt)
        assert stats["concurrent_import"] == (mode == "beside") and stats["photos"] == 3
        d = _db(db)
        try:
            got[mode] = ([_camera(c) for c in d.read_all_cameras()],
                         {im.name: (im.image_id,
                                    np.asarray(d.read_keypoints(im.image_id)).tobytes(),
                                    d.read_descriptors(im.image_id).data.tobytes())
                          for im in d.read_all_images()},
                         len(d.read_all_pose_priors()))
        finally:
            d.close()
    assert got["beside"] == got["inline"]
