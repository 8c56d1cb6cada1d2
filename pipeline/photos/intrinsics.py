"""The SfM camera's focal length against the photos' EXIF: a prior, held where the images
cannot separate focal length from distance.

Incremental SfM self-calibrates the focal length in bundle adjustment.  Where the geometry
constrains it (a street seen at many depths) that works; where it does not, the focal length
and the distance to the scene trade off along a valley of nearly equal reprojection error and
the model drifts along it.  Measured here (pycolmap 4.2.1, SIMPLE_RADIAL):

* rendered DJI FC300S nadir flights over flat ground (``pipeline.simulate.drone``, 12 photos,
  320x240, 40 m up, seeds 0-3, one thread): the refined focal came out -57 %, -15 %, +56 % and
  -23 % off the truth (other runs: +19 %, +2 %, -6 %) and the flying height -22.7, -6.4,
  +22.9 and -9.1 m off; held at FocalLength / sensor width the RMS reprojection error rose by
  0-2 % and the flying height came out +0.2, -0.7, +1.6 (of which the geotags' 3 % scale
  error is 1.2 m) and +0.2 m off (the field facts: a focal 18 % long puts the cloud metres
  too low);
* the Lund iPhone 4S street set (real, 21 of 29 photos registered): refined 779-806 px
  against 970 px from FocalLength / sensor width and 1035 px from FocalLengthIn35mmFilm;
  holding either raises the RMS error by 0.7-1.2 % (the radial term takes up the rest), and
  the georeference fits its geotags and accelerometer vectors as well (4.87 m, 5.5 degrees
  RMS, both ways);
* the rendered hand-held street (12 photos, depths 2-70 m): refined within 0.1 % of the truth;
  holding an EXIF 15 % off would raise the RMS error 18-34 %.

So the rule, per camera of the model (``check_focal``):

* the **prior** (``focal_prior``): FocalLength (mm) over the sensor width of a known camera
  (:data:`pipeline.photos.cameras.SENSOR_WIDTH_MM`) times the long side in pixels; else
  fusemap's EXIF focal (``PhotoMeta.focal_px``: FocalLengthIn35mmFilm by the diagonal rule,
  else FocalPlaneXResolution).  The table comes first: FocalLength is a precise rational while the
  35 mm equivalent is an integer makers round or define their own way (the FC300S writes 20
  for 20.4, the iPhone 4S 35 for 32.7).  No focal tag: no prior (COLMAP guesses
  1.2 x the long side and refines it freely).  The prior is *trusted* when every photo of the
  camera gives one and they agree within 1 %;
* the focal length is **held** at a trusted prior (set, then a global bundle adjustment with
  the focal constant; principal point constant as in COLMAP, radial term refined) when
  ``[sfm] refine_focal = false``; when the scene is near-planar or seen at nearly one depth
  (``scene_relief``, the median over photos of the 5-95 % spread of their points' depths over
  the median depth, below ``NEAR_PLANAR_RELIEF`` = 0.1: nadir photos of flat ground give
  ~0.03, a street > 1), where focal and distance cannot be told apart; and when the refined
  focal departs from the prior by more than ``FOCAL_TRIAL_MIN_CHANGE`` (0.5 %) but holding it
  costs little RMS reprojection error: at most ``FOCAL_HOLD_CURVATURE`` (4) x the change
  squared, and at most ``FOCAL_HOLD_MAX_RMS_INCREASE`` (2 %) from a change of 7 % on
  (``hold_limit``).  The images then do not determine it better than the EXIF does, so the
  prior wins.  The limit grows with the change squared because the error's valley is
  quadratic about its floor: the valley's curvature is what tells a weak geometry from a
  strong one.  Measured: the rendered walks (30 photos looking along a street, seeds 0-3,
  pycolmap 4.2.1, 2 threads, 8 models) refined up to 2.2 % short of the truth (489-499.7 px
  against 500; the radial term to -0.002..-0.015 for a pinhole), and holding the truth cost
  only 0.01-0.05 % (a curvature of 1-3).  The refined focal scales every depth against the
  baselines, so whole facades 12 m away stood 0.1-0.25 m off the truth, the sparse points as
  much as the dense.  The hand-held street above costs 8-15 x the change squared (8-9 for
  an EXIF 2 % off): refined;
* otherwise the refined focal stays; a departure beyond 5 % from the prior is warned about
  either way (report.json ``sfm.focal_px``, ``focal_exif_px``, ``focal_change_rel``).

The radial term (SIMPLE_RADIAL's k) has the same kind of valley over flat ground: in parallel
nadir strips a wrong k is taken up by a dome or a bowl in the model (James & Robson 2014), which
moves the cameras' height above the ground.  Measured on rendered FC300S flights (a pinhole:
the truth is k = 0), 20 photos at 640x480, focal held, flat seeds 0-2: the refined k came out
-0.0003 / +0.0003 / -0.0005 and the flying height -0.43 / -0.91 / +0.63 m off; held at 0,
-0.46 / -0.89 / +0.60 m.  Renders whose corners were blurred up to 1.8x more than their
centre (a renderer error, since fixed) drove the refined k to +0.0024 to +0.0043 and took
0.16-0.27 m off the heights: corners softer than the centre, which real lenses have too, read
as a dome.  Holding it costs a pinhole nothing measurable (0.00 %) of RMS reprojection error
and a barrel lens of k = -0.05 26 % over flat ground, 57 % with buildings (refined to -0.0499
and -0.0502; on the blurred renders the same lens had cost only 5.6 %).

So the radial term must earn its place (``radial_evidence``): after the focal rule, a copy
with every radial term at 0 is bundle-adjusted, and the term stays refined only when refining
lowers the reprojection chi^2 (2 n observed coordinates, in units of the refined model's mean
square error) by more than BIC's ln(2 n) per parameter; else the model with the term at 0 is
kept (a pinhole, or a phone that undistorts its photos: the images show no distortion).  For
the 30-photo walks (about 25,000 coordinates, a penalty of 10) that is an RMS drop of about
0.02 %; a barrel lens of k = -0.05 costs 26-57 %.  Measured on the rendered walks (pinholes,
2-thread models): seeds 0, 1 and 3 gained nothing from the term (chi^2 -2 to -0.5: the
held copy's adjustment converged a little further) and are held; seed 2's held focal left
a term of -0.009 that earns 0.12 % (chi^2 about 60) and stays.  Seed 1's dense cloud, 3
models each: 89.4-89.5 % of its points within 3x the median error with the term held in
the mapper, 88.1-89.4 % refined.  Where the term stays refined in a
near-planar scene the cost is named in ``sfm.radial_rule`` (above ``RADIAL_HELD_WARN_COST``
the photos count as distorted), and ``[sfm] refine_radial = false`` holds it at 0 (in the
mapper and in the held model) for photos the camera undistorted itself (report.json
``sfm.radial``: the value used).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.photos.cameras import sensor_width_mm

__all__ = ["FOCAL_HOLD_CURVATURE", "FOCAL_HOLD_MAX_RMS_INCREASE", "FOCAL_TRIAL_MIN_CHANGE",
           "FOCAL_WARN_CHANGE", "NEAR_PLANAR_RELIEF",
           "PRIOR_AGREE", "RADIAL_HELD_WARN_COST", "FocalPrior", "check_focal", "focal_prior",
           "hold_limit", "radial_evidence", "scene_relief"]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: a refined focal further than this from the prior is warned about
FOCAL_WARN_CHANGE = 0.05
#: a refined focal within this of a trusted prior is kept without a trial (the prior's own
#: accuracy: FocalLengthIn35mmFilm is an integer, 27 mm rounds by up to 1.9 %)
FOCAL_TRIAL_MIN_CHANGE = 0.005
#: the RMS increase a hold may cost grows with the change squared (a valley of reprojection
#: error is quadratic about its floor): at most this times the change^2, capped at
#: FOCAL_HOLD_MAX_RMS_INCREASE (from a 7 % change on)
FOCAL_HOLD_CURVATURE = 4.0
#: below this scene relief (depth spread over depth) focal and distance are confounded
NEAR_PLANAR_RELIEF = 0.1
#: holding the focal at the prior may raise the RMS reprojection error this much (relative)
#: before the images count as determining it
FOCAL_HOLD_MAX_RMS_INCREASE = 0.02
#: with [sfm] refine_radial = false, refining the radial term may lower the RMS reprojection
#: error this much (relative) before the photos count as distorted (a warning; refined over
#: flat ground, the rule says so): rendered nadir flights, a pinhole 0.00 %, a lens of
#: k = -0.05 26 % (57 % with buildings)
RADIAL_HELD_WARN_COST = 0.001
#: the photos of one camera agree on the prior within this (relative)
PRIOR_AGREE = 0.01


def hold_limit(change: float) -> float:
    """The largest relative rise of RMS reprojection error at which a focal length that SfM
    moved by ``change`` (relative) from a trusted EXIF prior is held at the prior: the images
    do not determine it better than that (module docstring)."""
    return min(FOCAL_HOLD_MAX_RMS_INCREASE, FOCAL_HOLD_CURVATURE * change * change)


@dataclass
class FocalPrior:
    focal_px: float  # in the pixels of the photo's stored grid
    source: str


def focal_prior(meta: Any) -> FocalPrior | None:
    """A photo's focal length in pixels from its EXIF (module docstring: the table first)."""
    w, h = getattr(meta, "width", None), getattr(meta, "height", None)
    f_mm = getattr(meta, "focal_length_mm", None)
    sw = sensor_width_mm(getattr(meta, "make", None), getattr(meta, "model", None))
    if w and h and f_mm and sw:
        return FocalPrior(f_mm / sw * max(w, h), f"FocalLength {f_mm:g} mm on the "
                                                 f"{meta.make} {meta.model}'s {sw:g} mm sensor")
    f_px = getattr(meta, "focal_px", None)
    if f_px and np.isfinite(f_px) and f_px > 0:
        src = ("FocalLengthIn35mmFilm" if getattr(meta, "focal_length_35mm", None)
               else "FocalLength x FocalPlaneXResolution")
        return FocalPrior(float(f_px), src)
    return None


