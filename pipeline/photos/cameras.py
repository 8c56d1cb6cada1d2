"""The maintained table of camera sensor widths by EXIF Make/Model: with FocalLength (mm) it
gives the focal length in pixels (:func:`pipeline.photos.intrinsics.focal_prior`)."""

from __future__ import annotations

__all__ = ["SENSOR_WIDTH_MM", "sensor_width_mm"]

#: sensor width (long side, mm) by (make, model) as the photos' EXIF Make/Model write them,
#: lower case.  Drones: the maker's stated optical format (DJI spec sheets: 1/2.3" = 6.17 x
#: 4.55 mm, 1" = 13.2 x 8.8 mm, 1/2" = 6.4 x 4.8 mm, 4/3" = 17.3 x 13 mm).  Phones: openMVG's
#: sensor_width_camera_database.txt (iPhone 4/4S/5: 4.54, 5s-X: 4.89, XR/XS: 5.6); phones
#: normally write FocalLengthIn35mmFilm as well.  Keep entries sourced; add aliases (Mapillary
#: writes the iPhone 4S as "iPhone4,1").
SENSOR_WIDTH_MM: dict[tuple[str, str], float] = {
    ("dji", "fc300s"): 6.17,  # Phantom 3 Advanced / Professional, 1/2.3"
    ("dji", "fc300x"): 6.17,  # Phantom 3 4K, 1/2.3"
    ("dji", "fc300c"): 6.17,  # Phantom 3 Standard, 1/2.3"
    ("dji", "fc330"): 6.17,  # Phantom 4, 1/2.3"
    ("dji", "fc220"): 6.17,  # Mavic Pro, 1/2.3"
    ("dji", "fc2103"): 6.17,  # Mavic Air, 1/2.3"
    ("dji", "fc7203"): 6.17,  # Mavic Mini, 1/2.3"
    ("dji", "fc3170"): 6.4,  # Mavic Air 2, 1/2"
    ("dji", "fc6310"): 13.2,  # Phantom 4 Pro / Advanced, 1"
    ("dji", "fc6310s"): 13.2,  # Phantom 4 Pro V2, 1"
    ("dji", "fc6310r"): 13.2,  # Phantom 4 RTK, 1"
    ("dji", "fc3411"): 13.2,  # Air 2S, 1"
    ("hasselblad", "l1d-20c"): 13.2,  # Mavic 2 Pro, 1"
    ("dji", "l1d-20c"): 13.2,
    ("hasselblad", "l2d-20c"): 17.3,  # Mavic 3, 4/3"
    ("dji", "l2d-20c"): 17.3,
    ("apple", "iphone 4"): 4.54,
    ("apple", "iphone 4s"): 4.54,
    ("apple", "iphone4,1"): 4.54,  # the iPhone 4S's model identifier (Mapillary)
    ("apple", "iphone 5"): 4.54,
    ("apple", "iphone 5s"): 4.89,
    ("apple", "iphone 6"): 4.89,
    ("apple", "iphone 6s"): 4.89,
    ("apple", "iphone 7"): 4.89,
    ("apple", "iphone 8"): 4.89,
    ("apple", "iphone se"): 4.89,
    ("apple", "iphone x"): 4.89,
    ("apple", "iphone xr"): 5.6,
    ("apple", "iphone xs"): 5.6,
}


def sensor_width_mm(make: str | None, model: str | None) -> float | None:
    """The table's sensor width for a photo's Make/Model (case and spaces ignored), or None."""
    if not make or not model:
        return None
    mk, md = make.strip().lower(), " ".join(model.strip().lower().split())
    w = SENSOR_WIDTH_MM.get((mk, md))
    if w is None and md.startswith(mk + " "):  # "DJI FC300S" written whole in Model
        w = SENSOR_WIDTH_MM.get((mk, md[len(mk) + 1:]))
    return w
