"""The SfM-to-ENU similarity: exact recovery, levelling by up priors, and its predictive
covariance against Monte Carlo (the message the shared SfM node sends to the photos)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fusion_core import AngularRate
from fusion_core.rotation import exp_so3
from pipeline.stages.georef import (
    SCALE_UNOBSERVABLE_SIGMA_REL,
    CameraPriors,
    ScaleRule,
    estimate_similarity,
    umeyama,
)
from pipeline.stages.ground import ground_plane
from pipeline.stages.priors import track_information_share

#: Monte Carlo against the Gauss-Newton predictive covariance: relative error of the sigmas
max_sigma_rel_error = 0.15


def _walk(n: int = 30, seed: int = 0):
    """Cameras along a gently curving ground-level walk, in a random SfM frame."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)
    enu = np.column_stack([60 * t, 8 * np.sin(2 * t), 1.5 + 0.1 * rng.normal(size=n)])
    R_true = exp_so3(np.array([0.4, -0.3, 1.1]))
    s_true, t_true = 0.2, np.array([3.0, -1.0, 2.0])
    sfm = (enu - t_true) @ R_true / s_true  # enu = s R sfm + t
    # cameras look roughly forward, level: world_from_camera with camera y pointing down
    W_enu = np.array([np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]]) for _ in range(n)],
                     dtype=float)
    W_sfm = np.einsum("ji,njk->nik", R_true, W_enu)  # R_true^T W_enu
    return enu, sfm, W_sfm, W_enu, (s_true, R_true, t_true)


def _priors(enu, W_enu, sig_p, sig_u_deg, rng=None):
    n = len(enu)
    up_cam = np.einsum("nji,j->ni", W_enu, [0.0, 0.0, 1.0])  # W^T e_z
    pos = enu.copy()
    if rng is not None:
        pos = pos + rng.normal(size=pos.shape) * sig_p
    return CameraPriors(pos, np.broadcast_to(sig_p, (n, 3)).copy(), up_cam,
                        np.full(n, np.radians(sig_u_deg)))


def test_exact_priors_give_the_similarity():
    enu, sfm, W_sfm, W_enu, (s, R, t) = _walk()
    sim = estimate_similarity(sfm, W_sfm, _priors(enu, W_enu, np.array([1.0, 1.0, 1.5]), 1.0))
    assert abs(sim.scale / s - 1) < 1e-6
    assert np.allclose(sim.R, R, atol=1e-6) and np.allclose(sim.t, t, atol=1e-4)
    # Umeyama agrees on exact data
    s2, R2, t2 = umeyama(sfm, enu)
    assert abs(s2 / s - 1) < 1e-9 and np.allclose(R2, R, atol=1e-9)


def test_predicted_covariance_matches_monte_carlo():
    enu, sfm, W_sfm, W_enu, _ = _walk()
    sig_p = np.array([2.0, 2.0, 3.0])
    rng = np.random.default_rng(11)
    probe = np.vstack([sfm[-1], sfm[0] + 3 * (sfm[5] - sfm[0])])  # a camera, a far point
    preds, covs = [], []
    for _ in range(300):
        sim = estimate_similarity(sfm, W_sfm, _priors(enu, W_enu, sig_p, 2.0, rng),
                                  loss="linear")
        preds.append(sim.apply(probe))
        covs.append(sim.predicted_cov(probe))
    preds = np.array(preds)
    emp = np.array([np.cov(preds[:, k, :].T) for k in range(2)])
    model = np.mean(covs, axis=0)
    s_emp = np.sqrt(np.einsum("kii->ki", emp))
    s_mod = np.sqrt(np.einsum("kii->ki", model))
    assert np.all(np.abs(s_mod / s_emp - 1) < max_sigma_rel_error), (s_mod, s_emp)


#: a short track (6 m) under 4 m geotag noise: the compass must fix the yaw to this
max_yaw_error_with_compass_deg = 3.0


def _yaw_error_deg(R, R_true):
    d = (R @ R_true.T)[:2, 0]  # where east goes
    return abs(np.degrees(np.arctan2(d[1], d[0])))


def test_compass_fixes_the_yaw_of_a_short_track_and_outliers_are_outvoted():
    enu, sfm, W_sfm, W_enu, (_, R_true, _) = _walk(n=12, seed=3)
    enu_short = enu * 0.1  # 6 m
    sfm_short = sfm * 0.1
    rng = np.random.default_rng(5)
    view = W_enu[:, :, 2]  # viewing directions in ENU
    az_true = np.arctan2(view[:, 0], view[:, 1])
    errs = {"none": [], "compass": [], "outliers": []}
    for _ in range(20):
        pri = _priors(enu_short, W_enu, np.array([4.0, 4.0, 6.0]), 2.0, rng)
        errs["none"].append(_yaw_error_deg(estimate_similarity(sfm_short, W_sfm, pri).R,
                                           R_true))
        pri.compass_rad = az_true + np.radians(5.0) * rng.normal(size=12)
        pri.compass_sigma_rad = np.full(12, np.radians(5.0))
        errs["compass"].append(_yaw_error_deg(estimate_similarity(sfm_short, W_sfm, pri).R,
                                              R_true))
        pri.compass_rad[:3] += np.radians(90.0)  # a quarter of the compasses read another axis
        errs["outliers"].append(_yaw_error_deg(estimate_similarity(sfm_short, W_sfm, pri).R,
                                               R_true))
    med = {k: float(np.median(v)) for k, v in errs.items()}
    assert med["compass"] < max_yaw_error_with_compass_deg < med["none"], med
    assert med["outliers"] < 2 * max_yaw_error_with_compass_deg, med


def test_a_singular_fit_predicts_an_unknown_position_not_nan():
    from pipeline.stages.georef import Similarity

    sim = Similarity(1.0, np.eye(3), np.zeros(3))  # no covariance
    cov = sim.predicted_cov(np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]))
    assert np.all(np.isinf(np.einsum("nii->ni", cov))) and not np.isnan(cov).any()


# ------------------------------------------------------------------------------ the scale
def test_scale_sigma_matches_monte_carlo():
    """An observable scale: the reported relative sigma against the spread of log s."""
    enu, sfm, W_sfm, W_enu, (s_true, _, _) = _walk()
    sig_p = np.array([2.0, 2.0, 3.0])
    rng = np.random.default_rng(12)
    logs, sigmas = [], []
    for _ in range(200):
        sim = estimate_similarity(sfm, W_sfm, _priors(enu, W_enu, sig_p, 2.0, rng),
                                  loss="linear")
        assert sim.report["scale_observable"] and not sim.warnings
        logs.append(np.log(sim.scale / s_true))
        sigmas.append(sim.report["scale_sigma_rel"])
    emp = float(np.std(logs))
    assert abs(float(np.mean(sigmas)) / emp - 1) < max_sigma_rel_error, (np.mean(sigmas), emp)
    assert abs(float(np.mean(logs))) < 3 * emp / np.sqrt(200)  # no bias


def _track_priors(enu, W_enu, rng, half_window_s=10.0):
    """Positions read off a smoothed track: 30 photos over 58 s, each the mean of the 1 Hz
    fixes (sigma 3/3/5 m) within +-half_window_s, so neighbours share their errors."""
    n = len(enu)
    t_photo, t_fix = np.linspace(0.0, 58.0, n), np.arange(0.0, 61.0)
    s_fix = np.array([3.0, 3.0, 5.0])
    noise = rng.normal(size=(t_fix.size, 3)) * s_fix
    near = np.abs(t_fix[:, None] - t_photo[None]) <= half_window_s  # (fixes, photos)
    err = (near.T @ noise) / near.sum(0)[:, None]
    s_track = s_fix / np.sqrt(near.sum(0).mean())
    fused = SimpleNamespace(fix_t_unix_s=t_fix, fix_sigma_m=np.tile(s_fix, (t_fix.size, 1)),
                            fix_rejected=np.zeros(t_fix.size, dtype=bool), report={})
    share = track_information_share(fused, t_photo, np.tile(s_track, (n, 1)))
    return _priors(enu + err, W_enu, s_track, 2.0), share


