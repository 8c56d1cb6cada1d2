"""Each SfM camera's priors in ENU for the georeferencing fit (:mod:`pipeline.stages.georef`).

Positions: the fused trajectory at the photo's time (log clock), else the photo's EXIF geotag
(its altitude, else a DJI photo's XMP AbsoluteAltitude).  Relative heights: a DJI photo's XMP
RelativeAltitude (barometric, above the take-off point), the heights of the photos relative to
one another (the fit profiles their common offset out: the absolute height stays the positions').
Up: the fused device orientation times camera_from_device, else the photo's own attitude (a
DJI gimbal's pitch and roll, a Mapillary accelerometer vector), else the vanishing point of its
vertical lines (:mod:`pipeline.photos.vertical`, found by the run for photos without a log),
else its EXIF orientation flag (the paper's 45 degrees; none for a photo pitched beyond
``FLAG_MAX_PITCH_DEG``).  Headings: the
photo's compass, a DJI gimbal's yaw.  :class:`PriorSources` records which were used (the
report's ``georeference.priors``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray

from fusion_core.nodes.base import nearest_node
from fusion_core.rotation import interpolate_rotations
from pipeline.errors import BadInputError, FusemapError
from pipeline.simulate.drone import dji_heading_axis_camera, dji_up_camera
from pipeline.stages.control_fit import ControlTargets
from pipeline.stages.fusion_inputs import HORIZONTAL_ACCURACY_PER_SIGMA
from pipeline.stages.georef import CameraPriors
from pipeline.stages.timesync import TimeSync, flag_up

#: the paper's sigma of an orientation flag's up vector
ORIENTATION_FLAG_SIGMA_RAD = float(np.radians(45.0))
#: a Mapillary accelerometer vector (gravity at the shot, hand-held): one sigma
PHOTO_ACCEL_SIGMA_RAD = float(np.radians(3.0))
#: the up of a photo's vertical lines (pipeline.photos.vertical): one sigma (rendered walk:
#: 0.5 degrees at the median, 2.2 at most; real streets: 2.2-2.9 degrees from the photos'
#: accelerometer vectors, whose own error is of that size)
LINES_UP_SIGMA_RAD = float(np.radians(2.0))
#: a drone gimbal's attitude (DJI XMP): one sigma of the up vector from its pitch and roll
GIMBAL_UP_SIGMA_RAD = float(np.radians(2.0))
#: ... and of its yaw: a photo's own error, and the flight's common one (a drone compass errs
#: and drifts alike for every photo of a flight: spread over the n photos so that together
#: they count once, sqrt(photo^2 + n flight^2) each)
GIMBAL_YAW_PHOTO_SIGMA_DEG = 3.0
GIMBAL_YAW_FLIGHT_SIGMA_DEG = 7.0
#: the orientation-flag prior is for photos taken roughly level: none for a photo whose
#: attitude (gimbal pitch) or accelerometer vector puts its optical axis further than this
#: from the horizon
FLAG_MAX_PITCH_DEG = 45.0
#: the lever arm phone centre -> camera, unmodelled: a floor on a fused position's sigma, m
LEVER_ARM_SIGMA_M = 0.05
#: a fused up vector's one sigma
FUSED_UP_SIGMA_RAD = float(np.radians(0.1))
#: the sigma of a prior that is not there (a NaN in the fit's arrays)
UNKNOWN_POSITION_SIGMA_M = 1e3
#: a DJI photo's RelativeAltitude (XMP, the barometer's height above the take-off point): one
#: sigma of one photo's height relative to the others' in a flight (a barometer reads 0.1-0.5 m
#: between photos minutes apart; its offset, the take-off point's height and the weather's
#: drift, is common to the flight and left to the fit)
BARO_RELATIVE_SIGMA_M = 0.3


class PositionSource(enum.StrEnum):
    """Where the cameras' position priors came from."""

    FUSED = "fused trajectory at the photo times"
    GEOTAGS = "EXIF geotags"
    CONTROL = "ground control points"
    #: the heights relative to one another (report.json's ``georeference.priors.heights``)
    RELATIVE_ALTITUDE = "DJI RelativeAltitude"


