"""`PhotoMeta`, what `read_photo_meta` (:mod:`pipeline.photos.exif`) makes of a photo, and its
notes: the warnings that name every fallback taken and every broken tag ignored, and
`summarize_notes`, which turns a folder's notes into one line per kind.

Conventions (every field is ``None`` when the photo does not say):

- ``width``/``height`` are the stored pixel grid (JPEG SOF / PNG IHDR / TIFF ImageWidth), before
  the EXIF ``orientation`` rotation is applied.
- ``lat_deg``/``lon_deg`` are WGS84 degrees, south and west negative; ``alt_m`` is metres as the
  phone wrote it (EXIF says "above sea level"; phones differ on geoid vs ellipsoid).
- ``time_unix_s`` is UTC seconds since 1970; ``time_source`` says where it came from and which
  time zone was applied.
- ``compass_deg`` is clockwise from north, ``compass_source`` says true or magnetic.
- ``accel_device_g`` is the Mapillary app's gravity vector in g, device frame.
- ``gimbal_*_deg``/``flight_*_deg`` are the camera's and the airframe's attitude as the drone
  writes them in XMP, degrees, unconverted: DJI (``drone-dji:GimbalPitchDegree`` ...) has pitch 0
  level and -90 nadir, yaw clockwise from north; Pix4D/Sentera ``Camera:Yaw/Pitch/Roll`` go to
  ``gimbal_*_deg`` in their writer's own convention. ``attitude_source`` says which
  (``"drone-dji XMP"``, ``"Camera XMP"``). ``relative_altitude_m`` is DJI's height above the
  take-off point, ``absolute_altitude_m`` its altitude (barometric/GNSS, m).
- HEIC/HEIF (iPhones since iOS 11) is read through pillow-heif: ``width``/``height`` are the
  pixel grid before the HEIF's rotation/mirroring (as for a JPEG, the grid the sensor wrote) and
  ``orientation`` the EXIF flag that turns it upright, so a HEIC and the JPEG of the same shot
  give the same `PhotoMeta`. pycolmap cannot read HEIC: `heif_to_jpeg` writes the JPEG copy SfM
  reads (that grid, with the EXIF and its Orientation).

Notes (``PhotoMeta.warnings``) are per photo; `summarize_notes` turns a folder's notes into one
line per kind, with a count and the first file, for the terminal and the run report.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

__all__ = ["FIX_DAMAGED", "FIX_NOT_IMAGE", "MAX_NOTE_VARIANTS", "Notes", "PhotoMeta",
           "summarize_notes"]

logger = logging.getLogger(__name__)
logger.addHandler(logging.NullHandler())

#: a kind of note with more distinct texts than this is summarised as one line (1: every
#: kind is one line, whatever its values: three photos' compasses were three lines)
MAX_NOTE_VARIANTS = 1
#: the fixes `BadInputError` suggests for a file that is not a photo, and for a damaged one
FIX_NOT_IMAGE = "remove it from the images folder, or re-export it from the phone as JPEG"
FIX_DAMAGED = "re-export or re-copy the photo from the phone, or remove it from the images folder"


@dataclass(slots=True)
class PhotoMeta:
    """Metadata of one photo; every field is ``None`` (or ``""``) when the photo does not say."""

    path: str
    width: int | None = None  # stored pixel grid, px (before the orientation rotation)
    height: int | None = None
    make: str | None = None
    model: str | None = None
    orientation: int | None = None  # EXIF Orientation 1..8
    focal_length_mm: float | None = None
    focal_length_35mm: float | None = None  # 35 mm equivalent focal length, mm
    focal_px: float | None = None  # focal length in pixels of the stored grid
    lat_deg: float | None = None  # WGS84, south negative
    lon_deg: float | None = None  # WGS84, west negative
    alt_m: float | None = None  # as written by the phone ("above sea level"), below negative
    gps_accuracy_m: float | None = None  # horizontal 1-sigma-ish accuracy, m
    gps_accuracy_source: str = "none"  # GPSHPositioningError | MAPGPSAccuracyMeters | GPSDOP
    time_unix_s: float | None = None  # capture time, UTC seconds since 1970
    time_source: str = "none"  # e.g. "DateTimeOriginal+OffsetTimeOriginal"
    compass_deg: float | None = None  # heading, deg clockwise from north, [0, 360)
    compass_accuracy_deg: float | None = None
    compass_source: str = "none"  # e.g. "GPSImgDirection (true)", "MAPCompassHeading.TrueHeading"
    accel_device_g: tuple[float, float, float] | None = None  # gravity, g, device frame
    # attitude from XMP, degrees as written (DJI: pitch -90 = nadir, yaw clockwise from north)
    gimbal_pitch_deg: float | None = None
    gimbal_yaw_deg: float | None = None
    gimbal_roll_deg: float | None = None
    flight_pitch_deg: float | None = None
    flight_yaw_deg: float | None = None
    flight_roll_deg: float | None = None
    relative_altitude_m: float | None = None  # DJI: above the take-off point
    absolute_altitude_m: float | None = None  # DJI: the aircraft's altitude
    attitude_source: str = "none"  # "drone-dji XMP", "Camera XMP"
    file_format: str = ""  # "jpeg", "png", "tiff", "heif" (from the content)
    warnings: list[str] = field(default_factory=list)
    #: notes that are no warning: a value read from where the format puts it when a tag is
    #: absent (EXIF's own default, the photo's Mapillary fields), with nothing lost
    info: list[str] = field(default_factory=list)
    #: the warnings about the camera clock's zone (also in ``warnings``): they matter only where
    #: the photo times meet a sensor log (:func:`pipeline.stages.photo_set.read_photos` makes
    #: them info notes in a photos-only project)
    clock: list[str] = field(default_factory=list)


class Notes:
    """Collects a photo's warnings (fallbacks taken, broken tags ignored), each logged at DEBUG:
    a folder's notes reach the terminal and the run report once per kind, through
    `summarize_notes`, not once per photo.  ``info`` notes are kept with the photo's notes in
    report.json but are no warning."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.items: list[str] = []
        self.info_items: list[str] = []
        self.clock_items: list[str] = []

    def info(self, message: str) -> None:
        self.info_items.append(message)
        logger.debug("%s: %s", self.path, message)

    def fallback(self, message: str) -> None:
        self.items.append(message)
        logger.debug("%s: %s", self.path, message)

    def broken(self, message: str) -> None:
        self.items.append(message)
        logger.debug("%s: broken: %s", self.path, message)

    def clock(self, message: str) -> None:
        """A warning about the camera clock's zone (see ``PhotoMeta.clock``)."""
        self.items.append(message)
        self.clock_items.append(message)
        logger.debug("%s: clock: %s", self.path, message)