def test_scale_sigma_of_positions_from_one_track_covers_their_correlated_errors():
    """Positions from one fused track: counted as independent, the scale's sigma is 2-3x too
    small (2-sigma coverage ~50 %); with each prior's information share it matches the Monte
    Carlo spread."""
    enu, sfm, W_sfm, W_enu, (s_true, _, _) = _walk()
    rng = np.random.default_rng(3)
    logs, sig_own, sig_indep = [], [], []
    for _ in range(200):
        pr, share = _track_priors(enu, W_enu, rng)
        assert np.all((share > 0.05) & (share < 0.3))  # n_eff ~4 of 30
        indep = estimate_similarity(sfm, W_sfm, pr, loss="linear")
        own = estimate_similarity(sfm, W_sfm, replace(pr, pos_info_share=share), loss="linear")
        assert own.scale == pytest.approx(indep.scale, rel=1e-9)  # the fit is unchanged
        assert own.report["scale_observable"] and not own.warnings
        logs.append(np.log(own.scale / s_true))
        sig_own.append(own.report["scale_sigma_rel"])
        sig_indep.append(indep.report["scale_sigma_rel"])
    emp = float(np.std(logs))
    assert float(np.mean(sig_indep)) < 0.5 * emp  # the defect this guards against
    assert abs(float(np.mean(sig_own)) / emp - 1) < max_sigma_rel_error, (np.mean(sig_own), emp)
    cov2 = float(np.mean(np.abs(logs) <= 2 * np.asarray(sig_own)))
    assert 0.88 <= cov2 <= 0.99, cov2


def test_an_assumed_geotag_sigma_is_narrowed_to_the_scatter_a_stated_one_is_not():
    """Geotags with no accuracy tag (a drone's) get the 10 m default, 4.4x their real 1.5 m:
    the scale's sigma then follows the positions' scatter about the fit (Monte Carlo), while a
    stated accuracy stays the floor."""
    enu, sfm, W_sfm, W_enu, (s_true, _, _) = _walk()
    rng = np.random.default_rng(5)
    assumed = np.array([6.6, 6.6, 15.0])
    logs, narrowed, stated = [], [], []
    for _ in range(200):
        pr = _priors(enu, W_enu, assumed, 2.0)
        pr.pos_enu_m = enu + rng.normal(size=enu.shape) * np.array([1.5, 1.5, 2.5])
        fit_stated = estimate_similarity(sfm, W_sfm, pr, loss="linear")
        fit = estimate_similarity(sfm, W_sfm, replace(pr, pos_sigma_assumed=True),
                                  loss="linear")
        logs.append(np.log(fit.scale / s_true))
        narrowed.append(fit.report["scale_sigma_rel"])
        stated.append(fit_stated.report["scale_sigma_rel"])
    emp = float(np.std(logs))
    assert abs(float(np.mean(narrowed)) / emp - 1) < 0.25, (np.mean(narrowed), emp)
    assert float(np.mean(stated)) > 3 * emp  # the stated (here: too wide) sigma is kept


def test_track_information_share_counts_the_fixes_under_the_photos():
    """n_eff = 1 + sum (s_track / s_fix)^2 over the accepted fixes inside the photos' span,
    the fixes' sigma widened by the engine's variance factor."""
    t_fix = np.arange(0.0, 100.0)
    rej = np.zeros(t_fix.size, dtype=bool)
    rej[::10] = True  # 10 rejected
    fused = SimpleNamespace(fix_t_unix_s=t_fix, fix_sigma_m=np.tile([3.0, 3.0, 5.0], (100, 1)),
                            fix_rejected=rej, report={"gnss_sigma_scale": [1.0, 1.0, 2.0]})
    t_photo = np.linspace(20.0, 59.0, 20)  # 40 fixes inside, 4 of them rejected
    share = track_information_share(fused, t_photo, np.tile([0.6, 0.6, 1.0], (20, 1)))
    want = (1.0 + 36 * np.array([0.6 / 3.0, 0.6 / 3.0, 1.0 / 10.0]) ** 2) / 20
    assert np.allclose(share, want[None, :])
    # no fixes known (a track from elsewhere): each prior counts whole
    bare = SimpleNamespace(report={})
    assert np.all(track_information_share(bare, t_photo, np.ones((20, 3))) == 1.0)


#: an unobservable scale set by the rule must land within this factor of the truth
max_scale_factor = 1.5
#: the rule's camera height (1.5 m) against the rendered phone's 1.4 m: 7 %; the geotags may
#: nudge it a little more
max_rule_scale_error = 0.15


def _handheld(n: int = 12, spread_m: float = 2.2, seed: int = 0):
    """A hand-held set as a person side-stepping along a street takes it: cameras on a 2.2 m
    line 1.4 m above the ground, looking at the facade across, pitched ~15 degrees down; the
    ground's sparse points (noisy) in view.  SfM frame = a random similarity of ENU."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-spread_m / 2, spread_m / 2, n)
    enu = np.column_stack([x, 0.15 * rng.normal(size=n), 1.4 + 0.05 * rng.normal(size=n)])
    W_enu = np.array([_look(90 + rng.uniform(-8, 8), 15 + rng.uniform(-4, 4))
                      for _ in range(n)])
    ground = np.column_stack([rng.uniform(-6, 6, 800), rng.uniform(1, 6, 800),
                              0.01 * rng.normal(size=800)])
    facade = np.column_stack([rng.uniform(-8, 8, 600), np.full(600, 6.0) + 0.01 *
                              rng.normal(size=600), rng.uniform(0, 8, 600)])
    R_true = exp_so3(np.array([0.4, -0.3, 1.1]))
    s_true, t_true = 0.2, np.array([3.0, -1.0, 2.0])
    to_sfm = lambda x: (x - t_true) @ R_true / s_true  # noqa: E731
    W_sfm = np.einsum("ji,njk->nik", R_true, W_enu)
    return enu, to_sfm(enu), W_sfm, W_enu, to_sfm(np.vstack([ground, facade])), s_true


def _look(azimuth_deg: float, down_deg: float) -> np.ndarray:
    """world_from_camera (x right, y down, z forward) looking at an azimuth (counter-clockwise
    from east), pitched down."""
    a, p = np.radians(azimuth_deg), np.radians(down_deg)
    z = np.array([np.cos(a) * np.cos(p), np.sin(a) * np.cos(p), -np.sin(p)])
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _flag_priors(geotags, sig_h=5.0, sig_v=11.3):
    """Priors as a photo-only run builds them: geotags and the orientation flag's up (45 deg)."""
    n = len(geotags)
    return CameraPriors(geotags, np.tile([sig_h, sig_h, sig_v], (n, 1)),
                        np.tile([0.0, -1.0, 0.0], (n, 1)), np.full(n, np.radians(45.0)))