def _focal_of(cam) -> float:
    return float(np.mean([cam.params[i] for i in cam.focal_length_idxs()]))


def _radial_of(cam) -> list[float]:
    return [float(cam.params[i]) for i in cam.extra_params_idxs()]


def scene_relief(rec, camera_id: int | None = None) -> float:
    """Median over the registered photos (of ``camera_id``, or all) of the 5-95 % spread of
    their observed points' depths divided by the median depth."""
    xyz_by_id = {i: p.xyz for i, p in rec.points3D.items()}
    out = []
    for img in rec.images.values():
        if not img.has_pose or (camera_id is not None and img.camera_id != camera_id):
            continue
        ids = [p.point3D_id for p in img.points2D if p.has_point3D()]
        if len(ids) < 10:
            continue
        xyz = np.array([xyz_by_id[i] for i in ids])
        T = img.cam_from_world()
        z = xyz @ np.asarray(T.rotation.matrix())[2] + float(np.asarray(T.translation)[2])
        med = float(np.median(z))
        if med > 0:
            out.append(float(np.percentile(z, 95) - np.percentile(z, 5)) / med)
    return float(np.median(out)) if out else float("nan")


def _rms_error(rec) -> float:
    e = np.array([p.error for p in rec.points3D.values()], dtype=float)
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def radial_evidence(rec, cost: float, cameras: frozenset[int]) -> tuple[float, float]:
    """(gain, penalty) of refining the radial terms of ``cameras`` in the model ``rec``: the
    drop of the reprojection chi^2 (its 2 n observed coordinates in units of ``rec``'s mean
    square error) against holding them at 0, which raised the RMS error by ``cost``
    (relative), and BIC's ln(2 n) per parameter.  Refining earns its parameters when the gain
    exceeds the penalty."""
    n_obs = 2 * sum(p.track.length() for p in rec.points3D.values())
    n_par = sum(len(list(rec.cameras[c].extra_params_idxs())) for c in cameras)
    gain = n_obs * ((1.0 + cost) ** 2 - 1.0)
    return float(gain), float(n_par * math.log(max(n_obs, 2)))