# ----------------------------------------------------------------------------- notes


_NOTE_VALUE = re.compile(r"b?'[^']*'|\"[^\"]*\"|[-+]?\d+(?:[.:x]\d+)*(?:e[-+]?\d+)?")


def _note_kind(note: str) -> str:
    """A note with its values (numbers, quoted text) masked: notes of one kind share it."""
    return _NOTE_VALUE.sub("#", note)


def summarize_notes(notes_by_file: Mapping[str, Sequence[str]]) -> list[str]:
    """One line per kind of note over a folder of photos, in the order they first appear.

    ``notes_by_file`` maps a file name to its `PhotoMeta.warnings` (in the folder's order). A note
    that only one photo has is ``"IMG_0007.jpg: <note>"``; one that several have is
    ``"23 photos: <note> (first: IMG_0001.jpg)"``. Notes of one kind whose values differ (UTC
    offsets, sizes) get a line per distinct text while there are at most `MAX_NOTE_VARIANTS` of
    them, else one line for the kind, naming the first photo's values.
    """
    kinds: dict[str, dict[str, list[str]]] = {}
    for name, notes in notes_by_file.items():
        for note in dict.fromkeys(notes):  # a photo counts once per note
            kinds.setdefault(_note_kind(note), {}).setdefault(note, []).append(name)

    def line(text: str, files: list[str], varied: bool = False) -> str:
        if len(files) == 1:
            return f"{files[0]}: {text}"
        more = "; the values differ from photo to photo: each photo's notes are under " \
               "photos.notes in report.json" if varied else ""
        return f"{len(files)} photos: {text} (first: {files[0]}{more})"

    out: list[str] = []
    for texts in kinds.values():
        if len(texts) <= MAX_NOTE_VARIANTS:
            out.extend(line(text, files) for text, files in texts.items())
        else:
            files = list(dict.fromkeys(f for fs in texts.values() for f in fs))
            order = {name: i for i, name in enumerate(notes_by_file)}
            files.sort(key=order.__getitem__)
            first = next(t for t, fs in texts.items() if files[0] in fs)
            out.append(line(first, files, varied=True))
    return out