@pytest.mark.parametrize("geotags", ["independent", "stuck"])
def test_an_unobservable_scale_is_flagged_and_set_by_the_ground_not_the_collapse(geotags):
    """Geotags of 5 m on cameras 2.2 m apart: independent ones let the free yaw fit the noise
    (the plain fit's scale is median 2x too large), ones stuck on a stale fix shrink the model
    (median 0.24x).  Both are flagged, warned about, and scaled from the ground."""
    rng = np.random.default_rng(3)
    ratios, plain = [], []
    for k in range(20):
        enu, sfm, W_sfm, _, pts, s_true = _handheld(seed=k)
        if geotags == "independent":
            p = enu + rng.normal(size=enu.shape) * [5.0, 5.0, 8.0]
        else:
            p = enu.mean(0) + rng.normal(size=3) * [5.0, 5.0, 8.0] + \
                0.5 * rng.normal(size=enu.shape)
        sim = estimate_similarity(sfm, W_sfm, _flag_priors(p), points=pts)
        rep = sim.report
        assert rep["scale_observable"] is False
        assert rep["scale_method"].startswith("the cameras' height above the SfM ground")
        assert sim.scale_rule is ScaleRule.GROUND_HEIGHT
        assert len(sim.warnings) == 1 and "not observable" in sim.warnings[0]
        assert "sensor log" in sim.warnings[0] and "further apart" in sim.warnings[0]
        assert rep["scale_fit_sigma_rel"] > SCALE_UNOBSERVABLE_SIGMA_REL or \
            rep["scale_evidence_chi2"] < 1 / SCALE_UNOBSERVABLE_SIGMA_REL**2
        # the scale's sigma is the rule's, and the covariance carries it
        assert rep["scale_sigma_rel"] == pytest.approx(np.sqrt(sim.cov[0, 0]))
        assert 0.1 < rep["scale_sigma_rel"] < 0.2
        ratios.append(sim.scale / s_true)
        plain.append(rep["scale_fit"] / s_true)
    ratios = np.array(ratios)
    assert np.all(np.abs(ratios / (1.5 / 1.4) - 1) < max_rule_scale_error), ratios
    print(f"{geotags}: plain fit scale / truth median {np.median(plain):.2f} "
          f"(range {min(plain):.2f}-{max(plain):.2f}); ruled {np.median(ratios):.3f}")


def test_without_a_ground_the_ransac_baseline_sets_it():
    enu, sfm, W_sfm, _, pts, s_true = _handheld(seed=1)
    rng = np.random.default_rng(4)
    p = enu + rng.normal(size=enu.shape) * [5.0, 5.0, 8.0]
    sim = estimate_similarity(sfm, W_sfm, _flag_priors(p), points=pts[800:])  # facade only
    assert sim.report["scale_observable"] is False
    assert sim.report["scale_method"].startswith("the RANSAC Sim3")
    assert sim.scale_rule is ScaleRule.RANSAC_SIM3
    assert sim.report["scale_rule"] == pytest.approx(sim.scale, rel=1e-3)  # held fixed
    assert sim.report["scale_sigma_rel"] >= SCALE_UNOBSERVABLE_SIGMA_REL
    assert len(sim.warnings) == 1


def test_a_flight_of_steps_ahead_is_no_ground_under_the_cameras():
    """Photos with accelerometer up vectors (3 degrees) walking 6 m toward a flight of steps
    (30 degrees) whose points are the only ones below them: the steps are no ground for the
    1.5 m rule (tilted beyond a street's slope + 3 sigma, and the cameras' heights above them
    differ 2:1), so the rule does not shrink the model onto them (the real Berlin set)."""
    rng = np.random.default_rng(6)
    n = 8
    enu = np.column_stack([0.2 * rng.normal(size=n), np.linspace(0, 6, n),
                           1.4 + 0.03 * rng.normal(size=n)])
    W_enu = np.array([_look(90 + rng.uniform(-5, 5), 10) for _ in range(n)])
    a, b = rng.uniform(-5, 5, 700), rng.uniform(0, 6, 700)  # across, up the slope
    steps = np.column_stack([a, 10 + b * np.cos(np.radians(30)), b * np.sin(np.radians(30))])
    facade = np.column_stack([rng.uniform(-8, 8, 500), np.full(500, 16.0),
                              rng.uniform(3, 12, 500)])
    R_true = exp_so3(np.array([0.4, -0.3, 1.1]))
    s_true, t_true = 0.2, np.array([3.0, -1.0, 2.0])
    to_sfm = lambda x: (x - t_true) @ R_true / s_true  # noqa: E731
    W_sfm = np.einsum("ji,njk->nik", R_true, W_enu)
    up_cam = np.einsum("nji,j->ni", W_enu, [0.0, 0.0, 1.0])
    p = enu + rng.normal(size=enu.shape) * [5.0, 5.0, 8.0]
    pri = CameraPriors(p, np.tile([5.0, 5.0, 11.3], (n, 1)), up_cam,
                       np.full(n, np.radians(3.0)))
    sim = estimate_similarity(to_sfm(enu), W_sfm, pri,
                              points=to_sfm(np.vstack([steps, facade])))
    assert sim.report["scale_observable"] is False
    assert sim.scale_rule is not ScaleRule.GROUND_HEIGHT, sim.report["scale_method"]


def test_ground_plane_finds_the_ground_not_the_facade():
    enu, sfm, W_sfm, _, pts, s_true = _handheld(seed=2)
    R_true = exp_so3(np.array([0.4, -0.3, 1.1]))
    up = R_true.T @ np.array([0.0, 0.0, 1.0])
    tilted = exp_so3(np.radians(25.0) * np.array([1.0, 0.0, 0.0])) @ up  # a poor up prior
    for u in (up, tilted):
        normal, on, count = ground_plane(pts, sfm, u)
        assert abs(normal @ up) > np.cos(np.radians(1.0))
        h = (sfm - on) @ normal * s_true
        assert np.allclose(h, enu[:, 2], atol=0.05) and count > 600
    assert ground_plane(pts[800:], sfm, up) is None


# ---------------------------------------------------------------- rendered hand-held sets
ORIGIN = (-31.95, 115.86, 20.0)
#: the rendered hand-held set: photos, size, side-step, geotag noise (E, N, U, one sigma)
HANDHELD_PHOTOS, HANDHELD_SIZE, HANDHELD_SPREAD_M = 12, (320, 240), 2.2
HANDHELD_GEOTAG_SIGMA_M = (5.0, 5.0, 8.0)
#: no camera of cameras.geojson lies further from the truth than this many of its own sigmas
max_camera_error_sigma = 3.0


@pytest.fixture(scope="module")
def handheld_set(tmp_path_factory):
    """12 photos (320x240) rendered by pipeline.simulate.render of a street a person side-steps
    2.2 m along, 1.4 m above the ground, facing the facades across and pitched ~15 degrees
    down; pycolmap SfM once (one thread: repeatable).  Returns the JPEG bytes, the true
    centres, the SfM result, the folder and (true world_from_camera, scene, scene options)."""
    pycolmap = pytest.importorskip("pycolmap")
    import cv2

    from pipeline.simulate.render import SceneOptions, build_scene, render
    from pipeline.stages import sfm

    pycolmap.logging.minloglevel = 2
    rng = np.random.default_rng(0)
    w, h = HANDHELD_SIZE
    opt = SceneOptions(seed=0, width=w, height=h, focal_px=250.0)
    n = HANDHELD_PHOTOS
    x = np.linspace(-HANDHELD_SPREAD_M / 2, HANDHELD_SPREAD_M / 2, n)
    centres = np.column_stack([x, 0.15 * rng.normal(size=n), 0.05 * rng.normal(size=n)])
    scene = build_scene(np.array([[-30.0, 0.0, 0.0], [30.0, 0.0, 0.0]]), opt)  # ground -1.4 m
    jpegs, rotations = [], []
    for k in range(n):
        R = _look(90 + rng.uniform(-8, 8), 15 + rng.uniform(-4, 4)) @ _roll(rng.uniform(-3, 3))
        rotations.append(R)
        img = render(scene, R, centres[k], opt, rng=np.random.default_rng((0, k)))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 90])
        jpegs.append(buf.tobytes())
    folder = tmp_path_factory.mktemp("handheld")
    _write_handheld(folder / "sfm", jpegs, centres, np.zeros_like(centres))
    names = sorted(p.name for p in (folder / "sfm" / "images").iterdir())
    res = sfm.run(folder / "sfm" / "images", names, folder / "work",
                  sfm.SfmOptions(threads=1, mapping_attempts=1, max_image_size=w))
    assert len(res.names) == n
    return jpegs, centres, res, folder, (np.array(rotations), scene, opt)


