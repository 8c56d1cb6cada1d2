"""The SfM-to-ENU similarity: exact recovery, levelling by up priors, and its predictive
covariance against Monte Carlo (the message the shared SfM node sends to the photos)."""

from __future__ import annotations

import numpy as np

from fusion_core.rotation import exp_so3
from pipeline.georef import CameraPriors, estimate_similarity, umeyama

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
    from pipeline.georef import Similarity

    sim = Similarity(1.0, np.eye(3), np.zeros(3))  # no covariance
    cov = sim.predicted_cov(np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]))
    assert np.all(np.isinf(np.einsum("nii->ni", cov))) and not np.isnan(cov).any()