def _held(rec, focal: dict[int, float], threads: int, no_radial: frozenset[int] = frozenset()):
    """A copy of ``rec`` with these cameras' focal lengths set and held through a global bundle
    adjustment (points, poses and the radial terms refined; principal points and the other
    cameras' focal lengths constant); the cameras in ``no_radial`` have their radial terms
    set to 0 and held (every camera, or cameras whose focal is held)."""
    import pycolmap  # heavy (COLMAP): only when a focal length is held

    out = pycolmap.Reconstruction(rec)
    for cid, cam in out.cameras.items():
        p = np.array(cam.params, dtype=float)
        if cid in focal:
            p[list(cam.focal_length_idxs())] = focal[cid]
        if cid in no_radial:
            p[list(cam.extra_params_idxs())] = 0.0
        cam.params = p.tolist()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_principal_point = False
    opts.refine_extra_params = not no_radial >= {c for c, _ in out.cameras.items()}
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = max(1, threads)
    cfg = pycolmap.BundleAdjustmentConfig()
    for i in out.reg_image_ids():
        cfg.add_image(i)
    if opts.refine_extra_params:  # some radial terms refined: hold the others camera by camera
        for cid in no_radial & focal.keys():  # (focal and principal point are held anyway)
            cfg.set_constant_cam_intrinsics(cid)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    # the low-level adjuster: pycolmap.bundle_adjustment resets the log level (it logs)
    pycolmap.create_default_bundle_adjuster(opts, cfg, out).solve()
    out.update_point_3d_errors()
    return out