def _roll(deg: float) -> np.ndarray:
    b = np.radians(deg)
    return np.array([[np.cos(b), -np.sin(b), 0.0], [np.sin(b), np.cos(b), 0.0], [0, 0, 1.0]])


def _write_handheld(root, jpegs, centres, geotag_error, accuracy_m=None):
    """The photos with phone EXIF: the geotag (true centre + error; none when
    ``geotag_error`` is None) and its accuracy, local time, orientation 1, the 35 mm focal
    length."""
    import datetime as dt

    import pymap3d

    from pipeline.photos import write_photo_exif
    from pipeline.stages.fuse import HORIZONTAL_ACCURACY_PER_SIGMA

    (root / "images").mkdir(parents=True, exist_ok=True)
    w, h = HANDHELD_SIZE
    f35 = 250.0 / np.hypot(w, h) * np.hypot(36.0, 24.0)
    acc = accuracy_m or HANDHELD_GEOTAG_SIGMA_M[0] * HORIZONTAL_ACCURACY_PER_SIGMA
    tz = dt.timezone(dt.timedelta(hours=8))
    for k, data in enumerate(jpegs):
        lat, lon, alt = pymap3d.enu2geodetic(*(centres[k] + geotag_error[k]), *ORIGIN) \
            if geotag_error is not None else (None, None, None)
        write_photo_exif(data, root / "images" / f"IMG_{k + 1:04d}.jpg",
                         lat_deg=None if lat is None else float(lat),
                         lon_deg=None if lon is None else float(lon),
                         alt_m=None if alt is None else float(alt),
                         gps_accuracy_m=acc if lat is not None else None,
                         capture_time=dt.datetime.fromtimestamp(1.7e9 + 3 * k, tz),
                         orientation=1, focal_length_mm=4.0, focal_length_35mm=float(round(f35)),
                         make="fusemap", model="simulated phone", width=w, height=h)


def _run_handheld(handheld_set, name, geotag_error, accuracy_m=None, gcps=None):
    """fusemap run (photos only) on the set with these geotag errors (and these ground control
    points, as gcp_list.txt); returns the report and the fitted camera spread over the true one
    (the scale against the truth)."""


    from pipeline import run as run_stage
    from pipeline.io.control_points import write_odm
    from pipeline.project import Project

    jpegs, centres, res, folder, _ = handheld_set
    root = folder / name
    _write_handheld(root, jpegs, centres, geotag_error, accuracy_m)
    if gcps is not None:
        write_odm(root / "gcp_list.txt", gcps, GCP_CRS)
    rep = run_stage.run(Project(root), run_stage.RunOptions(render_view=False), sfm_result=res,
                        use_log=False, use_cache=False)
    est, tru, _ = _cameras(root, centres)
    ratio = float(np.sqrt(((est - est.mean(0)) ** 2).sum() / ((tru - tru.mean(0)) ** 2).sum()))
    return rep, ratio


def _cameras(root, centres):
    """cameras.geojson of a run against the true centres: per camera its position (ENU m
    about ORIGIN), its true centre and the sigma the file states."""
    import json

    import pymap3d

    cams = json.loads((root / "out" / "cameras.geojson").read_text())["features"]
    est = np.array([pymap3d.geodetic2enu(f["geometry"]["coordinates"][1],
                                         f["geometry"]["coordinates"][0],
                                         f["geometry"]["coordinates"][2], *ORIGIN)
                    for f in cams])
    tru = np.array([centres[int(f["properties"]["image"][4:8]) - 1] for f in cams])
    sig = np.array([[f["properties"][k] for k in ("sigma_e_m", "sigma_n_m", "sigma_u_m")]
                    for f in cams])
    return est, tru, sig


def _camera_errors(label, root, centres):
    """Each camera's error (ENU m) and stated sigma, printed as the benchmark reads them."""
    est, tru, sig = _cameras(root, centres)
    err = est - tru
    print(f"{label}: camera error / sigma max {np.max(np.abs(err) / sig, axis=0).round(2)}, "
          f"sigma median {np.median(sig, axis=0).round(3)}, rms error "
          f"{np.sqrt(np.mean(err**2, axis=0)).round(3)}")
    return err, sig


@pytest.mark.parametrize("case", ["independent-a", "independent-b", "stuck"])
def test_rendered_handheld_set_scale_is_ruled_not_collapsed(handheld_set, case):
    """Geotags of 5 m (as phones state them) on 12 photos 2.2 m apart: the scale within 1.5x
    of the truth (here: the ground rule, 1.5 m against the rendered 1.4 m) and reported
    unobservable with a warning that says why and what would help; never a silent collapse."""
    centres = handheld_set[1]
    rng = np.random.default_rng({"independent-a": 1, "independent-b": 2, "stuck": 3}[case])
    sig = np.asarray(HANDHELD_GEOTAG_SIGMA_M)
    if case == "stuck":  # one stale fix, +-0.5 m: the geotags do not follow the cameras
        err = rng.normal(size=3) * sig + 0.5 * rng.normal(size=centres.shape) - \
            (centres - centres.mean(0))
    else:
        err = rng.normal(size=centres.shape) * sig
    rep, ratio = _run_handheld(handheld_set, case, err)
    g = rep["georeference"]
    plain = g["scale_fit"] / g["scale"] * ratio  # what the plain fit would have made of it
    print(f"{case}: scale / truth {ratio:.3f} (plain fit {plain:.3f}), "
          f"fit sigma {g['scale_fit_sigma_rel']:.2f}")
    # cameras.geojson's sigma is the camera's own and covers its error; the stale fix's
    # geotags scatter +-0.5 m for a stated 5 m: their error is shared, and the cameras'
    # sigma is one geotag's, not 5 m / sqrt(12) (the stuck draw puts them 10-13 m off)
    err, sig = _camera_errors(case, handheld_set[3] / case, centres)
    assert np.all(np.abs(err) < max_camera_error_sigma * sig)
    shared = g["position_shared_error_m"]
    if case == "stuck":
        assert min(shared[:2]) > 0.9 * 5.0 and np.all(sig[:, :2] > 0.9 * 5.0)
    else:
        assert shared == [0.0, 0.0, 0.0]
    assert 1 / max_scale_factor < ratio < max_scale_factor
    assert g["scale_observable"] is False
    assert abs(ratio / (1.5 / 1.4) - 1) < max_rule_scale_error
    scale_warnings = [w for w in rep["warnings"] if "scale is not observable" in w]
    assert len(scale_warnings) == 1
    assert "sensor log" in scale_warnings[0] and "ground plane" in scale_warnings[0]
    # the focal length is COLMAP's, within 5 % of EXIF: no word about it
    assert rep["sfm"]["focal_held"] is False and abs(rep["sfm"]["focal_change_rel"]) < 0.05
    assert not [w for w in rep["warnings"] if "focal length" in w]


#: the hand-held set's control points: UTM 50S (the set lies at ORIGIN, Perth)
GCP_CRS = "EPSG:32750"


def _handheld_gcps(handheld_set, count, seed, survey_sigma_m=0.02):
    """Ground control points on the street's ground between the walker and the facades,
    marked (1 px) in every photo that sees them."""
    from pipeline.simulate.control import mark_points

    _, centres, _, _, (rotations, scene, opt) = handheld_set
    gx, gy = np.meshgrid(np.arange(-3.0, 3.01, 0.5), np.arange(1.8, 3.61, 0.6))
    cand = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, opt.ground_u_m)])
    names = [f"IMG_{k + 1:04d}.jpg" for k in range(len(centres))]
    return mark_points(cand, names, rotations, centres, opt.intrinsics(),
                       (opt.width, opt.height), scene.planes, ORIGIN, count=count, mark_px=1.0,
                       rng=np.random.default_rng(seed), min_photos=3,
                       survey_sigma_m=survey_sigma_m)


