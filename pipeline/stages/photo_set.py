"""The project's photos for ``fusemap run``: the files that read, their EXIF metadata and the
warnings (skipped files, unreadable photos, the photos' notes once per kind)."""

from __future__ import annotations

import datetime
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.photos import list_photos, parse_timezone, read_photo_meta, summarize_notes
from pipeline.project import Project

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@dataclass
class PhotoSet:
    """The photos that read (in file order) and their metadata."""

    paths: list[Path]
    metas: list[Any]  # pipeline.photos.meta.PhotoMeta, one per path
    warnings: list[str] = field(default_factory=list)

    @property
    def by_name(self) -> dict[str, Any]:
        """Each photo's metadata by file name."""
        return {p.name: m for p, m in zip(self.paths, self.metas, strict=True)}

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.paths]

    def times(self, names: list[str]) -> NDArray[np.float64]:
        """The capture times (camera clock, Unix s) of the named photos, NaN where unknown."""
        by_name = self.by_name
        return np.array([by_name[n].time_unix_s if by_name[n].time_unix_s is not None
                         else np.nan for n in names])

    def notes(self) -> dict[str, list[str]]:
        """report.json's photos.notes (:func:`photo_notes`)."""
        return photo_notes(self.paths, self.metas)


def read_photos(project: Project, timezone: str = "", with_log: bool = True) -> PhotoSet:
    """The photos that read, their metadata, and the warnings: skipped files, unreadable
    photos, and the photos' notes as one line per kind (count and first file,
    :func:`pipeline.photos.meta.summarize_notes`); each photo's own notes are in
    :func:`photo_notes`.
    ``timezone`` (``--timezone``, ``[run] timezone``) is the camera clock's zone for photos
    whose time has no offset.  Without a sensor log (``with_log`` False) the photos' notes on
    their clock's zone are info notes, no warning: their times then meet nothing."""
    if not project.images_dir.is_dir():
        only_log = project.sensors_dir.is_dir() and any(project.sensors_dir.iterdir())
        raise BadInputError("no images/ folder", path=str(project.root),
                            fix="put the photos in PROJECT/images/" + (
                                ", or fuse the log alone with: fusemap fuse PROJECT"
                                if only_log else ""))
    try:
        tz = parse_timezone(timezone) if timezone else None
    except ValueError as e:
        raise BadInputError(f"timezone {timezone!r} {e}", path=str(project.options_path),
                            fix='set --timezone or [run] timezone to e.g. "Europe/Berlin" or '
                                '"+02:00"') from None
    paths, non_images = list_photos(project.images_dir)
    warnings = [f"skipped {line}" for line in non_images]
    metas = []
    keep = []
    for p in paths:
        try:
            m = read_photo_meta(p, tz_offset_h=tz)
        except BadInputError as e:
            warnings.append(str(e))
            continue
        if not with_log and m.clock:
            m.warnings = [w for w in m.warnings if w not in m.clock]
            m.info = m.info + m.clock
        keep.append(p)
        metas.append(m)
    if not keep:
        raise BadInputError("no usable photos", path=str(project.images_dir),
                            fix="add JPEG/PNG/TIFF/HEIC photos of the scene")
    lines = summarize_notes(photo_notes(keep, metas, warnings_only=True))
    for line in lines:  # once per kind (each photo's notes are logged at DEBUG)
        log.debug("photos: %s", line)
    return PhotoSet(keep, metas, warnings + lines)


def photo_notes(paths: list[Path], metas: list[Any], warnings_only: bool = False
                ) -> dict[str, list[str]]:
    """Each photo's notes by file name (report.json's photos.notes: its warnings, then its
    info notes unless ``warnings_only``; photos without notes are left out)."""
    # a name that is not UTF-8 is shown escaped (printing it would fail)
    out = {}
    for p, m in zip(paths, metas, strict=True):
        notes = list(m.warnings) + ([] if warnings_only else list(m.info))
        if notes:
            out[os.fsencode(p.name).decode("utf-8", errors="backslashreplace")] = notes
    return out


def capture_date(photo_t: NDArray[np.float64]) -> datetime.date | None:
    """The UTC day of the first photo (the LAS header's creation day)."""
    ok = np.isfinite(photo_t)
    if not ok.any():
        return None
    return datetime.datetime.fromtimestamp(float(np.min(photo_t[ok])), datetime.UTC).date()


def timezone_problem(value: str) -> str | None:
    """Why ``[run] timezone`` cannot be used, None when it can ("" leaves it unset)."""
    if not value:
        return None
    try:
        parse_timezone(value)
    except ValueError as e:
        return str(e)
    return None