class UpSource(enum.StrEnum):
    """Where the cameras' up priors (the levelling) came from."""

    FUSED = "fused device orientation x camera_from_device"
    GIMBAL = "drone gimbal attitude (XMP)"
    ACCELEROMETER = "photo accelerometer vector (Mapillary)"
    LINES = "the photo's vertical lines (vanishing point)"
    FLAG = "EXIF orientation flag (45 degrees)"


class HeadingSource(enum.StrEnum):
    """Where the cameras' heading priors came from."""

    COMPASS = "photo compass"
    GIMBAL_YAW = "drone gimbal yaw"


@dataclass
class PriorSources:
    """How each kind of prior was chosen; :meth:`report` is report.json's
    ``georeference.priors``."""

    positions: list[PositionSource] = field(default_factory=list)
    up: list[UpSource] = field(default_factory=list)
    pitched: int = 0  # photos without an up prior: pitched beyond FLAG_MAX_PITCH_DEG
    compass_photos: int = 0
    gimbal_yaw_photos: int = 0
    relative_altitude_photos: int = 0  # photos with a relative-height prior
    absolute_altitude_photos: int = 0  # geotags without an altitude: XMP AbsoluteAltitude

    def drop(self, source: HeadingSource) -> None:
        """A heading source the fit found wrong (it is left out of the report)."""
        if source is HeadingSource.COMPASS:
            self.compass_photos = 0
        else:
            self.gimbal_yaw_photos = 0

    def report(self) -> dict[str, str]:
        up = [UpSource.FUSED.value] if UpSource.FUSED in self.up else []
        own = [s.value for s in self.up if s is not UpSource.FUSED]
        if self.pitched:
            own.append(f"none for {self.pitched} photos pitched beyond {FLAG_MAX_PITCH_DEG:.0f} "
                       "degrees (no orientation-flag prior)")
        if own:
            up.append(", ".join(sorted(own)))
        out = {"positions": "; ".join(s.value for s in self.positions), "up": "; ".join(up)}
        heads = []
        if self.compass_photos:
            heads.append(f"{HeadingSource.COMPASS.value} ({self.compass_photos} photos)")
        if self.gimbal_yaw_photos:
            heads.append(f"{HeadingSource.GIMBAL_YAW.value} (XMP, {self.gimbal_yaw_photos} "
                         "photos)")
        if heads:
            out["heading"] = "; ".join(heads)
        if self.relative_altitude_photos:
            absolute = [s.value for s in self.positions]
            if self.absolute_altitude_photos:
                absolute.append(f"XMP AbsoluteAltitude ({self.absolute_altitude_photos} photos)")
            out["heights"] = (f"{PositionSource.RELATIVE_ALTITUDE.value} (XMP, "
                              f"{self.relative_altitude_photos} photos, barometric, "
                              f"{BARO_RELATIVE_SIGMA_M:g} m): the heights relative to one "
                              f"another; their common offset from the {' + '.join(absolute)}")
        return out


@dataclass
class GeotagFixes:
    """The registered photos' geotags as fixes at their capture times on the log's clock
    (constant nodes of the fusion)."""

    t_s: list[float] = field(default_factory=list)
    lat_deg: list[float] = field(default_factory=list)
    lon_deg: list[float] = field(default_factory=list)
    h_m: list[float] = field(default_factory=list)
    accuracy_m: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, list[float]]:
        """The fusion's ``geotags`` argument (and its cache key)."""
        return {"t_s": self.t_s, "lat_deg": self.lat_deg, "lon_deg": self.lon_deg,
                "h_m": self.h_m, "accuracy_m": self.accuracy_m}


def geotag_fixes(names: list[str], by_name: dict[str, Any], t_log: NDArray[np.float64],
                 default_accuracy_m: float) -> GeotagFixes:
    """The registered photos' geotags at their capture times ``t_log`` (log clock)."""
    out = GeotagFixes()
    for name, t in zip(names, t_log, strict=True):
        m = by_name[name]
        if m.lat_deg is None or m.lon_deg is None or not np.isfinite(t):
            continue
        out.t_s.append(float(t))
        out.lat_deg.append(float(m.lat_deg))
        out.lon_deg.append(float(m.lon_deg))
        out.h_m.append(float(m.alt_m) if m.alt_m is not None else float("nan"))
        out.accuracy_m.append(float(m.gps_accuracy_m or default_accuracy_m))
    return out