def check_focal(rec, metas_by_name: dict[str, Any], refine_focal: bool = True,
                threads: int = 1, refine_radial: bool = True
                ) -> tuple[Any, dict[str, Any], list[str]]:
    """The focal-length rule of the module docstring on an SfM model (a
    ``pycolmap.Reconstruction``, or None): returns the held model (a copy of ``rec`` with the
    held focal lengths, bundle-adjusted; None when no focal is held: ``rec`` is never
    changed), report.json's ``sfm`` part and the warnings.  The caller makes its SfM result
    from the held model (:func:`pipeline.stages.sfm.result_from_reconstruction`)."""
    if rec is None:
        return None, {}, []
    warnings: list[str] = []
    rows: list[dict[str, Any]] = []
    hold: dict[int, float] = {}  # camera id -> the focal it is held at
    why: dict[int, str] = {}  # camera id -> the rule that decided
    trial: set[int] = set()
    relief_of: dict[int, float] = {}
    change_of: dict[int, float] = {}  # camera id -> refined / prior - 1
    for cid, cam in sorted(rec.cameras.items()):
        imgs = [im for im in rec.images.values() if im.camera_id == cid and im.has_pose]
        if not imgs:
            continue
        f_ref = _focal_of(cam)
        priors = []
        for im in imgs:
            m = metas_by_name.get(im.name)
            pr = focal_prior(m) if m is not None else None
            long_side = max(getattr(m, "width", 0) or 0, getattr(m, "height", 0) or 0)
            if pr is not None and long_side:  # the photo's grid -> the camera's
                pr.focal_px *= max(cam.width, cam.height) / long_side
            priors.append(pr)
        known = [p for p in priors if p is not None]
        f_prior = float(np.median([p.focal_px for p in known])) if known else None
        trusted = bool(f_prior is not None and len(known) == len(priors)
                       and max(abs(p.focal_px / f_prior - 1.0) for p in known) <= PRIOR_AGREE)
        relief = relief_of[cid] = scene_relief(rec, cid)
        change = f_ref / f_prior - 1.0 if f_prior else None
        rows.append({
            "camera_id": int(cid), "images": len(imgs), "model": cam.model_name,
            "focal_refined_px": round(f_ref, 3),
            "focal_exif_px": round(f_prior, 3) if f_prior is not None else None,
            "focal_exif_source": known[0].source if known else
            "none (no focal tag: COLMAP's guess, 1.2 x the long side)",
            "focal_exif_trusted": trusted,
            "focal_change_rel": round(change, 5) if change is not None else None,
            "scene_relief": round(relief, 4) if np.isfinite(relief) else None,
        })
        if not trusted or f_prior is None:
            why[cid] = "refined: no trusted EXIF prior"
            if not refine_focal:
                why[cid] = "held at COLMAP's start value ([sfm] refine_focal = false)"
                warnings.append(
                    f"[sfm] refine_focal = false held camera {cid}'s focal length at "
                    f"{f_ref:.1f} px although its photos give no trusted EXIF focal length "
                    "(that is COLMAP's guess): set refine_focal = true for such photos")
        elif not refine_focal:
            hold[cid], why[cid] = f_prior, "[sfm] refine_focal = false"
        elif np.isfinite(relief) and relief < NEAR_PLANAR_RELIEF:
            hold[cid], why[cid] = f_prior, (
                f"a near-planar scene, relief {relief:.3f} < {NEAR_PLANAR_RELIEF:g}, cannot "
                "separate focal length from distance")
        elif change is not None and abs(change) > FOCAL_TRIAL_MIN_CHANGE:
            hold[cid] = f_prior  # a trial: decided on the held copy's reprojection error
            trial.add(cid)
            change_of[cid] = change
        else:
            why[cid] = f"refined: within {FOCAL_TRIAL_MIN_CHANGE:.1%} of the EXIF prior"
    if not rows:
        return None, {}, []
    # a focal already at its prior (refine_focal = false with COLMAP's own EXIF value) needs
    # no adjustment
    move = {c: f for c, f in hold.items() if abs(_focal_of(rec.cameras[c]) / f - 1.0) > 1e-4}
    # [sfm] refine_radial = false: every camera's radial term at 0 (where the mapper kept it)
    no_radial = frozenset(() if refine_radial else (c for c, _ in rec.cameras.items()))
    held = None
    errors: dict[str, float] = {}
    if move:
        errors["refined"] = round(_rms_error(rec), 4)
        held = _held(rec, move, threads, no_radial)
        increase = _rms_error(held) / _rms_error(rec) - 1.0
        dropped = False
        for c in sorted(trial):
            moved = abs(change_of[c])
            limit = hold_limit(moved)
            if increase > limit:  # the images do determine it
                why[c] = (f"refined: holding the EXIF prior raises the RMS reprojection error "
                          f"{increase:.2%}, more than {limit:.2%} for a "
                          f"{moved:.1%} change")
                hold.pop(c)
                move.pop(c, None)
                dropped = True
            else:
                why[c] = (f"holding it changes the RMS reprojection error by {increase:+.2%}, "
                          f"within {limit:.2%} for a "
                          f"{moved:.1%} change: the "
                          "images do not determine the focal length better than the EXIF")
        if dropped:
            held = _held(rec, move, threads, no_radial) if move else None
        if held is not None:
            errors["held"] = round(_rms_error(held), 4)
    if no_radial and held is None and any(
            any(_radial_of(rec.cameras[c])) for c in no_radial):  # mapped with them refined
        held = _held(rec, dict(hold), threads, no_radial)
        errors["held"] = round(_rms_error(held), 4)
    # the radial term: held at 0 where refining it does not earn its parameters (BIC); in a
    # near-planar scene where it does, the cost is named (the dome of the module docstring);
    # held at 0 by the options: what refining it would gain, and a warning when that says the
    # lens is distorted
    planar = frozenset(c for c in hold if relief_of[c] < NEAR_PLANAR_RELIEF)
    radial_cost = None
    radial_bic: tuple[float, float] | None = None  # (chi^2 gain of refining, BIC penalty)
    zeroed = False  # the rule held the radial terms at 0
    base = held if held is not None else rec
    curved = frozenset(c for c in relief_of if any(_radial_of(rec.cameras[c])))
    if refine_radial and curved:
        zero = _held(rec, dict(hold), threads, curved)
        radial_cost = _rms_error(zero) / _rms_error(base) - 1
        radial_bic = radial_evidence(base, radial_cost, curved)
        zeroed = radial_bic[0] <= radial_bic[1]
        if zeroed:  # the images do not need the term: the pinhole
            base = held = zero
            errors.setdefault("refined", round(_rms_error(rec), 4))
            errors["held"] = round(_rms_error(zero), 4)
    elif not refine_radial:
        radial_cost = _rms_error(base) / _rms_error(_held(base, dict(hold), threads)) - 1
        if radial_cost > RADIAL_HELD_WARN_COST:
            warnings.append(
                f"[sfm] refine_radial = false held the lens's radial distortion at 0, but "
                f"refining it lowers the RMS reprojection error {radial_cost:.2%}: the photos "
                "are not undistorted (a held term bends the model: metres of height over flat "
                "ground); set refine_radial = true")
    for r in rows:
        cid = r["camera_id"]
        r["radial"] = [round(v, 6) for v in _radial_of(base.cameras[cid])]
        if not refine_radial:
            r["radial_rule"] = (f"held at 0 ([sfm] refine_radial = false; refining it would "
                                f"lower the RMS reprojection error {radial_cost:.2%})")
        elif cid in curved and zeroed and radial_bic is not None:
            r["radial_rule"] = (
                f"held at 0: refining it lowers the RMS reprojection error only "
                f"{max(radial_cost or 0.0, 0.0):.3%} (chi^2 {radial_bic[0]:.1f}, less than "
                f"the {radial_bic[1]:.1f} its parameters must earn): the images show no lens "
                "distortion")
        elif cid in planar and radial_cost is not None and radial_cost > RADIAL_HELD_WARN_COST:
            r["radial_rule"] = ("refined: the photos are distorted (holding it at 0 in this "
                                "near-planar scene raises the RMS reprojection error "
                                f"{radial_cost:.2%})")
        elif cid in planar and radial_cost is not None:
            r["radial_rule"] = (
                "refined; a near-planar scene cannot separate a small radial term from a "
                "curvature of the surface (holding it at 0 raises the RMS reprojection error "
                f"{max(radial_cost, 0.0):.2%}): set [sfm] refine_radial = false if the camera "
                "removes its lens distortion, or add ground control points")
        elif radial_cost is not None and radial_bic is not None:
            r["radial_rule"] = (f"refined: holding it at 0 raises the RMS reprojection error "
                                f"{radial_cost:.3%} (chi^2 {radial_bic[0]:.1f}, more than the "
                                f"{radial_bic[1]:.1f} its parameters must earn)")
        else:
            r["radial_rule"] = "refined"
        r["focal_held"] = cid in hold
        r["focal_px"] = round(hold[cid], 3) if cid in hold else r["focal_refined_px"]
        r["focal_rule"] = (f"held at the EXIF prior ({why[cid]})" if cid in hold
                           else why[cid])
        ch = r["focal_change_rel"]
        if ch is not None and abs(ch) > FOCAL_WARN_CHANGE:
            what = (f"held at the EXIF value ({why[cid]})" if cid in hold else
                    f"kept ({why[cid]}; check the photos for digital zoom or cropping, or set "
                    "[sfm] refine_focal = false to hold the EXIF value; with uncropped photos "
                    "the model may have folded, an unlucky SfM start: try another [sfm] seed, "
                    "e.g. 10, or more [sfm] init_pair_attempts)")
            warnings.append(
                f"SfM's self-calibrated focal length of camera {cid} "
                f"({r['focal_refined_px']:.1f} px) departs {ch:+.1%} from the photos' EXIF "
                f"({r['focal_exif_px']:.1f} px, {r['focal_exif_source']}): {what}")
    main = max(rows, key=lambda r: r["images"])
    part = {k: main[k] for k in ("focal_px", "focal_exif_px", "focal_change_rel",
                                 "focal_refined_px", "focal_exif_source", "focal_exif_trusted",
                                 "focal_held", "focal_rule", "scene_relief", "radial",
                                 "radial_rule")}
    part["refine_focal"] = bool(refine_focal)
    part["refine_radial"] = bool(refine_radial)
    if errors:
        part["rms_reprojection_error_px"] = errors
    if len(rows) > 1:
        part["cameras"] = rows
    return held, part, warnings
