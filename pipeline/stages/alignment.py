"""The SfM model's georeference: the similarity fit (:mod:`pipeline.stages.georef`) on the
cameras' priors (:mod:`pipeline.stages.priors`), with the photo headings that disagree with
everything else dropped, and how the final cameras agree with what each photo said of itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray

from pipeline.stages.control_fit import ControlTargets
from pipeline.stages.georef import CameraPriors, Similarity, estimate_similarity
from pipeline.stages.priors import HeadingSource, PriorSources
from pipeline.stages.timesync import TimeSync

#: photo compasses (or gimbal yaws) whose residual against the fit is beyond this (RMS, deg)
#: are dropped
COMPASS_DISAGREE_DEG = 45.0
#: the cameras' position residual beyond this many times the priors' 3-D sigma is warned about
POSITION_RESIDUAL_WARN_FACTOR = 3.0
#: the least prior sigma (m) of that test
POSITION_RESIDUAL_MIN_SIGMA_M = 0.1


@dataclass
class Georeference:
    """The SfM-to-ENU similarity and what it was fitted on."""

    similarity: Similarity
    priors: CameraPriors
    sources: PriorSources
    #: what the user is told: dropped headings, an unobservable scale and its rule, a
    #: distorted model
    warnings: list[str] = field(default_factory=list)

    @property
    def scale_sigma_rel(self) -> float:
        return float(self.similarity.report["scale_sigma_rel"])

    @property
    def scale_observable(self) -> bool:
        return bool(self.similarity.report["scale_observable"])

    @property
    def position_residual_rms_m(self) -> float | None:
        """None when no camera had a position prior (control points alone)."""
        v = self.similarity.report["position_residual_rms_m"]
        return None if v is None else float(v)

    def report(self) -> dict[str, Any]:
        """report.json's ``georeference``."""
        return {**self.similarity.report, "priors": self.sources.report()}


def _add(warnings: list[str], msg: str) -> None:
    if msg not in warnings:
        warnings.append(msg)


def fit(centres: NDArray[np.float64], world_from_camera: NDArray[np.float64],
        points: NDArray[np.float64] | None, priors: CameraPriors, sources: PriorSources,
        control: ControlTargets | None = None) -> Georeference:
    """The SfM-to-ENU similarity; photo compasses and gimbal yaws that disagree with
    everything else as a whole (a phone writing the heading of another device axis) are dropped
    from ``priors`` and ``sources`` with a warning."""
    warnings: list[str] = []

    def solve() -> Similarity:
        return estimate_similarity(centres, world_from_camera, priors, points=points,
                                   control=control)

    sim3 = solve()
    rms = sim3.report.get("compass_residual_rms_deg")
    if rms is not None and rms > COMPASS_DISAGREE_DEG:
        _add(warnings, f"the photos' compass headings disagree with the cameras' fitted viewing "
                       f"directions by {rms:.0f} deg RMS: not used (the camera app may write "
                       "the heading of another device axis)")
        priors.compass_rad = None
        priors.compass_sigma_rad = None
        sources.drop(HeadingSource.COMPASS)
        sim3 = solve()
    rms = sim3.report.get("heading_residual_rms_deg")
    if rms is not None and rms > COMPASS_DISAGREE_DEG:
        _add(warnings, f"the drone gimbal yaws (XMP) disagree with the cameras' fitted headings "
                       f"by {rms:.0f} deg RMS: not used")
        priors.heading_rad = None
        priors.heading_sigma_rad = None
        sources.drop(HeadingSource.GIMBAL_YAW)
        sim3 = solve()
    return Georeference(sim3, priors, sources, warnings)


def distortion_warning(geo: Georeference) -> str | None:
    """A warning when the cameras fit their position priors much worse than the priors' sigma
    (the SfM model may be distorted), else None."""
    p = geo.priors
    rms = geo.position_residual_rms_m
    if rms is None:
        return None
    pos_sig = float(np.median(p.pos_sigma_m[np.isfinite(p.pos_enu_m[:, 0])]))
    if rms > POSITION_RESIDUAL_WARN_FACTOR * max(pos_sig, POSITION_RESIDUAL_MIN_SIGMA_M) \
            * np.sqrt(3.0):
        return (f"the SfM cameras fit their position priors to {rms:.1f} m RMS against a prior "
                f"sigma of {pos_sig:.1f} m: the SfM model may be distorted (try --threads 1, "
                "more overlap between photos, or check the geotags)")
    return None