#: the photos' geotags repeat the log's own fixes (the camera app and the logger read one
#: receiver) when their median distance from the fix at the same time is under this share of
#: their stated accuracy (68 % radius): two independent readings of that accuracy lie 1.1
#: times it apart at the median
SAME_RECEIVER_SHARE = 0.2
#: a log fix within this of a photo's time counts as the same time, s
SAME_TIME_S = 1.0
#: photos needed to tell
SAME_RECEIVER_MIN_PHOTOS = 3


def geotags_repeat_fixes(geotags: GeotagFixes, gnss: Any) -> dict[str, Any] | None:
    """Whether the photos' geotags are the log's GNSS fixes again, read by the camera app from
    the same receiver: then their errors are the fixes' own, and fusing both would count one
    error twice (a sigma too small by up to sqrt 2 where the photos are).  Compares each
    geotag with the log's fix nearest in time (within ``SAME_TIME_S``) horizontally.  Returns
    ``{"photos", "median_distance_m", "median_accuracy_m"}`` when they repeat, else None
    (too few photos near a fix, or independent readings)."""
    if gnss is None or not len(gnss) or not geotags.t_s:
        return None
    t = np.asarray(geotags.t_s, dtype=float)
    j = nearest_node(gnss.t_s, t)
    near = (np.abs(gnss.t_s[j] - t) <= SAME_TIME_S) & np.isfinite(gnss.lat_deg[j])
    if int(near.sum()) < SAME_RECEIVER_MIN_PHOTOS:
        return None
    lat, lon = np.asarray(geotags.lat_deg)[near], np.asarray(geotags.lon_deg)[near]
    e, n, _ = pymap3d.geodetic2enu(lat, lon, 0.0, gnss.lat_deg[j[near]], gnss.lon_deg[j[near]],
                                   0.0)
    dist = float(np.median(np.hypot(e, n)))
    acc = float(np.median(np.asarray(geotags.accuracy_m)[near]))
    if dist >= SAME_RECEIVER_SHARE * acc:
        return None
    return {"photos": int(near.sum()), "median_distance_m": round(dist, 3),
            "median_accuracy_m": round(acc, 2)}


def enu_origin(fused: Any, metas: list[Any], control: Any = None) -> dict[str, float]:
    """The ENU origin: the fusion's, else the first geotagged photo's, else the first ground
    control point's (``control``: :class:`pipeline.io.control_points.ControlPoints`)."""
    if fused is not None:
        return dict(fused.origin)
    for m in metas:
        if m.lat_deg is not None and m.lon_deg is not None:
            return {"lat_deg": float(m.lat_deg), "lon_deg": float(m.lon_deg),
                    "h_m": float(m.alt_m or 0.0)}
    for p in (control.points if control is not None else []):
        if p.has_position:
            return {"lat_deg": float(p.lat_deg), "lon_deg": float(p.lon_deg),
                    "h_m": float(p.h_m)}
    raise BadInputError("no geotagged photo, no sensor log and no ground control points: "
                        "nothing to georeference with",
                        fix="turn on location for the camera app, record a log in sensors/, "
                            "or add gcp_list.txt")


def dji_attitude(m: Any) -> bool:
    """Whether a photo's gimbal angles are DJI's (pitch 0 level, -90 nadir; the convention of
    :mod:`pipeline.simulate.drone`).  Other writers' XMP angles (Camera:Pitch ...) use their
    own conventions and are not read as priors."""
    return "dji" in (m.attitude_source or "").lower()


def gimbal_up(m: Any) -> NDArray[np.float64] | None:
    """World up in the camera frame from a DJI photo's gimbal pitch and roll, or None."""
    if not dji_attitude(m) or m.gimbal_pitch_deg is None or m.gimbal_roll_deg is None:
        return None
    return dji_up_camera(float(m.gimbal_pitch_deg), float(m.gimbal_roll_deg))


