"""The messages from the similarity fit back to the fusion (``fusemap run``'s exchange).

The georeferenced SfM cameras give the device's heading at every photo (:func:`sfm_headings`),
constant nodes of the next fusion when they are known better than the log's own heading; the
fit and the fusion exchange messages until the headings agree (:func:`headings_agree`) or
``MAX_EXCHANGE_ROUNDS`` is reached.  The trajectory's fusion then gets the georeferenced camera
centres as position constant nodes (:func:`sfm_positions`); its sigmas stay at least the log's
own fusion's (:func:`with_log_sigma`: the centres were placed by that same track).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion_core.rotation import heading_of
from pipeline.cache import StageCache
from pipeline.project import Project
from pipeline.stages.alignment import Georeference, fit
from pipeline.stages.control_fit import ControlTargets
from pipeline.stages.fuse import FuseOptions, FuseResult, FusionInputs, fuse_cached, log_digest
from pipeline.stages.georef import Similarity
from pipeline.stages.priors import GeotagFixes, camera_priors
from pipeline.stages.timesync import CameraFromDeviceSource, TimeSync

#: rounds of the exchange between the similarity fit and the fusion (each round after the
#: first is one more fusion with the SfM cameras' headings)
MAX_EXCHANGE_ROUNDS = 3
#: the prior share of wrong SfM headings and positions in the fusion
SFM_OUTLIER_PROB = 0.05
#: the fewest photos with a time for SfM headings
MIN_HEADING_PHOTOS = 3
#: a round changed the headings by less than this share of their sigma: the exchange is done
AGREE_SHARE_OF_SIGMA = 0.25

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@dataclass
class SfmHeadings:
    """The device heading at each photo time (log clock) from the georeferenced SfM cameras."""

    t_s: list[float]
    heading_rad: list[float]
    sigma_rad: list[float]
    source: str
    outlier_prob: float = SFM_OUTLIER_PROB

    def as_dict(self) -> dict[str, Any]:
        """The fusion's ``headings`` argument (and its cache key)."""
        return {"t_s": self.t_s, "heading_rad": self.heading_rad, "sigma_rad": self.sigma_rad,
                "outlier_prob": self.outlier_prob, "source": self.source}


@dataclass
class SfmPositions:
    """The georeferenced SfM camera centres at the photo times (log clock), ENU about
    ``origin``, with a one sigma per axis."""

    t_s: list[float]
    enu_m: list[list[float]]
    sigma_m: list[list[float]]
    origin: dict[str, float]
    outlier_prob: float = SFM_OUTLIER_PROB

    def as_dict(self) -> dict[str, Any]:
        """The fusion's ``positions`` argument (and its cache key)."""
        return {"t_s": self.t_s, "enu_m": self.enu_m, "sigma_m": self.sigma_m,
                "origin": self.origin, "outlier_prob": self.outlier_prob}


def sfm_headings(world_from_camera: NDArray[np.float64], sim3: Similarity, sync: TimeSync,
                 photo_t: NDArray[np.float64], fused: Any, *, min_sigma_deg: float,
                 photo_sigma_deg: float) -> SfmHeadings | None:
    """The device heading at each photo from the georeferenced SfM camera and
    camera_from_device, when it is better known than the fusion's own heading (None
    otherwise).  The similarity's yaw uncertainty is common to all photos, so each heading's
    sigma is sqrt(n) times it (with the per-photo SfM noise): together they carry the fit's
    information once."""
    if (fused is None or sync.time_offset_s is None
            or sync.cfd_source is CameraFromDeviceSource.PHONE_DEFAULT):
        return None
    ok = np.isfinite(photo_t)
    n = int(ok.sum())
    if n < MIN_HEADING_PHOTOS:
        return None
    yaw_sig = float(np.radians(max(sim3.report["rotation_sigma_deg"][2], min_sigma_deg)))
    own = fused.report.get("heading", {})
    if own.get("sigma_deg") and np.radians(own["sigma_deg"]) <= yaw_sig:
        return None  # the fusion's heading (from motion) is already better
    C = np.asarray(sync.camera_from_device, dtype=float)
    Rwd = sim3.R @ world_from_camera[ok] @ C
    per_photo = np.radians(photo_sigma_deg)
    sig = np.sqrt(n * yaw_sig**2 + per_photo**2)
    return SfmHeadings((photo_t[ok] - sync.time_offset_s).round(6).tolist(),
                       heading_of(Rwd).round(9).tolist(), [round(float(sig), 9)] * n,
                       f"georeferenced SfM cameras ({n} photos)")


def headings_agree(new: SfmHeadings, old: SfmHeadings | None,
                   share_of_sigma: float = AGREE_SHARE_OF_SIGMA) -> bool:
    """Whether a round of the exchange changed the SfM cameras' headings by less than
    ``share_of_sigma`` of their sigma (on average): the fit and the fusion agree."""
    if old is None or len(new.t_s) != len(old.t_s):
        return False
    d = np.angle(np.exp(1j * (np.asarray(new.heading_rad) - np.asarray(old.heading_rad))))
    n = len(new.t_s)
    return bool(abs(float(np.mean(d))) < share_of_sigma * float(np.median(new.sigma_rad))
                / np.sqrt(n))