def test_rendered_handheld_set_with_control_points_is_scaled_by_them(handheld_set):
    """The set whose 5 m geotags cannot fix the scale, with five ground control points (2 cm
    survey, marks to 1 px, in UTM): observable, the scale within 2 % of the truth, no scale
    warning; every point used, its residual within its sigma; the counts in report.json."""
    rng = np.random.default_rng(1)
    err = rng.normal(size=handheld_set[1].shape) * np.asarray(HANDHELD_GEOTAG_SIGMA_M)
    gcps = _handheld_gcps(handheld_set, 5, seed=7)
    assert len(gcps) == 5 and all(len(p.marks) >= 3 for p in gcps)
    rep, ratio = _run_handheld(handheld_set, "gcp", err, gcps=gcps)
    g, cp = rep["georeference"], rep["control_points"]
    print(f"control points: scale / truth {ratio:.4f}, sigma {g['scale_sigma_rel']:.4f}, "
          f"residual {cp['residual_rms_m']:.3f} m")
    err, sig = _camera_errors("gcp", handheld_set[3] / "gcp", handheld_set[1])
    assert np.all(np.abs(err) < max_camera_error_sigma * sig) and np.all(sig < 0.5)
    assert g["scale_observable"] is True and g["scale_method"] == "fit to the camera positions"
    assert abs(ratio - 1) < 0.02
    assert abs(ratio - 1) < 3 * g["scale_sigma_rel"] < 0.05
    assert not [w for w in rep["warnings"] if "scale" in w or "control point" in w]
    assert abs(cp["camera_height_offset_m"]) < 5.0
    assert cp["file"] == "gcp_list.txt" and cp["listed"] == 5 and cp["used"] == 5
    assert not cp["skipped"] and cp["bad_rows"] == 0
    # the RMS residual against the points' own sigmas (a point seen over a 6-degree ray angle
    # is known to 0.2 m, one over 34 degrees to 3 cm): within twice their RMS
    sigma_rms = float(np.sqrt(np.mean([np.sum(np.square(p["sigma_m"])) for p in cp["points"]])))
    assert cp["residual_rms_m"] < 2.0 * sigma_rms
    assert all(p["normalised"] < 4 and len(p["photos"]) >= 3 for p in cp["points"])


def test_rendered_handheld_set_without_geotags_is_georeferenced_by_control_points(
        handheld_set):
    """The same photos without any geotag (a camera without GPS) and five control points:
    georeferenced by them alone, the cameras within 0.1 m of the truth, the scale within 2 %."""

    gcps = _handheld_gcps(handheld_set, 5, seed=9)
    rep, ratio = _run_handheld(handheld_set, "gcp_only", None, gcps=gcps)
    g = rep["georeference"]
    assert g["priors"]["positions"] == "ground control points"
    assert g["cameras_with_position"] == 0 and g["position_residual_rms_m"] is None
    assert g["scale_observable"] is True and abs(ratio - 1) < 0.02
    assert rep["control_points"]["used"] == 5
    assert not [w for w in rep["warnings"] if "scale" in w or "control point" in w]
    est, tru, _ = _cameras(handheld_set[3] / "gcp_only", handheld_set[1])
    err = np.linalg.norm(est - tru, axis=1)
    print(f"control points only: camera error median {np.median(err):.3f} m, max "
          f"{err.max():.3f} m, scale / truth {ratio:.4f}")
    assert err.max() < 0.1


def test_rendered_handheld_set_flags_control_heights_on_another_datum(handheld_set):
    """Control points whose heights are 40 m off the photos' (sea-level heights beside
    ellipsoidal geotags): the fit follows the control points, and one warning says the two
    height systems disagree."""
    rng = np.random.default_rng(3)
    err = rng.normal(size=handheld_set[1].shape) * np.asarray(HANDHELD_GEOTAG_SIGMA_M)
    gcps = _handheld_gcps(handheld_set, 5, seed=7)
    for p in gcps:
        p.h_m -= 40.0
    rep, _ = _run_handheld(handheld_set, "gcp_datum", err, gcps=gcps)
    warned = [w for w in rep["warnings"] if "heights and the photos' altitudes disagree" in w]
    assert len(warned) == 1, rep["warnings"]
    assert rep["control_points"]["camera_height_offset_m"] == pytest.approx(-40.0, abs=5.0)


def test_rendered_handheld_set_flags_a_wrong_control_point(handheld_set):
    """One of five control points surveyed 1.5 m off: the fit outvotes it, and one warning
    names it."""
    import pymap3d

    rng = np.random.default_rng(2)
    err = rng.normal(size=handheld_set[1].shape) * np.asarray(HANDHELD_GEOTAG_SIGMA_M)
    gcps = _handheld_gcps(handheld_set, 5, seed=8)
    bad = gcps[2]
    e, n, u = pymap3d.geodetic2enu(bad.lat_deg, bad.lon_deg, bad.h_m, *ORIGIN)
    bad.lat_deg, bad.lon_deg, bad.h_m = pymap3d.enu2geodetic(e + 1.5, n, u, *ORIGIN)
    rep, ratio = _run_handheld(handheld_set, "gcp_bad", err, gcps=gcps)
    warned = [w for w in rep["warnings"] if "control points disagree" in w]
    assert len(warned) == 1 and f"worst: {bad.id}" in warned[0], rep["warnings"]
    worst = max(rep["control_points"]["points"], key=lambda p: p["normalised"])
    assert worst["id"] == bad.id and abs(worst["residual_enu_m"][0]) > 1.0
    assert abs(ratio - 1) < 0.05


def test_rendered_handheld_set_with_good_geotags_keeps_its_fit(handheld_set):
    """The same photos with geotags good to 0.2 m (3 sigma of the cameras' motion over
    sqrt(n)): observable, the fit's own scale, no warning."""
    rng = np.random.default_rng(5)
    err = rng.normal(size=handheld_set[1].shape) * [0.2, 0.2, 0.3]
    rep, ratio = _run_handheld(handheld_set, "good", err, accuracy_m=0.3)
    g = rep["georeference"]
    assert g["scale_observable"] is True and g["scale_method"] == "fit to the camera positions"
    assert g["scale"] == g["scale_fit"]
    assert not [w for w in rep["warnings"] if "scale" in w]
    assert abs(ratio - 1) < 3 * g["scale_sigma_rel"]
    # the cameras' sigma is the fit's (12 geotags of 0.2 m: about 0.1 m), not a geotag's
    err, sig = _camera_errors("good", handheld_set[3] / "good", handheld_set[1])
    assert np.all(np.abs(err) < max_camera_error_sigma * sig)
    assert np.all(np.median(sig[:, :2], axis=0) < 0.6 * 0.2)


# ------------------------------------------------------------------------- the sample walk
WALK = Path(__file__).resolve().parents[3] / "sample_projects" / "walk"


