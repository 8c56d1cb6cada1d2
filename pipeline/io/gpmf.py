"""GoPro GPMF telemetry inside an MP4: a reader written from GoPro's public GPMF description.

Format "gopro-gpmf".  Sources: the KLV format as GoPro's gpmf-parser README describes it (no
code of it is used) and the real file ``max-heromode.mp4`` (GoPro MAX, firmware
H19.03.01.30.00) with an independent decoding of it, ``reference_decoding/*.csv``, as a
cross-check.  The MP4 boxes and GPMF items are parsed in `pipeline.io.gpmf_parse`, joined into
timed streams in `pipeline.io.gpmf_telemetry` (their docstrings: container, GPMF, time); this
module turns those streams into a SensorLog and is the GoPro API (`read_telemetry`, `is_mp4`,
... are importable from here).

Frames, verified on the MAX file.  ``ORIN`` names the camera axis of each stored channel,
lower case = negated ("XzY": channel 0 = X, 1 = -Z, 2 = Y; consistent with the file's ``ORIO``
"ZXY" and ``MTRX`` [[0,-1,0],[1,0,0],[0,0,1]], output = MTRX x input).  GoPro's camera axes are
then X = left, Y = back (toward the viewer), Z = up, as the evidence shows:

* at rest the stored ACCL reads (0.8, -9.9, 1.3) m/s^2, so channel 1 (= -Z) points down and the
  accelerometer gives the specific force (+g up), like a phone's;
* in the walk's final right turn (the video pans right: image content moves left) GYRO channel
  1 reads +1.6 rad/s: a right-hand rotation about down, i.e. channel 1 = down, consistent with
  the accelerometer; the stabilised image's rotation between frames 304 and 314 (homography,
  camera axes right/down/forward) is (-0.08, +0.19, +0.06) rad and CORI x IORI (the camera's
  rotation composed with the stabiliser's; the video is HyperSmooth-stabilised) over the same
  frames, mapped to those axes by the channel mapping found here, is (-0.18, +0.28, +0.08):
  every axis agrees in sign (channel 0 = left, channel 2 = back; the sizes differ as the wide
  lens was modelled as a pinhole);
* the camera looks slightly down in the video (the sidewalk's vanishing point is ~55 px above
  the image centre) and the specific force has +1.3 m/s^2 on channel 2 (= back): tilted lens
  down, the up vector leans toward the back, as it must.

fusemap's device frame is Android's, the camera held like a phone in portrait with its lens
looking away from the viewer: x = right = -X, y = up = Z, z = toward the viewer = Y
(``DEVICE_FROM_CAMERA``, a proper rotation).  On the MAX that makes device = (-c0, -c1, +c2)
of the stored ACCL/GYRO channels, and the walk's first second reads (-0.55, 9.62, 1.37) m/s^2:
gravity along device +y, 9 deg off it toward +z from the downward look.  GRAV (a unit vector
toward up, like Android's gravity sensor) and CORI are stored in the axis order X, Z, Y (found
on the MAX: GRAV = (c0, -c1, c2) / |a| of the stored ACCL channels' 1 s means within 0.5-3.5
deg; CORI's rates = (g0, -g1, g2) of the GYRO channels): device = (-g0, g1, g2).  The GRAV
mapping is checked against the accelerometer on every file; a camera that disagrees gets no
gravity stream.
Without ORIN (HERO5-7) the axis order documented by GoPro is assumed (HERO5 "ZXY", HERO6/7
"YxZ") and noted in the metadata.

Orientation.  CORI is the camera's orientation relative to its own pose at the start of the
capture (the first sample is ~identity), integrated from the gyroscope: its world frame is
neither levelled nor north-referenced, so it is not the ``world_from_device`` (ENU / magnetic
north) that ``SensorLog.orientation_wxyz`` means and that the fusion turns into compass
headings.  It is left None there; `read_telemetry` returns CORI (and IORI, the stabiliser's
rotation of the image) as stored, and `cori_world0_from_device` converts CORI to quaternions of
world0_from_device in fusemap's device frame, world0 = the device frame at the capture's start:
(w, x, y, z) -> (w, -x, y, z), the one of the 96 signed-permutation / conjugate readings that
matches the gyroscope integrated here (within 1.2 deg over the walk's 19 deg of rotation; the
next best is 12 deg off).

Height.  GoPro's GPMF documentation gives GPS5's altitude as WGS 84; older cameras are said to
have written heights above mean sea level, which the file itself does not tell.  The MAX file
reads -23 m in Carlsbad (CA), ~1-2 km from the coast, where the geoid lies ~35 m below the
ellipsoid: as an MSL height that would be 23 m below sea level on dry land, as an ellipsoidal
one it is ~12 m above sea level, plausible there.  So GPS5 altitude is taken as WGS84
ellipsoidal height (noted in the metadata; an MSL camera would be off by the geoid height,
-35..+65 m worldwide); a 2D fix (GPSF 2) has no valid altitude and gets NaN.

Accuracy.  GPSP is a DOP x 100; the horizontal accuracy is DOP x 5 m (the UERE-like factor the
NMEA and GPX readers use, `model.HDOP_TO_ACCURACY_M`; 3-5 m is usual for a consumer receiver),
the vertical accuracy unknown (NaN).  Fixes with GPSF < 2 (no lock) are skipped and counted.

Magnetometer.  MAGN is used only when its median |B| is within the Earth's field (15..100 uT).
The MAX's MAGN has 4 channels (the 4th undocumented, ~6840, dropped), no ORIN and a median
|B| of ~520 uT, ten times the Earth's ~46 uT there; during the final ~25 deg turn it changes by
~13 uT, about what the Earth's ~24 uT horizontal field turning by that much gives: a real field
under a ~500 uT hard-iron offset.  Uncalibrated, it would give wrong compass headings, so the
SensorLog has no magnetometer (`read_telemetry` still has MAGN).

Robustness.  An MP4 without ``moov`` (a recording not finalised), with damaged sample tables or
without a gpmd track, and a file whose payloads are all unreadable, raise a one-line
`BadInputError` naming the file and the fix; a single corrupt payload or one past the end of a
cut file is skipped and counted in ``SensorLog.rejected``; unknown keys are skipped.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io.files import Probe, Source
from pipeline.io.gpmf_parse import camera_from_stored, gpmf_error, has_gpmf_track, is_mp4
from pipeline.io.gpmf_telemetry import GpmfStream, GpmfTelemetry, read_telemetry
from pipeline.io.model import G0_M_S2, HDOP_TO_ACCURACY_M, GnssFixes, SensorLog, Vector3Stream
from pipeline.io.screening import Rejects, check_gravity, finish, fixes, vector

__all__ = [
    "DEVICE_FROM_CAMERA",
    "NAME",
    "OWNS",
    "GpmfStream",
    "GpmfTelemetry",
    "camera_from_stored",
    "cori_world0_from_device",
    "has_gpmf_track",
    "is_mp4",
    "read",
    "read_gpmf_log",
    "read_telemetry",
    "sniff",
]

logger = logging.getLogger(__name__)

NAME = "gopro-gpmf"
#: a single-file format: no files belong to it by name
OWNS: frozenset[str] = frozenset()
#: fusemap device axes (rows: x right, y up, z toward the viewer) in GoPro camera axes (X left,
#: Y back, Z up): x = -X, y = Z, z = Y
DEVICE_FROM_CAMERA = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
#: axis order of GRAV and CORI in camera axes (found on the GoPro MAX, see the module docstring)
GRAV_CORI_ORDER = "XZY"
#: stored axis order (ORIN) documented by GoPro for cameras that do not write ORIN
DOCUMENTED_ORIN = (("hero5", "ZXY"), ("hero6", "YxZ"), ("hero7", "YxZ"))
#: the Earth's field is 22-67 uT everywhere; a MAGN whose median |B| is outside this is raw
EARTH_FIELD_UT = (15.0, 100.0)
#: the GRAV stream must agree with the accelerometer's mean direction within this angle (deg)
GRAV_CHECK_DEG = 15.0


def sniff(probe: Probe) -> bool:
    """A file on disk that starts like an MP4 (read by seeks, never loaded whole)."""
    return probe.path is not None and is_mp4(probe.path)


def read(source: Source) -> SensorLog:
    """The telemetry of the MP4 `source.path`: `read_gpmf_log`."""
    if source.path is None:
        raise ValueError("a GoPro source needs a path")
    return read_gpmf_log(source.path, source.label)


def _orin_for(stream: GpmfStream, device: str, notes: dict[str, str]) -> str:
    if stream.orin:
        return stream.orin
    low = device.lower().replace(" ", "")
    for name, orin in DOCUMENTED_ORIN:
        if name in low:
            notes[f"gpmf {stream.key} axes"] = (f"no ORIN: GoPro's documented order {orin} for"
                                                f" {device} assumed")
            return orin
    notes[f"gpmf {stream.key} axes"] = f"no ORIN and unknown camera {device!r}: ZXY assumed"
    logger.warning("%s: %s has no ORIN and the camera %r is not known: axis order ZXY assumed",
                   stream.key, stream.key, device)
    return "ZXY"


def _to_device(values: NDArray[np.float64], order: str) -> NDArray[np.float64]:
    return values[:, :3] @ (DEVICE_FROM_CAMERA @ camera_from_stored(order)).T


def cori_world0_from_device(tel: GpmfTelemetry
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """CORI as (UTC or clock seconds, (n, 4) unit quaternions w, x, y, z of world0_from_device):
    device = fusemap's frame, world0 = the device frame at the start of the capture (not
    levelled, no north).  None if the file has no CORI."""
    c = tel.streams.get("CORI")
    if c is None or len(c) == 0 or c.values.shape[1] != 4:
        return None
    q = c.values * np.array([1.0, -1.0, 1.0, 1.0])
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return tel.to_utc(c.t_s), q



def read_gpmf_log(path: str | Path, label: str | None = None) -> SensorLog:
    """A GoPro MP4's telemetry as a SensorLog (format "gopro-gpmf"), in fusemap's device
    frame and SI units; see the module docstring for frames, datum, accuracy and time.

    Raises
    ------
    BadInputError : the file cannot be used; the message names the file and the fix
    """
    label = str(path) if label is None else label
    tel = read_telemetry(path, label)
    rej = Rejects()
    rej.counts.update(tel.rejected)
    meta: dict[str, str] = {"device": tel.device or "GoPro", "platform": "gopro"}
    if tel.firmware:
        meta["gopro firmware"] = tel.firmware
    meta.update(tel.notes)
    utc = tel.utc_offset_s is not None
    st = tel.streams

    def vec(key: str, name: str, order: str | None = None, factor: float = 1.0,
            optional: bool = False) -> Vector3Stream | None:
        """A stream in the device frame; an optional one (GRAV, MAGN) without a valid row is
        left out with a note, a main one (ACCL, GYRO) fails the file as in the other readers."""
        s = st.get(key)
        if s is None or len(s) == 0:
            return None
        if s.values.shape[1] < 3:
            rej.add(f"{label} [{key}]", "fewer than 3 columns, stream skipped", len(s))
            return None
        o = order if order is not None else _orin_for(s, tel.device, meta)
        xyz = _to_device(s.values, o) * factor
        try:
            return vector(f"{label} [{key}]", name, tel.to_utc(s.t_s), xyz, rej, utc)
        except BadInputError as e:
            if not optional:
                raise
            meta[f"gpmf {key}"] = f"not used: {e.message}"
            logger.warning("%s", e)
            return None

    accel = vec("ACCL", "accelerometer")
    if accel is not None:
        check_gravity(accel, "check that the file is a GoPro recording with ACCL telemetry")
        meta["gpmf ACCL axes"] = (f"ORIN {st['ACCL'].orin or '-'} -> device (x right, y up, z"
                                  " toward the viewer) = (-X, Z, Y)")
    gyro = vec("GYRO", "gyroscope")
    gravity = vec("GRAV", "gravity", GRAV_CORI_ORDER, G0_M_S2, optional=True)
    if gravity is not None and accel is not None:
        gravity = _checked_gravity(gravity, accel, meta)
    mag = None
    if "MAGN" in st and len(st["MAGN"]):
        m = st["MAGN"]
        med = float(np.median(np.linalg.norm(m.values[:, :3], axis=1)))
        if not EARTH_FIELD_UT[0] <= med <= EARTH_FIELD_UT[1]:
            meta["gpmf MAGN"] = (f"not used: median |B| {med:.0f} uT is not the Earth's field"
                                 f" ({EARTH_FIELD_UT[0]:.0f}-{EARTH_FIELD_UT[1]:.0f} uT):"
                                 " uncalibrated (hard-iron offset)")
            logger.info("%s: MAGN not used (median |B| %.0f uT: uncalibrated)", label, med)
        elif not m.orin:
            meta["gpmf MAGN"] = "not used: no ORIN, the magnetometer's axis order is unknown"
        else:
            mag = vec("MAGN", "magnetometer", optional=True)
    gnss = _gnss(tel, label, rej, utc, meta)
    if "CORI" in st:
        meta["gpmf CORI"] = ("not used as orientation: relative to the camera's pose at the"
                             " start of the capture, not to east-north-up")
    if accel is None and gyro is None and gnss is None:
        raise gpmf_error(label, "the GoPro telemetry has no ACCL, GYRO or GPS stream")
    log = SensorLog(NAME, accel, gyro, mag, gravity, gnss, metadata=meta, time_is_utc=utc,
                    source=label)
    return finish(log, rej)


def _checked_gravity(gravity: Vector3Stream, accel: Vector3Stream, meta: dict[str, str]
                     ) -> Vector3Stream | None:
    """The GRAV stream if its direction agrees with the accelerometer's (averaged at the
    GRAV sample times over +-0.5 s), else None with a note."""
    t = accel.t_s
    cs = np.vstack([np.zeros((1, 3)), np.cumsum(accel.xyz, axis=0)])
    lo = np.searchsorted(t, gravity.t_s - 0.5)
    hi = np.searchsorted(t, gravity.t_s + 0.5)
    ok = hi > lo
    if not ok.any():
        return gravity
    mean_a = (cs[hi[ok]] - cs[lo[ok]]) / (hi[ok] - lo[ok])[:, None]
    g = gravity.xyz[ok]
    cosang = np.sum(mean_a * g, axis=1) / (np.linalg.norm(mean_a, axis=1)
                                            * np.linalg.norm(g, axis=1))
    with np.errstate(invalid="ignore"):
        ang = float(np.degrees(np.arccos(np.clip(np.nanmedian(cosang), -1.0, 1.0))))
    if not ang <= GRAV_CHECK_DEG:  # NaN too
        meta["gpmf GRAV"] = (f"not used: {ang:.0f} deg from the accelerometer's direction"
                             " (this camera's GRAV axis order is not the MAX's)")
        logger.warning("%s: GRAV disagrees with ACCL by %.0f deg; not used", gravity.source, ang)
        return None
    meta["gpmf GRAV"] = f"median angle to the accelerometer's 1 s mean {ang:.1f} deg"
    return gravity


def _gnss(tel: GpmfTelemetry, label: str, rej: Rejects, utc: bool, meta: dict[str, str]
          ) -> GnssFixes | None:
    """GPS9 if present, else GPS5; fixes with GPSF < 2 are counted and skipped."""
    g9, g5 = tel.streams.get("GPS9"), tel.streams.get("GPS5")
    if g9 is not None and g9.values.shape[1] >= 9 and len(g9):
        v = g9.values
        fix, dop = v[:, 8], v[:, 7]
        src, s = "GPS9", g9
    elif g5 is not None and g5.values.shape[1] >= 5 and len(g5):
        v = g5.values
        fix = g5.per_sample.get("GPSF", np.full(len(g5), np.nan))
        dop = g5.per_sample.get("GPSP", np.full(len(g5), np.nan)) / 100.0
        src, s = "GPS5", g5
    else:
        return None
    lab = f"{label} [{src}]"
    # a camera that writes no GPSF: every sample is taken as a fix (screened as usual below)
    fix = np.where(np.isfinite(fix), fix, 3.0)
    no_lock = fix < 2
    h = np.where(fix >= 3, v[:, 2], np.nan)  # a 2D fix has no valid altitude
    with np.errstate(invalid="ignore", over="ignore"):
        hacc = np.where(np.isfinite(dop) & (dop > 0), dop * HDOP_TO_ACCURACY_M, np.nan)
    meta["gnss height"] = (f"{src} altitude taken as WGS84 ellipsoidal height (GoPro's datum;"
                           " NaN for 2D fixes)")
    meta["gnss accuracy"] = f"horizontal = GPSP DOP x {HDOP_TO_ACCURACY_M:g} m; vertical unknown"
    if no_lock.all():
        rej.add(lab, "GPSF < 2 (no GPS lock)", int(no_lock.sum()))
        meta["gnss"] = f"no {src} fix with GPSF >= 2 (no GPS lock)"
        return None
    nan = np.full(len(s), np.nan)
    return fixes(lab, tel.to_utc(s.t_s), v[:, 0], v[:, 1], h, hacc, nan, v[:, 3], nan, rej,
                 utc, checks=[(no_lock, "GPSF < 2 (no GPS lock)")])
