"""The formats fusemap reads and the one place that detects them: `read_log`, `read_logs`.

Each format is a module with the same small interface (`LogFormat`): ``NAME``, ``OWNS``,
``sniff(probe)`` and ``read(source)``.  `FORMATS` lists them; adding a format is one new module
and one line there.  Detection is by content, never by file name, in three steps, each asking
the formats in `FORMATS` order and taking the first that says yes:

1. a file on disk, before it is read (``Probe.path``): formats read by seeks (a GoPro MP4);
2. a text file (``Probe.text``): JSON, GPX, GnssLogger, NMEA, ...;
3. the header of each file of a folder, zip or sensors/ folder (``Probe.header``): a CSV export
   (Sensor Logger, phyphox).  The export is then read as the files with its header plus those
   named like its files (``OWNS``: an empty Location.csv is reported, not left out).

A folder or zip is a CSV export if any top-level file has such a header, else it must hold
exactly one text log.  Every reader reads columns by header name, returns time-sorted streams
in UTC seconds in the Android device frame (x right, y up the screen, z out of the screen) and
in SI units (m/s^2, rad/s, uT), and skips bad rows -- NaN/inf, time going backwards,
duplicates, invalid accuracy, lat/lon (0, 0), out of range, absurd magnitudes, timestamps
outside 1980..2100 -- counting each in `SensorLog.rejected` (`pipeline.io.screening`).  A file
it cannot use at all raises `BadInputError` naming the file and the fix; so does a file of a
folder or zip export that is named like one the reader uses (e.g. Location.csv) but is empty,
binary, not UTF-8 or without its header: it is never left out silently.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Protocol

from pipeline.errors import BadInputError
from pipeline.io import gnsslogger, gpmf, gpx, nmea, phyphox, sensor_logger
from pipeline.io.files import (
    DEFAULT_ZIP_LIMITS,
    SNIFF_BYTES,
    FileSet,
    Probe,
    Source,
    ZipLimits,
    csv_header,
    decode_text,
    folder_fileset,
    is_zip,
    single_fileset,
    sniff_text,
    zip_fileset,
)
from pipeline.io.model import SensorLog

__all__ = ["FORMATS", "LogFormat", "read_log", "read_logs"]

logger = logging.getLogger(__name__)


class LogFormat(Protocol):
    """The interface of a format module (see `FORMATS`)."""

    #: short name, e.g. "gpx" (the `SensorLog.format` it returns; Sensor Logger's JSON export
    #: gives "sensorlogger-json")
    NAME: str
    #: lower-case names of a CSV export's files (and, with a trailing '/', folders) that belong
    #: to it whatever they hold; empty for a single-file format
    OWNS: frozenset[str]

    def sniff(self, probe: Probe) -> bool:
        """True if the input the probe shows is this format's (cheap: only looks)."""
        ...

    def read(self, source: Source) -> SensorLog:
        """The log; BadInputError naming the file and the fix if it cannot be used."""
        ...


#: every format, in the order detection asks them
FORMATS: tuple[LogFormat, ...] = (
    sensor_logger,
    phyphox,
    gpx,
    gnsslogger,
    nmea,
    gpmf,
)

_UNKNOWN_FIX = ("supported: a Sensor Logger folder/zip/JSON export, a phyphox export, a"
                " GnssLogger .txt, GPX, NMEA or a GoPro .MP4; move other files out of sensors/")


def _first(probe: Probe) -> LogFormat | None:
    return next((f for f in FORMATS if f.sniff(probe)), None)


def _csv_format(head: bytes) -> LogFormat | None:
    """The CSV export whose header the first line of `head` is, if any."""
    header = csv_header(head)
    return None if header is None else _first(Probe(header=header))


def _csv_set_names(names: list[str], kinds: dict[str, LogFormat | None], fmt: LogFormat
                   ) -> list[str]:
    """The files of a `fmt` CSV set: those with its header, and those named like its files
    whatever they hold (an empty, binary or header-less Location.csv is then reported, not left
    out)."""
    return [n for n in names
            if kinds[n] is fmt or (kinds[n] is None and n.lower() in fmt.OWNS)]