def test_sample_walk_scale_is_observable_and_unchanged():
    """The sample walk (30 photos, 66 s, with its phone log) through fusemap's own priors --
    the fused trajectory, and the geotags alone -- with the true cameras as the SfM model (in
    a random similarity frame, 1 cm noise): observable, no warning, the fit's scale."""
    import json
    from types import SimpleNamespace

    from pipeline import run as run_stage
    from pipeline.cache import StageCache
    from pipeline.project import Project
    from pipeline.stages.fuse import fuse_cached, load_log
    from pipeline.stages.photo_set import read_photos
    from pipeline.stages.priors import camera_priors, enu_origin, geotag_fixes
    from pipeline.stages.timesync import synchronise

    if not WALK.exists():
        pytest.skip("sample_projects/walk missing")
    project = Project(WALK, Path("/nonexistent-out"))
    truth = json.loads((WALK.parent / "walk_truth" / "cameras.json").read_text())
    by = {c["image"]: c for c in truth["cameras"]}
    metas = read_photos(project).metas
    by_name = {Path(m.path).name: m for m in metas}
    names = sorted(by_name)
    rng = np.random.default_rng(8)
    R_true = exp_so3(np.array([0.3, 0.5, -2.0]))
    s_true, t_true = 0.15, np.array([1.0, 2.0, -3.0])
    enu = np.array([by[n]["centre_enu_m"] for n in names])
    W_enu = np.array([by[n]["world_from_camera"] for n in names])
    res = SimpleNamespace(names=names, centres=(enu - t_true) @ R_true / s_true
                          + 0.01 / s_true * rng.normal(size=enu.shape),
                          world_from_camera=np.einsum("ji,njk->nik", R_true, W_enu))
    opts = run_stage.RunOptions()
    photo_t = np.array([by_name[n].time_unix_s for n in names])
    streams, _ = load_log(project)
    sync = synchronise(photo_t, res.world_from_camera, AngularRate(*streams.gyro[:2]),
                       has_log=True, calibration_path=project.calibration_path,
                       search_s=opts.time_offset_search_s)
    geotags = geotag_fixes(names, by_name, sync.log_times(photo_t),
                           opts.default_geotag_accuracy_m)
    fused = fuse_cached(project, streams.with_extras(geotags=geotags.as_dict()), opts.fuse,
                        StageCache(None))
    for route in ("log", "photos"):
        f = fused if route == "log" else None
        origin = enu_origin(f, metas)
        priors, how = camera_priors(
            names, by_name, f, sync if f is not None else replace(sync, time_offset_s=None),
            origin, photo_t, default_geotag_accuracy_m=opts.default_geotag_accuracy_m,
            compass_default_sigma_deg=opts.compass_default_sigma_deg)
        sim = estimate_similarity(res.centres, res.world_from_camera, priors)
        g = sim.report
        print(f"walk {route}: scale / truth {sim.scale / s_true:.4f}, sigma "
              f"{g['scale_sigma_rel']:.4f}, evidence {g['scale_evidence_chi2']:.0f}")
        assert g["scale_observable"] is True and not sim.warnings, (route, how)
        assert g["scale_method"] == "fit to the camera positions"
        assert sim.scale_rule is ScaleRule.FIT
        assert g["scale_sigma_rel"] < 0.05
        assert abs(sim.scale / s_true - 1) < 4 * g["scale_sigma_rel"] + 0.01


def test_sample_walk_geotags_are_its_own_and_copies_of_its_fixes_are_found():
    """The sample walk's geotags are the camera's own readings (4.1 m from the log's fixes
    at the median): fused.  The same photos tagged with the log's fix at their time, as a
    camera app reading the logger's receiver writes them: found, to be left out."""
    import json

    from fusion_core.nodes.base import nearest_node
    from pipeline.project import Project
    from pipeline.stages.fuse import load_log
    from pipeline.stages.photo_set import read_photos
    from pipeline.stages.priors import GeotagFixes, geotag_fixes, geotags_repeat_fixes

    if not WALK.exists():
        pytest.skip("sample_projects/walk missing")
    project = Project(WALK, Path("/nonexistent-out"))
    info = json.loads((WALK.parent / "walk_truth" / "cameras.json").read_text())
    by_name = {Path(m.path).name: m for m in read_photos(project).metas}
    names = sorted(by_name)
    streams, _ = load_log(project)
    # the photos' times on the log's clock (the truth's camera clock offset)
    t_log = np.array([by_name[n].time_unix_s for n in names]) - float(info["time_offset_s"])
    own = geotag_fixes(names, by_name, t_log, 5.0)
    assert len(own.t_s) == len(names) and geotags_repeat_fixes(own, streams.gnss) is None
    g = streams.gnss
    k = nearest_node(g.t_s, t_log)
    copies = GeotagFixes(t_s=list(t_log), lat_deg=list(g.lat_deg[k]), lon_deg=list(g.lon_deg[k]),
                         h_m=list(g.h_m[k]), accuracy_m=own.accuracy_m)
    same = geotags_repeat_fixes(copies, g)
    assert same is not None and same["photos"] == len(names) and same["median_distance_m"] < 0.01


# ------------------------------------------------------------------------------ intrinsics
def test_focal_prior_from_the_camera_table_then_the_35mm_tag():
    from types import SimpleNamespace

    from pipeline.photos import focal_prior, sensor_width_mm

    assert sensor_width_mm("DJI", "FC300S") == 6.17 == sensor_width_mm(" dji ", "fc300s")
    assert sensor_width_mm("DJI", "DJI FC300S") == 6.17
    assert sensor_width_mm("Apple", "iPhone4,1") == 4.54 and sensor_width_mm("x", "y") is None
    dji = SimpleNamespace(width=4000, height=3000, focal_length_mm=3.61, make="DJI",
                          model="FC300S", focal_px=20 / 43.2666 * 5000, focal_length_35mm=20.0)
    p = focal_prior(dji)
    assert p.focal_px == pytest.approx(3.61 / 6.17 * 4000) and "6.17 mm sensor" in p.source
    phone = SimpleNamespace(width=640, height=480, focal_length_mm=4.0, make="fusemap",
                            model="simulated phone", focal_px=499.2, focal_length_35mm=27.0)
    assert focal_prior(phone).focal_px == 499.2
    assert focal_prior(phone).source == "FocalLengthIn35mmFilm"
    bare = SimpleNamespace(width=640, height=480, focal_length_mm=None, make=None, model=None,
                           focal_px=None, focal_length_35mm=None)
    assert focal_prior(bare) is None


def _flat_flight(tmp_path, gcp_aside=None, radial_k1: float = 0.0):
    """The 12-photo nadir flight (320x240, FC300S, 40 m over flat ground, 4 control points)
    mapped with one thread and run with the defaults: (project, truth, SfM result, report).
    ``gcp_aside``: move its gcp_list.txt there first (the run then has no control points)."""
    from pipeline import run as run_stage
    from pipeline.project import Project
    from pipeline.simulate.drone import DroneOptions, write_drone_project
    from pipeline.stages import sfm

    proj = Project(tmp_path / "flat")
    truth = write_drone_project(proj, DroneOptions(seed=0, width=320, height=240, lines=3,
                                                   photos_per_line=4, buildings=0,
                                                   control_points=4, radial_k1=radial_k1))
    if gcp_aside is not None:
        (proj.root / "gcp_list.txt").rename(gcp_aside)
    names = sorted(p.name for p in proj.images_dir.iterdir())
    res = sfm.run(proj.images_dir, names, tmp_path / "work",
                  sfm.SfmOptions(threads=1, mapping_attempts=1))
    rep = run_stage.run(proj, run_stage.RunOptions(render_view=False), sfm_result=res,
                        use_log=False, use_cache=False)
    return proj, truth, res, rep