def photo_pitch_deg(m: Any, sync: TimeSync) -> float | None:
    """Elevation of a photo's optical axis above the horizon, degrees, from its own attitude:
    the gimbal pitch (DJI XMP) or the accelerometer vector (Mapillary); None when unknown.
    Drone XMP angles in another convention count as pitched (drone photos are seldom level)."""
    if m.gimbal_pitch_deg is not None:
        return float(m.gimbal_pitch_deg) if dji_attitude(m) else -90.0
    up = sync.up_from_accelerometer(m)
    if up is not None:  # up's component along the optical axis: the axis's elevation
        return float(np.degrees(np.arcsin(np.clip(up[2], -1.0, 1.0))))
    return None


def gimbal_headings(metas: list[Any]
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Heading priors from DJI gimbal yaws: azimuth (rad) of the camera-frame axis
    (0, sin pitch, cos pitch), that axis, and the sigma (the flight's common error spread
    over the photos)."""
    n = len(metas)
    az = np.full(n, np.nan)
    axis = np.full((n, 3), np.nan)
    for k, m in enumerate(metas):
        if dji_attitude(m) and m.gimbal_yaw_deg is not None and m.gimbal_pitch_deg is not None:
            az[k] = np.radians(float(m.gimbal_yaw_deg))
            axis[k] = dji_heading_axis_camera(float(m.gimbal_pitch_deg))
    have = int(np.isfinite(az).sum())
    sig = np.sqrt(GIMBAL_YAW_PHOTO_SIGMA_DEG**2 + have * GIMBAL_YAW_FLIGHT_SIGMA_DEG**2)
    return az, np.where(np.isfinite(az), np.radians(sig), np.nan), axis


def relative_heights(metas: list[Any]
                     ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
    """The photos' heights relative to one another from DJI's RelativeAltitude (XMP), m, NaN
    where a photo has none, and their one sigma (``BARO_RELATIVE_SIGMA_M``); (None, None) when
    fewer than two photos have one.  Their common offset (the take-off point's height) is not
    known from them: the fit profiles it out."""
    rel = np.array([np.nan if m.relative_altitude_m is None else float(m.relative_altitude_m)
                    for m in metas], dtype=float).reshape(len(metas))
    if np.isfinite(rel).sum() < 2:
        return None, None
    return rel, np.where(np.isfinite(rel), BARO_RELATIVE_SIGMA_M, np.nan)


def track_information_share(fused: Any, t_log: NDArray[np.float64],
                            sigma_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """The share of its information that each of the fused track's positions at ``t_log``
    (sigma ``sigma_m``, (n, 3)) holds on its own, per axis.

    A fused position averages the GNSS fixes around it: with fixes of sigma s_f its sigma
    s_t means it pools (s_f / s_t)^2 of them, so positions closer in time than that window
    share their errors.  Over the photos' span the m accepted fixes then give
    n_eff = 1 + sum_j (s_t / s_f,j)^2 independent positions, and each of the n photos'
    priors holds min(1, n_eff / n) of its nominal information.  (The inertial engine's
    variance factor, which widened the fixes, is applied to s_f; with no fixes known each
    prior counts whole.)"""
    n = t_log.size
    ft = np.asarray(getattr(fused, "fix_t_unix_s", np.zeros(0)), dtype=float)
    fs = np.asarray(getattr(fused, "fix_sigma_m", np.zeros((0, 3))), dtype=float)
    if n < 2 or ft.size == 0 or fs.shape != (ft.size, 3):
        return np.ones((n, 3))
    rej = np.asarray(getattr(fused, "fix_rejected", np.zeros(ft.size, dtype=bool)), dtype=bool)
    scale = np.asarray(fused.report.get("gnss_sigma_scale") or [1.0, 1.0, 1.0], dtype=float)
    keep = (~rej if rej.shape == ft.shape else np.ones(ft.size, dtype=bool)) \
        & (ft >= t_log.min()) & (ft <= t_log.max()) & np.all(np.isfinite(fs), axis=1)
    s_fix = fs[keep] * scale[None, :]
    s_track = np.median(sigma_m, axis=0)
    n_eff = 1.0 + np.sum((s_track[None, :] / s_fix) ** 2, axis=0)  # no fixes: 1 position
    return np.broadcast_to(np.minimum(1.0, n_eff / n), (n, 3)).copy()


def _fused_priors(fused: Any, sync: TimeSync, photo_t: NDArray[np.float64],
                  pos: NDArray[np.float64], sig: NDArray[np.float64], up: NDArray[np.float64],
                  up_sig: NDArray[np.float64], share: NDArray[np.float64],
                  sources: PriorSources) -> NDArray[np.float64]:
    """Fill the photos inside the fused track's span from it (and their information
    ``share``); the position sigmas back."""
    if fused is None or sync.time_offset_s is None:
        return sig
    t_log = photo_t - sync.time_offset_s
    inside = np.isfinite(t_log) & (t_log >= fused.t_unix_s[0]) & (t_log <= fused.t_unix_s[-1])
    if inside.sum() < 2:
        return sig
    tl = t_log[inside]
    for ax in range(3):
        pos[inside, ax] = np.interp(tl, fused.t_unix_s, fused.enu_m[:, ax])
        sig[inside, ax] = np.interp(tl, fused.t_unix_s, fused.sigma_enu_m[:, ax])
    share[inside] = track_information_share(fused, tl, sig[inside])
    sig = np.maximum(sig, LEVER_ARM_SIGMA_M)
    Rwd = interpolate_rotations(fused.t_unix_s, fused.world_from_device, tl)
    up_dev = Rwd[:, 2, :]  # R^T e_z
    up[inside] = up_dev @ np.asarray(sync.camera_from_device, dtype=float).T
    up_sig[inside] = FUSED_UP_SIGMA_RAD
    sources.positions.append(PositionSource.FUSED)
    sources.up.append(UpSource.FUSED)
    return sig


def needs_lines(m: Any, sync: TimeSync) -> bool:
    """Whether a photo's own up would come from its orientation flag (no gimbal attitude, no
    accelerometer vector): then its vertical lines are worth reading."""
    return gimbal_up(m) is None and sync.up_from_accelerometer(m) is None


def _own_up(m: Any, sync: TimeSync, lines: NDArray[np.float64] | None = None
            ) -> tuple[NDArray[np.float64] | None, float, UpSource | None]:
    """A photo's up prior from its own metadata, else from its vertical lines (``lines``):
    (up, sigma, source); (None, nan, None) for a photo pitched beyond FLAG_MAX_PITCH_DEG."""
    gimbal = gimbal_up(m)
    if gimbal is not None:
        return gimbal, GIMBAL_UP_SIGMA_RAD, UpSource.GIMBAL
    up = sync.up_from_accelerometer(m)
    if up is not None:
        return up, PHOTO_ACCEL_SIGMA_RAD, UpSource.ACCELEROMETER
    if lines is not None:
        return np.asarray(lines, dtype=float), LINES_UP_SIGMA_RAD, UpSource.LINES
    pitch = photo_pitch_deg(m, sync)
    if pitch is not None and abs(pitch) > FLAG_MAX_PITCH_DEG:
        return None, float("nan"), None  # not taken level: the flag says nothing of its up
    return np.asarray(flag_up(m)), ORIENTATION_FLAG_SIGMA_RAD, UpSource.FLAG


def camera_priors(names: list[str], by_name: dict[str, Any], fused: Any, sync: TimeSync,
                  origin: dict[str, float], photo_t: NDArray[np.float64], *,
                  default_geotag_accuracy_m: float, compass_default_sigma_deg: float,
                  control: ControlTargets | None = None,
                  lines_up: dict[str, NDArray[np.float64]] | None = None
                  ) -> tuple[CameraPriors, PriorSources]:
    """Each registered camera's priors (see the module docstring) and how they were chosen;
    ``control`` (triangulated ground control points) joins the sources; ``lines_up`` holds
    the up of photos' vertical lines (camera axes, by name), for photos without their own.  Raises
    FusemapError when no camera has a position prior and no three control points off a line
    stand in for them."""
    n = len(names)
    pos = np.full((n, 3), np.nan)
    sig = np.full((n, 3), np.nan)
    up = np.full((n, 3), np.nan)
    up_sig = np.full(n, np.nan)
    sources = PriorSources()
    share = np.ones((n, 3))
    sig = _fused_priors(fused, sync, photo_t, pos, sig, up, up_sig, share, sources)
    missing = ~np.all(np.isfinite(pos), axis=1)
    assumed = tagged = 0  # geotags without an accuracy tag, of all geotags
    for i in np.nonzero(missing)[0]:
        m = by_name[names[i]]
        if m.lat_deg is None or m.lon_deg is None:
            continue
        alt = m.alt_m
        if alt is None and m.absolute_altitude_m is not None:  # a DJI photo's XMP
            alt = m.absolute_altitude_m
            sources.absolute_altitude_photos += 1
        e, nn, u = pymap3d.geodetic2enu(m.lat_deg, m.lon_deg, alt or origin["h_m"],
                                        origin["lat_deg"], origin["lon_deg"], origin["h_m"])
        acc = m.gps_accuracy_m or default_geotag_accuracy_m
        assumed += m.gps_accuracy_m is None
        tagged += 1
        pos[i] = (e, nn, u)
        sh = acc / HORIZONTAL_ACCURACY_PER_SIGMA
        sig[i] = (sh, sh, 1.5 * acc if alt is not None else UNKNOWN_POSITION_SIGMA_M)
    if missing.any() and tagged:
        sources.positions.append(PositionSource.GEOTAGS)
    own: set[UpSource] = set()
    for i in np.nonzero(~np.all(np.isfinite(up), axis=1))[0]:
        vec, s, src = _own_up(by_name[names[i]], sync, (lines_up or {}).get(names[i]))
        if src is None:
            sources.pitched += 1
            continue
        up[i], up_sig[i] = vec, s
        own.add(src)
    sources.up += sorted(own)
    if control is not None and len(control.ids):
        sources.positions.append(PositionSource.CONTROL)
    if np.all(~np.isfinite(pos[:, 0])) and (control is None or not control.spans_plane):
        no_pos = "no camera has a position prior (no geotags, no log at the photo times)"
        if control is not None and len(control.ids) >= 3:
            raise BadInputError(f"{no_pos} and the {len(control.ids)} control points used lie "
                                "on a line: they cannot fix the rotation about it",
                                path=control.file, fix="add a control point off that line, "
                                "mark it in two photos or more, or record a log")
        raise FusemapError(f"{no_pos} and there are fewer than three ground control points: "
                           "cannot georeference; add gcp_list.txt to the project (see fusemap "
                           "run --help) or record a log")
    compass = np.full(n, np.nan)
    compass_sig = np.full(n, np.nan)
    for k, name in enumerate(names):
        m = by_name[name]
        if m.compass_deg is not None:
            compass[k] = np.radians(m.compass_deg)
            acc = m.compass_accuracy_deg or compass_default_sigma_deg
            if "magnetic" in m.compass_source.lower():
                acc = max(acc, compass_default_sigma_deg)  # no declination applied
            compass_sig[k] = np.radians(max(acc, 1.0))
    heading, heading_sig, heading_axis = gimbal_headings([by_name[k] for k in names])
    sources.compass_photos = int(np.isfinite(compass).sum())
    sources.gimbal_yaw_photos = int(np.isfinite(heading).sum())
    rel, rel_sig = relative_heights([by_name[k] for k in names])
    sources.relative_altitude_photos = int(np.isfinite(rel).sum()) if rel is not None else 0
    cam = CameraPriors(pos, np.where(np.isfinite(sig), sig, UNKNOWN_POSITION_SIGMA_M), up,
                       np.where(np.isfinite(up_sig), up_sig, np.pi), compass,
                       compass_sig, heading_rad=heading, heading_sigma_rad=heading_sig,
                       heading_axis_cam=heading_axis, rel_height_m=rel,
                       rel_height_sigma_m=rel_sig,
                       pos_info_share=share if np.any(share < 1.0) else None,
                       pos_sigma_assumed=bool(missing.all() and 0 < assumed == tagged))
    return cam, sources