def stats(x: Any) -> dict[str, Any]:
    """n, median, RMS and max of a list of non-negative numbers ({"n": 0} when empty)."""
    x = np.asarray(x, dtype=float)
    if not x.size:
        return {"n": 0}
    return {"n": int(x.size), "median": round(float(np.median(x)), 4),
            "rms": round(float(np.sqrt(np.mean(x**2))), 4), "max": round(float(x.max()), 4)}


#: the levelled cameras disagreeing with their photos' vertical lines by more than this at
#: the median (degrees) ...
LINES_DISAGREE_DEG = 5.0
#: ... over at least this many photos, is warned about
LINES_DISAGREE_MIN_PHOTOS = 5
#: fewer photos (2 or more) are warned about when every one of them disagrees by more than
#: this (degrees): lines and accelerometers agree to 1-3 on real streets, a sign error is 25-50
LINES_FEW_DISAGREE_DEG = 10.0


def lines_agreement(names: list[str], lines_up: dict[str, NDArray[np.float64]],
                    W_enu: NDArray[np.float64], levelled_by_lines: set[str]
                    ) -> tuple[dict[str, Any], str | None]:
    """The angle between each levelled camera's up and the up of its photo's vertical lines
    (:mod:`pipeline.photos.vertical`; photos whose prior those lines were are left out: that
    would be the fit against itself): the stats, and a warning when the median is beyond
    ``LINES_DISAGREE_DEG`` over ``LINES_DISAGREE_MIN_PHOTOS`` photos or more, or, over 2 to
    ``LINES_DISAGREE_MIN_PHOTOS`` - 1 photos, when every one of them is beyond
    ``LINES_FEW_DISAGREE_DEG``."""
    deg = [float(np.degrees(np.arccos(np.clip(lines_up[n] @ W_enu[i, 2, :], -1.0, 1.0))))
           for i, n in enumerate(names) if n in lines_up and n not in levelled_by_lines]
    out = stats(deg)
    if len(deg) >= LINES_DISAGREE_MIN_PHOTOS and out["median"] > LINES_DISAGREE_DEG:
        by = f"by {out['median']:.1f} deg at the median over {len(deg)} photos"
    elif len(deg) >= 2 and min(deg) > LINES_FEW_DISAGREE_DEG:
        by = f"by {min(deg):.1f} deg or more in every one of its {len(deg)} photos"
    else:
        return out, None
    return out, (f"the levelled cameras' up disagrees with the vertical lines in their photos "
                 f"(walls, posts) {by}: the levelling may be off (check camera_from_device in "
                 "calibration.toml, the log's orientation, or the photos' accelerometer "
                 "vectors)")


def agreement(names: list[str], by_name: dict[str, Any], centres: NDArray[np.float64],
              W_enu: NDArray[np.float64], origin: dict[str, float], sync: TimeSync
              ) -> dict[str, Any]:
    """How the final cameras agree with what each photo said of itself: the angle between a
    camera's levelled up vector and its own accelerometer vector (Mapillary), and the distance
    from its final centre to its EXIF geotag (horizontal, vertical)."""
    up_cam = W_enu[:, 2, :]  # ENU up in each camera's axes
    acc_deg, d_h, d_v = [], [], []
    for i, name in enumerate(names):
        m = by_name[name]
        a = sync.up_from_accelerometer(m)
        if a is not None:
            acc_deg.append(np.degrees(np.arccos(np.clip(a @ up_cam[i], -1.0, 1.0))))
        if m.lat_deg is not None and m.lon_deg is not None:
            e, n, u = pymap3d.geodetic2enu(m.lat_deg, m.lon_deg, m.alt_m or origin["h_m"],
                                           origin["lat_deg"], origin["lon_deg"], origin["h_m"])
            d_h.append(float(np.hypot(centres[i, 0] - e, centres[i, 1] - n)))
            if m.alt_m is not None:
                d_v.append(abs(float(centres[i, 2] - u)))
    return {"up_vs_photo_accelerometer_deg": stats(acc_deg),
            "centre_vs_geotag_horizontal_m": stats(d_h),
            "centre_vs_geotag_vertical_m": stats(d_v)}