def test_flat_nadir_flight_holds_the_focal_at_the_exif_prior(tmp_path):
    """12 nadir photos (320x240) of flat ground 40 m below a DJI FC300S: focal length and
    flying height are confounded, and pycolmap's self-calibration drifts (measured on seeds
    0-3: -57 %, -15 %, +56 %, -23 %, the flying height 6-23 m off).  The focal is held at
    FocalLength / the table's sensor width, and the flying height comes out within 1 m."""
    pytest.importorskip("pycolmap")
    from pipeline import run as run_stage
    from pipeline.photos import intrinsics
    from pipeline.project import Project
    from pipeline.simulate.drone import score_run

    gcp_file = tmp_path / "gcp_list.txt"  # for the second run only
    proj, truth, res, rep = _flat_flight(tmp_path, gcp_aside=gcp_file)
    s = rep["sfm"]
    assert s["focal_held"] is True and s["scene_relief"] < intrinsics.NEAR_PLANAR_RELIEF
    assert s["focal_px"] == pytest.approx(truth["focal_px"], rel=1e-4)  # 3.61 / 6.17 * 320
    assert s["focal_exif_source"].startswith("FocalLength 3.61 mm on the DJI FC300S")
    assert s["rms_reprojection_error_px"]["held"] < 1.05 * s["rms_reprojection_error_px"][
        "refined"]
    # the held model: its camera heights follow the held focal, the input model is untouched
    assert list(res.focal_px.values())[0] == pytest.approx(s["focal_refined_px"], abs=1e-3)
    score = score_run(proj.out_dir, proj.truth_dir())
    print(f"flat flight: refined focal {s['focal_change_rel']:+.1%} off EXIF, held; flying "
          f"height error {score['flying_height_error_m']:+.2f} m")
    assert abs(score["flying_height_error_m"]) <= 1.0
    departs = [w for w in rep["warnings"] if "self-calibrated focal length" in w]
    assert len(departs) == (abs(s["focal_change_rel"]) > intrinsics.FOCAL_WARN_CHANGE)
    if departs:
        assert "held at the EXIF value" in departs[0] and "near-planar" in departs[0]
    # the same flight with four ground control points: the scale, and so the flying height,
    # from them (the geotags' 1.5 m noise over a 40 x 24 m flight leaves the scale ~1.5 %)
    assert len(truth["control_points"]) == 4
    out = Project(proj.root, tmp_path / "out_gcp")
    rep2 = run_stage.run(out, run_stage.RunOptions(render_view=False,
                                                   control_points=str(gcp_file)),
                         sfm_result=res, use_log=False, use_cache=False)
    score2 = score_run(out.out_dir, proj.truth_dir())
    cp = rep2["control_points"]
    print(f"with 4 control points: flying height error {score2['flying_height_error_m']:+.2f} m"
          f", scale sigma {rep2['georeference']['scale_sigma_rel']:.2%} (without: "
          f"{rep['georeference']['scale_sigma_rel']:.2%}), residual {cp['residual_rms_m']} m")
    assert cp["used"] == 4 and all(p["normalised"] < 4 for p in cp["points"])
    assert abs(score2["flying_height_error_m"]) <= 0.5
    assert rep2["georeference"]["scale_sigma_rel"] < 0.5 * rep["georeference"]["scale_sigma_rel"]
    assert not [w for w in rep2["warnings"] if "control point" in w]
    # the radial term: a pinhole's images do not earn it its parameter (BIC), so it is held
    # at 0 by default; [sfm] refine_radial = false holds it at 0 in the mapper too
    assert s["refine_radial"] is True and s["radial"] == [0.0]
    assert s["radial_rule"].startswith("held at 0: refining it lowers the RMS reprojection")
    gain, penalty = (float(v) for v in s["radial_rule"].split("chi^2 ")[1].split(
        " its parameters")[0].split(", less than the "))
    assert gain <= penalty
    ro = run_stage.RunOptions(render_view=False)
    ro.sfm.refine_radial = False
    out3 = Project(proj.root, tmp_path / "out_radial_0")
    rep3 = run_stage.run(out3, ro, sfm_result=res, use_log=False, use_cache=False)
    assert rep3["sfm"]["radial"] == [0.0] and rep3["sfm"]["radial_rule"].startswith("held at 0")
    assert not [w for w in rep3["warnings"] if "refine_radial" in w]  # a pinhole: no warning
    k_model = pycolmap_camera_params(out3.out_dir / "sparse")[-1]
    assert k_model == 0.0
    score3 = score_run(out3.out_dir, proj.truth_dir())
    print(f"radial held at 0 (the pinhole's truth): flying height error "
          f"{score3['flying_height_error_m']:+.2f} m (refined {s['radial'][0]:+.4f}: "
          f"{score['flying_height_error_m']:+.2f} m)")
    assert abs(score3["flying_height_error_m"]) <= 1.0