def _read_fileset(fs: FileSet) -> SensorLog:
    """A folder or zip: a set of CSVs of one export, or one single-file log."""
    top = [n for n in fs.names() if "/" not in n]
    kinds = {n: _csv_format(fs.head(n)) for n in top}
    for fmt in FORMATS:
        if fmt in kinds.values():
            names = tuple(_csv_set_names(top, kinds, fmt))
            return fmt.read(Source(fs.label, files=fs, names=names))
    singles: list[tuple[str, LogFormat]] = []
    for n in fs.names():
        text = sniff_text(fs.head(n))
        single = _first(Probe(text=text)) if text is not None else None
        if single is not None:
            singles.append((n, single))
    if len(singles) == 1:
        n, single = singles[0]
        label = fs.label_of(n)
        return single.read(Source(label, text=decode_text(fs.read(n), label)))
    if len(singles) > 1:
        raise BadInputError(f"{len(singles)} separate logs in one folder/archive", path=fs.label,
                            fix="put each log directly into sensors/ (read_logs reads them all)")
    raise BadInputError("no sensor log found (no Sensor Logger or phyphox CSVs, GnssLogger,"
                        " JSON, GPX or NMEA file)", path=fs.label, fix=_UNKNOWN_FIX)


def read_log(path: str | Path, *, zip_limits: ZipLimits = DEFAULT_ZIP_LIMITS) -> SensorLog:
    """Read one sensor log; the format is detected from content, not from the name.

    Parameters
    ----------
    path : a folder of Sensor Logger / phyphox CSVs, a .zip of one, or a single file (Sensor
        Logger JSON, GnssLogger .txt, GPX, NMEA, one Sensor Logger / phyphox CSV, or a GoPro
        .MP4 with GPMF telemetry: `pipeline.io.gpmf`)
    zip_limits : bounds that refuse zip bombs (total uncompressed bytes, compression ratio)

    Raises
    ------
    BadInputError : the log cannot be used; the message names the file and the fix
    """
    p = Path(path)
    label = str(path)
    if p.is_dir():
        return _read_fileset(folder_fileset(p, label))
    by_path = _first(Probe(path=p))
    if by_path is not None:  # e.g. GoPro GPMF telemetry: read by seeks, never loaded whole
        return by_path.read(Source(label, path=p))
    try:
        data = p.read_bytes()
    except OSError as e:
        raise BadInputError(f"cannot read the file ({e.strerror or e})", path=label,
                            fix="check that it exists and is readable") from e
    if is_zip(data):
        return _read_fileset(zip_fileset(data, label, zip_limits))
    text = decode_text(data, label)
    by_text = _first(Probe(text=text))
    if by_text is not None:
        return by_text.read(Source(label, text=text))
    by_header = _csv_format(data[:SNIFF_BYTES])
    if by_header is not None:
        fs = single_fileset(p.name, data, label)
        return by_header.read(Source(label, files=fs, names=(p.name,)))
    raise BadInputError("not a sensor log fusemap can read", path=label, fix=_UNKNOWN_FIX)


def read_logs(folder: str | Path, *, errors: list[BadInputError] | None = None,
              zip_limits: ZipLimits = DEFAULT_ZIP_LIMITS) -> list[SensorLog]:
    """Every log in a project's sensors/ folder, sorted by name.

    Loose CSVs of one export directly in `folder` (Sensor Logger, or phyphox with its `meta/`)
    count as one log; every other file and every sub-folder is one log.  Hidden files are
    skipped.

    Parameters
    ----------
    folder : the sensors/ folder
    errors : if given, a log that cannot be read is appended here (and logged at debug level: the
        caller reports it) and the others are still read; if None, the first BadInputError is
        raised
    """
    root = Path(folder)
    if not root.is_dir():
        raise BadInputError("not a folder", path=str(folder),
                            fix="pass the project's sensors/ folder")
    fs = folder_fileset(root, str(folder), max_depth=1)
    kinds = {n: _csv_format(fs.head(n)) for n in fs.names()}
    loose_fmt = next((f for f in FORMATS if f in kinds.values()), None)
    loose = [n for n, k in kinds.items() if k is not None]
    if loose_fmt is not None:  # files named like the loose set's belong to it
        loose += [n for n in _csv_set_names(fs.names(), kinds, loose_fmt) if n not in loose]
    jobs: list[Callable[[], SensorLog]] = []
    if loose_fmt is not None:
        def loose_log() -> SensorLog:
            return _read_fileset(folder_fileset(root, str(folder)))
        jobs.append(loose_log)
    for n in fs.names():
        if n not in loose:
            jobs.append(partial(read_log, root / n, zip_limits=zip_limits))
    for d in sorted(c for c in root.iterdir() if c.is_dir() and not c.name.startswith(".")):
        if loose_fmt is not None and f"{d.name.lower()}/" in loose_fmt.OWNS:
            continue  # a folder of the loose set (phyphox's meta/)
        jobs.append(partial(read_log, d, zip_limits=zip_limits))
    logs: list[SensorLog] = []
    for job in jobs:
        try:
            logs.append(job())
        except BadInputError as e:
            if errors is None:
                raise
            logger.debug("%s", e)
            errors.append(e)
    return logs