def sfm_positions(centres: NDArray[np.float64], sim3: Similarity, photo_t: NDArray[np.float64],
                  sync: TimeSync, origin: dict[str, float], sigma_m: float) -> SfmPositions:
    """The georeferenced SfM camera centres at the photo times (log clock), one sigma per axis
    from the similarity's predictive covariance and the SfM centres' own noise ``sigma_m``."""
    ok = np.isfinite(photo_t)
    c = centres[ok]
    cov = sim3.predicted_cov(c)
    var = np.einsum("nii->ni", cov) + sigma_m**2
    return SfmPositions(sync.log_times(photo_t[ok]).round(6).tolist(),
                        sim3.apply(c).round(6).tolist(),
                        np.sqrt(np.clip(var, 0.0, None)).round(6).tolist(), origin)


def with_log_sigma(track: FuseResult, fused: FuseResult) -> FuseResult:
    """The trajectory fused with the georeferenced SfM centres, each position's one sigma no
    smaller than the log's own fusion gives it there (``fused``).  The centres were placed by
    that same fused track (the similarity's fit), so they sharpen its shape between the fixes
    but add nothing to where it is: fused again as independent fixes they would count the
    track's own information once per photo.  Measured on short rendered walks (11 photos):
    the vertical sigma 0.97 -> 0.29 m for the same 1.1 m error, 2-sigma coverage 1.00 ->
    0.01."""
    sx = np.column_stack([np.interp(track.t_unix_s, fused.t_unix_s, fused.sigma_enu_m[:, k])
                          for k in range(3)])
    sigma = np.maximum(track.sigma_enu_m, sx)
    report = {**track.report, "sigma_median_m": np.median(sigma, axis=0).round(4).tolist(),
              "sigma_from": "the log's fusion without the SfM camera centres (placed by that "
                            "same track: they sharpen its shape, not where it is)"}
    return replace(track, sigma_enu_m=sigma, report=report)


class Fusions:
    """The run's fusions of one log (``streams``; None: no log, no fusion): the log's digest
    made once, each call one cached fusion with the photos' ``geotags`` and the SfM headings
    and positions of that round."""

    def __init__(self, project: Project, streams: FusionInputs | None, options: FuseOptions,
                 cache: StageCache, geotags: GeotagFixes | None) -> None:
        self.project, self.streams, self.options, self.cache = project, streams, options, cache
        self.geotags = geotags.as_dict() if geotags is not None else None
        # the log's bytes are hashed once for the cache keys of all the fusions
        self.digest = log_digest(project) if streams is not None and cache.folder is not None \
            else None

    def __call__(self, headings: SfmHeadings | None, positions: SfmPositions | None,
                 stage: str) -> FuseResult | None:
        if self.streams is None:
            return None
        inputs = self.streams.with_extras(
            geotags=self.geotags, headings=headings.as_dict() if headings else None,
            positions=positions.as_dict() if positions else None)
        return fuse_cached(self.project, inputs, self.options, self.cache, stage=stage,
                           digest=self.digest)


def converge(res: Any, by_name: dict[str, Any], fused: FuseResult | None, fuse: Fusions,
             sync: TimeSync, origin: dict[str, float], photo_t: NDArray[np.float64],
             warnings: list[str], *, default_geotag_accuracy_m: float,
             compass_default_sigma_deg: float, use_sfm_headings: bool, min_sigma_deg: float,
             photo_sigma_deg: float, control: ControlTargets | None = None,
             lines_up: dict[str, NDArray[np.float64]] | None = None
             ) -> tuple[Georeference, SfmHeadings | None, FuseResult | None]:
    """The fit and the graph exchange messages until they agree: the fused poses at the photo
    times are the fit's priors (:func:`pipeline.stages.priors.camera_priors`); the
    georeferenced SfM cameras give the device's heading at every photo, constant nodes of the
    next fusion (the IMU's horizontal force then counts in ENU) when they are known better than
    the log's own heading (``use_sfm_headings``); ``control`` (ground control points) joins
    every fit, ``lines_up`` (the up of photos' vertical lines) the priors.  Returns the final
    fit, the headings the last
    fusion had, and that fusion; the fits' warnings are added to ``warnings`` (each once)."""
    headings = None
    for round_ in range(1, MAX_EXCHANGE_ROUNDS + 1):
        cam, sources = camera_priors(res.names, by_name, fused, sync, origin, photo_t,
                                     default_geotag_accuracy_m=default_geotag_accuracy_m,
                                     compass_default_sigma_deg=compass_default_sigma_deg,
                                     control=control, lines_up=lines_up)
        geo = fit(res.centres, res.world_from_camera, res.points_xyz, cam, sources, control)
        warnings += [w for w in geo.warnings if w not in warnings]
        new = sfm_headings(res.world_from_camera, geo.similarity, sync, photo_t, fused,
                           min_sigma_deg=min_sigma_deg, photo_sigma_deg=photo_sigma_deg) \
            if use_sfm_headings else None
        if new is None or headings_agree(new, headings) or round_ == MAX_EXCHANGE_ROUNDS:
            break
        headings = new
        log.info("fusing again with the SfM cameras' headings")
        fused = fuse(headings, None, "refusion" if round_ == 1 else f"refusion{round_}")
    # the final fit's: an unobservable scale and its rule
    warnings += [w for w in geo.similarity.warnings if w not in warnings]
    return geo, headings, fused