def pycolmap_camera_params(sparse):
    """The first camera's parameters of a written model (``OUT/sparse``)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    return list(rec.cameras[next(iter(rec.cameras))].params)


def test_a_distorted_lens_keeps_its_refined_radial_term_over_flat_ground(tmp_path):
    """The same flight through a barrel lens (k1 = -0.05, COLMAP SIMPLE_RADIAL): the radial
    term is refined to the lens's (the dome it can trade against costs the reprojection error
    more than a pinhole's), the rule names the cost, and the control points' marks (projected
    through the lens) fit."""
    pytest.importorskip("pycolmap")
    from pipeline import run as run_stage
    from pipeline.project import Project
    from pipeline.simulate.drone import score_run

    k1 = -0.05
    proj, _, res, rep = _flat_flight(tmp_path, radial_k1=k1)
    s = rep["sfm"]
    print(f"lens k1 {k1}: refined {s['radial'][0]:+.4f}; {s['radial_rule']}")
    assert s["focal_held"] is True
    assert s["radial"][0] == pytest.approx(k1, abs=0.01)
    cost = float(s["radial_rule"].split("error ")[1].split("%")[0])
    assert cost > 1.0  # percent: a pinhole's is ~0.01 % (the test above)
    cp = rep["control_points"]
    assert cp["used"] == 4 and all(p["normalised"] < 4 for p in cp["points"])
    score = score_run(proj.out_dir, proj.truth_dir())
    assert abs(score["flying_height_error_m"]) <= 0.5
    # held at 0 regardless ([sfm] refine_radial = false, wrong for this lens): the model bends
    # (bench_drone without control points: -6.5 m) and the run says so
    ro = run_stage.RunOptions(render_view=False)
    ro.sfm.refine_radial = False
    out = Project(proj.root, tmp_path / "out_radial_0")
    rep2 = run_stage.run(out, ro, sfm_result=res, use_log=False, use_cache=False)
    score2 = score_run(out.out_dir, proj.truth_dir())
    warned = [w for w in rep2["warnings"] if "refine_radial = false held" in w]
    print(f"held at 0: flying height error {score2['flying_height_error_m']:+.2f} m (refined "
          f"{score['flying_height_error_m']:+.2f} m); {warned}")
    assert len(warned) == 1 and "set refine_radial = true" in warned[0]
    # (the control points fit both; the bent model leaves the cameras' height the further off)
    assert abs(score2["flying_height_error_m"]) > abs(score["flying_height_error_m"]) + 0.2


def test_a_street_keeps_its_refined_focal_and_warns_when_exif_disagrees(handheld_set):
    """On the hand-held street (depths 2-70 m) the images determine the focal length: an EXIF
    prior 15 % off is not imposed (holding it costs > 2 % reprojection error) but warned
    about; the true EXIF gives no warning."""
    from types import SimpleNamespace

    from pipeline.photos import check_focal

    res = handheld_set[2]
    f_true = 250.0
    for factor, warned in ((1.0, False), (1.15, True), (0.85, True)):
        metas = {n: SimpleNamespace(width=320, height=240, focal_length_mm=None, make=None,
                                    model=None, focal_px=f_true * factor,
                                    focal_length_35mm=27.0) for n in res.names}
        held, part, warnings = check_focal(res.reconstruction, metas)
        assert part["focal_held"] is False and _focal_kept(held, res)
        assert abs(part["focal_px"] / f_true - 1) < 0.01
        assert part["scene_relief"] > 0.5
        assert len(warnings) == warned
        if warned:
            assert "kept" in warnings[0] and "refine_focal = false" in warnings[0]
            assert part["focal_rule"].startswith("refined: holding the EXIF prior raises")


def test_a_small_focal_change_is_held_only_where_the_images_cannot_tell(handheld_set):
    """Below a 5 % change the hold is tried too, against a limit that grows with the change
    squared (intrinsics.hold_limit): the street's images pin the focal length (holding costs
    8-9 x the change squared against the limit's 4), so an EXIF 2 % off is tried and not
    imposed, with no warning; a change within 0.5 % is not tried at all."""
    from types import SimpleNamespace

    from pipeline.photos import check_focal, intrinsics

    assert intrinsics.hold_limit(0.02) == pytest.approx(intrinsics.FOCAL_HOLD_CURVATURE * 4e-4)
    assert intrinsics.hold_limit(0.2) == intrinsics.FOCAL_HOLD_MAX_RMS_INCREASE
    assert intrinsics.hold_limit(-0.02) == intrinsics.hold_limit(0.02)
    res = handheld_set[2]
    f_true = 250.0
    for factor in (1.02, 0.98):
        metas = {n: SimpleNamespace(width=320, height=240, focal_length_mm=None, make=None,
                                    model=None, focal_px=f_true * factor,
                                    focal_length_35mm=27.0) for n in res.names}
        held, part, warnings = check_focal(res.reconstruction, metas)
        print(f"EXIF x{factor}: {part['focal_rule']}")
        assert part["focal_held"] is False and _focal_kept(held, res) and not warnings
        assert part["focal_rule"].startswith("refined: holding the EXIF prior raises")
        cost = float(part["focal_rule"].split("error ")[1].split("%")[0]) / 100
        assert cost > 1.5 * intrinsics.hold_limit(part["focal_change_rel"])  # ~2.1x
    metas = {n: SimpleNamespace(width=320, height=240, focal_length_mm=None, make=None,
                                model=None, focal_px=_focal(res) * 1.004,
                                focal_length_35mm=27.0) for n in res.names}
    held, part, _ = check_focal(res.reconstruction, metas)
    assert _focal_kept(held, res)
    assert part["focal_rule"] == "refined: within 0.5% of the EXIF prior"


def _focal(res) -> float:
    rec = res.reconstruction
    return float(rec.cameras[next(iter(rec.cameras))].params[0])


def _focal_kept(held, res) -> bool:
    """Whether check_focal's model keeps the mapper's focal length (no model: nothing held;
    a model: the radial term alone held at 0)."""
    if held is None:
        return True
    return float(held.cameras[next(iter(held.cameras))].params[0]) == pytest.approx(_focal(res))


def test_refine_radial_false_holds_every_radial_term_at_0(handheld_set):
    """On a street model mapped with its radial term refined, [sfm] refine_radial = false
    gives a held copy with the term at 0 and the focal still the refined one; the input
    model is untouched."""
    from types import SimpleNamespace

    from pipeline.photos import check_focal

    res = handheld_set[2]
    rec = res.reconstruction
    cid = next(iter(rec.cameras))
    before = list(rec.cameras[cid].params)
    metas = {n: SimpleNamespace(width=320, height=240, focal_length_mm=None, make=None,
                                model=None, focal_px=250.0, focal_length_35mm=27.0)
             for n in res.names}
    held, part, _ = check_focal(rec, metas, True, 1, False)
    assert held is not None and part["radial"] == [0.0] and part["refine_radial"] is False
    assert part["radial_rule"].startswith("held at 0 ([sfm] refine_radial = false; refining it")
    assert held.cameras[cid].params[3] == 0.0 and part["focal_held"] is False
    assert held.cameras[cid].params[0] == pytest.approx(before[0])
    assert list(rec.cameras[cid].params) == before
    assert part["rms_reprojection_error_px"]["held"] > 0
    # by default the street's pinhole images do not earn the term its parameter (BIC)
    held0, default, _ = check_focal(rec, metas)
    print(f"refined {before[3]:+.5f}; {default['radial_rule']}")
    assert default["radial"] == [0.0] and held0 is not None
    assert default["radial_rule"].startswith("held at 0: refining it lowers the RMS")
    assert held0.cameras[cid].params[3] == 0.0 and list(rec.cameras[cid].params) == before


def test_radial_evidence_is_the_chi2_gain_against_bic():
    """radial_evidence: 1000 points seen 3 times (6000 coordinates), one radial parameter.
    Holding it raising the RMS error 0.05 % is a chi^2 gain of 6.0, under ln 6000 = 8.7
    (held); 0.1 % is 12.0 (refined)."""
    from types import SimpleNamespace

    from pipeline.photos import intrinsics

    rec = SimpleNamespace(
        points3D={i: SimpleNamespace(track=SimpleNamespace(length=lambda: 3))
                  for i in range(1000)},
        cameras={1: SimpleNamespace(extra_params_idxs=lambda: [3])})
    gain, penalty = intrinsics.radial_evidence(rec, 0.0005, frozenset({1}))
    assert gain == pytest.approx(6000 * (1.0005**2 - 1)) and penalty == pytest.approx(
        np.log(6000))
    assert gain < penalty
    assert intrinsics.radial_evidence(rec, 0.001, frozenset({1}))[0] > penalty


def test_refine_focal_false_holds_the_focal_in_the_mapper(tmp_path, monkeypatch):
    from pipeline.options import apply_section
    from pipeline.stages import sfm

    o = apply_section(sfm.SfmOptions(), {"refine_focal": False}, tmp_path / "fusemap.toml",
                      "sfm")
    assert o.refine_focal is False
    pycolmap = pytest.importorskip("pycolmap")
    seen = {}

    def fake_mapping(db, images, out, options, **kw):
        seen.update(focal=options.ba_refine_focal_length,
                    pp=options.ba_refine_principal_point, extra=options.ba_refine_extra_params)
        return {}

    monkeypatch.setattr(pycolmap, "incremental_mapping", fake_mapping)
    for refine in (True, False):
        sfm._map(tmp_path / "db", tmp_path, tmp_path / f"out{refine}",
                 sfm.SfmOptions(refine_focal=refine), 0, 1)
        assert seen == {"focal": refine, "pp": False, "extra": True}
    sfm._map(tmp_path / "db", tmp_path, tmp_path / "out_radial",
             sfm.SfmOptions(refine_radial=False), 0, 1)
    assert seen == {"focal": True, "pp": False, "extra": False}


def test_the_mapper_also_starts_from_initial_pairs_spread_over_the_photos(handheld_set):
    """Besides the mapper's own initial pair, SfM maps from pairs spread over the capture
    order (photo k/3 and 2k/3 with its best-verified partner 2-4 photos on), and keeps the
    model with the most photos, then the lowest reprojection error."""
    import pycolmap

    from pipeline.stages import sfm

    _, _, res, folder, _ = handheld_set
    names = sorted(res.names)
    db = folder / "work" / "database.db"
    pairs = sfm.spread_initial_pairs(db, names, 2, 30)
    d = pycolmap.Database.open(str(db))
    name_of = {im.image_id: im.name for im in d.read_all_images()}
    d.close()
    n = len(names)
    assert [names.index(name_of[a]) for a, _, _ in pairs] == [round((n - 1) / 3),
                                                               round(2 * (n - 1) / 3)]
    for a, b, label in pairs:
        gap = names.index(name_of[b]) - names.index(name_of[a])
        assert 2 <= gap <= 4 and label == f"{name_of[a]} + {name_of[b]}"
    assert sfm.spread_initial_pairs(db, names, 0, 30) == []
    assert sfm.spread_initial_pairs(db, names, 2, 10**6) == []  # none verified that well
    assert "the best of 3 starts" in res.mapping  # one seed + the two spread pairs


def test_a_spread_initial_pair_that_cannot_start_leaves_no_colmap_error_line(handheld_set,
                                                                              tmp_path, capfd):
    """The mapper's "Failed to create any sparse model" from a given pair is a start fewer,
    which sfm reports itself: COLMAP's own error line (glog, on fd 2) stays out of the
    terminal, and the log level is restored after."""
    import pycolmap

    from pipeline.stages import sfm

    _, _, res, folder, _ = handheld_set
    db = folder / "work" / "database.db"
    d = pycolmap.Database.open(str(db))
    ids = sorted(im.image_id for im in d.read_all_images())
    d.close()
    sfm.quiet_pycolmap()
    capfd.readouterr()
    # a pair asked to have more inliers than any pair has: no model from it
    opts = sfm.SfmOptions(threads=1, init_min_num_inliers=10**6)
    models = sfm._map(db, folder / "sfm" / "images", tmp_path / "map", opts, 0, len(ids),
                      (ids[0], ids[1]))
    assert models == {}
    assert "Failed to create" not in capfd.readouterr().err
    assert pycolmap.logging.minloglevel == 2
