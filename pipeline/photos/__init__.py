"""Photos: their metadata (EXIF, XMP, Mapillary JSON; JPEG, PNG, TIFF, HEIC) read tolerantly into
a `PhotoMeta`, the folder's photos listed, JPEGs with EXIF written (the simulators' photos, the
JPEG copies of HEIC photos SfM reads), and the SfM focal length checked against the EXIF.

- :mod:`~pipeline.photos.exif`: `read_photo_meta` (geotag, compass, gravity, orientation, focal);
- :mod:`~pipeline.photos.timestamps`: the capture time and the camera clock's zone;
- :mod:`~pipeline.photos.xmp`: the drone attitude (DJI ``drone-dji:``, Pix4D ``Camera:``);
- :mod:`~pipeline.photos.heic`: HEIC/HEIF through pillow-heif;
- :mod:`~pipeline.photos.tags`: the EXIF TIFF structure checked, tag values converted;
- :mod:`~pipeline.photos.files`: file kinds by content, `list_photos`, the JPEG/PNG segments;
- :mod:`~pipeline.photos.meta`: `PhotoMeta` (its conventions), its notes, `summarize_notes`;
- :mod:`~pipeline.photos.write`: `write_photo_exif`, `heif_to_jpeg`;
- :mod:`~pipeline.photos.cameras`: the sensor-width table;
- :mod:`~pipeline.photos.intrinsics`: the focal-length prior and `check_focal`.
"""

from pipeline.photos.cameras import SENSOR_WIDTH_MM, sensor_width_mm
from pipeline.photos.exif import read_photo_meta
from pipeline.photos.files import list_photos
from pipeline.photos.heic import is_heif
from pipeline.photos.intrinsics import FocalPrior, check_focal, focal_prior
from pipeline.photos.meta import PhotoMeta, summarize_notes
from pipeline.photos.timestamps import parse_timezone
from pipeline.photos.write import (
    HEIF_COPY_VERSION,
    HEIF_JPEG_QUALITY,
    heif_to_jpeg,
    write_photo_exif,
)

__all__ = [
    "HEIF_COPY_VERSION",
    "HEIF_JPEG_QUALITY",
    "SENSOR_WIDTH_MM",
    "FocalPrior",
    "PhotoMeta",
    "check_focal",
    "focal_prior",
    "heif_to_jpeg",
    "is_heif",
    "list_photos",
    "parse_timezone",
    "read_photo_meta",
    "sensor_width_mm",
    "summarize_notes",
    "write_photo_exif",
]
