"""The corruption table: every kind of bad input, fed to every reader it applies to.

Each row of `TABLE` names a corruption, a reader, and the outcome, which is one of:

- `Bad`: a `BadInputError` whose message is one line, names the file (and the row where the
  table says so) and ends with what to do;
- `Skips`: the bad rows are skipped and counted in `SensorLog.rejected` under the file's name,
  the counts exactly as given and the stream that many rows shorter than the pristine input's;
- `Warns`: the photo is read, the broken value is left out (None) and `PhotoMeta.warnings`
  says so (the given number of times);
- `Listed`: `list_photos` keeps the photos and names each other entry once in `skipped`;
- `Accepts`: a valid result (an empty calibration.toml is the identity, say).

Nothing else may happen: any other exception fails the case, and so does taking longer than
`CASE_DEADLINE_S`.  The inputs are small copies of the real samples in tests/data/real and
files written by the project's own writers (`reader_inputs`).  The CLI rows at the end run
`fusemap` on whole projects: bad input must exit 2 with one line on stderr and no traceback.
"""

from __future__ import annotations

import logging
import re
import shutil
import struct
import subprocess
import sys
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import piexif
import pytest
import reader_inputs as ri

from pipeline.errors import BadInputError, FusemapError
from pipeline.io import SensorLog, read_log
from pipeline.photos import PhotoMeta, list_photos, read_photo_meta
from pipeline.stages.calibrate import read_calibration
from pipeline.stages.fuse import FuseOptions
from pipeline.stages.sfm_options import SfmOptions

#: a reader is quiet on bad input: a numpy RuntimeWarning (overflow, invalid value) fails
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")
#: a reader that takes longer than this on a file of a few kB hangs
CASE_DEADLINE_S = 10.0
#: a CLI run that fails on bad input does so before any processing
CLI_DEADLINE_S = 120.0
#: binary garbage: seeded random bytes (with NULs)
GARBAGE = np.random.default_rng(5).integers(0, 256, 4096, dtype=np.uint8).tobytes()
ZIP_BOMB_BYTES = 11 * 2**20  # above ZipLimits.ratio_min_bytes, compresses ~1000:1


# ----------------------------------------------------------------------------- corruptions
Corruption = Callable[[ri.Sample], None]


def on_file(edit: Callable[[bytes], bytes], name: str | None = None) -> Corruption:
    """Change the bytes of one of the sample's files (its main file by default)."""
    def corrupt(s: ri.Sample) -> None:
        p = s.file(name)
        p.write_bytes(edit(p.read_bytes()))
    return corrupt


def on_archive(edit: Callable[[bytes], bytes]) -> Corruption:
    """Change the bytes of the zip itself, after it is packed."""
    def corrupt(s: ri.Sample) -> None:
        s.after_pack.append(lambda s: s.path.write_bytes(edit(s.path.read_bytes())))
    return corrupt


def emptied(name: str | None = None) -> Corruption:
    return on_file(lambda b: b"", name)


def replaced(data: bytes, name: str | None = None) -> Corruption:
    return on_file(lambda b: data, name)


def cut_at(fraction: float, name: str | None = None) -> Corruption:
    return on_file(lambda b: b[:int(len(b) * fraction)], name)


def cut_after(text: str, name: str | None = None) -> Corruption:
    """Truncate the file just after the first occurrence of `text`."""
    def edit(b: bytes) -> bytes:
        at = b.index(text.encode())
        return b[:at + len(text)]
    return on_file(edit, name)


def cut_last_line(fields: int, name: str | None = None) -> Corruption:
    """Truncate the file inside its last line, after that line's first `fields` fields."""
    def edit(b: bytes) -> bytes:
        body = b.rstrip(b"\r\n")
        start = body.rfind(b"\n") + 1
        last = body[start:].split(b",")
        return body[:start] + b",".join(last[:fields]) + b","
    return on_file(edit, name)


def replace_text(old: str, new: str, name: str | None = None, count: int = 1) -> Corruption:
    def edit(b: bytes) -> bytes:
        text = b.decode("utf-8")
        assert old in text, old
        return text.replace(old, new, count).encode("utf-8")
    return on_file(edit, name)


def drop_line(starting: str, name: str | None = None) -> Corruption:
    """Delete the first line that starts with `starting` ("" = the first line)."""
    def edit(b: bytes) -> bytes:
        lines = b.splitlines(keepends=True)
        i = next(i for i, ln in enumerate(lines) if ln.startswith(starting.encode()))
        return b"".join(lines[:i] + lines[i + 1:])
    return on_file(edit, name)


def latin1(line: int, name: str | None = None, text: str = "Malmö") -> Corruption:
    """Put `text` encoded as Latin-1 (not UTF-8) at the end of line `line` (1-based)."""
    def edit(b: bytes) -> bytes:
        lines = b.split(b"\n")
        lines[line - 1] = lines[line - 1].rstrip(b"\r") + text.encode("latin-1")
        return b"\n".join(lines)
    return on_file(edit, name)


def reencoded_latin1(name: str | None = None) -> Corruption:
    """The whole file re-saved as Latin-1 (its non-ASCII characters become single bytes)."""
    return on_file(lambda b: b.decode("utf-8").encode("latin-1"), name)


def rows(table: str, values: dict[int, dict[str, str]]) -> Corruption:
    """Set fields of rows by meaning: ``rows("gnss", {2: {"lat": "NaN"}})``."""
    def corrupt(s: ri.Sample) -> None:
        t = s.tables[table]
        for i, fields in values.items():
            for meaning, text in fields.items():
                t.set(i, meaning, text)
        t.write()
    return corrupt


def times(table: str, unix_s: dict[int, float]) -> Corruption:
    def corrupt(s: ri.Sample) -> None:
        t = s.tables[table]
        for i, v in unix_s.items():
            t.set_time(i, v)
        t.write()
    return corrupt


def reverse_first(table: str, n: int) -> Corruption:
    """The first `n` rows in reverse order: rows 2..n then go back in time."""
    def corrupt(s: ri.Sample) -> None:
        t = s.tables[table]
        t.rows[:n] = t.rows[:n][::-1]
        t.write()
    return corrupt


def duplicate(table: str, at: list[int]) -> Corruption:
    """An exact copy of each row in `at`, right after it."""
    def corrupt(s: ri.Sample) -> None:
        t = s.tables[table]
        for i in sorted(at, reverse=True):
            t.rows.insert(i + 1, dict(t.rows[i]))
        t.write()
    return corrupt


def repeat_time(table: str, i: int) -> Corruption:
    """Row i+1 gets row i's time (its values stay different)."""
    def corrupt(s: ri.Sample) -> None:
        t = s.tables[table]
        key = t.fields["time"]
        t.rows[i + 1][key] = t.rows[i][key]
        t.write()
    return corrupt


def zip_entry(name: str, data: bytes = b"time,seconds_elapsed,z,y,x\n") -> Corruption:
    """One more entry in the zip, named `name` (e.g. '../evil.csv')."""
    def add(s: ri.Sample) -> None:
        with zipfile.ZipFile(s.path, "a") as zf:
            zf.writestr(zipfile.ZipInfo(name), data)
    return lambda s: s.after_pack.append(add)


def zip_bomb(entry: str) -> Corruption:
    """The zip's `entry` replaced by 11 MiB of zeros (a ~1000:1 compression ratio)."""
    def corrupt(s: ri.Sample) -> None:
        s.file(entry).write_bytes(b"0" * ZIP_BOMB_BYTES)
    return corrupt


def zip_sizes_lie(entry: str) -> Corruption:
    """The local and central headers of `entry` claim 100 bytes for its 11 MiB (a bomb that
    hides its size)."""
    def patch(s: ri.Sample) -> None:
        data = bytearray(s.path.read_bytes())
        with zipfile.ZipFile(s.path) as zf:
            size = zf.getinfo(entry).file_size
        for signature, offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
            at = data.find(signature)
            while struct.unpack_from("<I", data, at + offset)[0] != size:
                at = data.find(signature, at + 4)
            struct.pack_into("<I", data, at + offset, 100)
        s.path.write_bytes(bytes(data))

    def corrupt(s: ri.Sample) -> None:
        zip_bomb(entry)(s)
        s.after_pack.append(patch)
    return corrupt


def exif(**changes: Any) -> Corruption:
    """The photo rewritten by write_photo_exif with some values changed."""
    def corrupt(s: ri.Sample) -> None:
        ri.photo(s.path.parent, s.path.name, **changes)
    return corrupt


def exif_tag(ifd: str, tag: int, value: Any) -> Corruption:
    """One EXIF tag set to a raw value with piexif (values the writer refuses, e.g. x/0)."""
    def corrupt(s: ri.Sample) -> None:
        d = piexif.load(str(s.path))
        d[ifd][tag] = value
        d["thumbnail"], d["1st"] = None, {}
        piexif.insert(piexif.dump(d), str(s.path))
    return corrupt


def exif_removed(s: ri.Sample) -> None:
    piexif.remove(str(s.path))


def tiff_header(s: ri.Sample) -> None:
    """The EXIF segment's TIFF byte-order mark ('II*\\0' / 'MM\\0*') destroyed."""
    data = bytearray(s.path.read_bytes())
    at = data.index(b"Exif\x00\x00") + 6
    data[at:at + 4] = b"XX\x00*"
    s.path.write_bytes(bytes(data))


def add_files(entries: dict[str, bytes | None]) -> Corruption:
    """Files (or, for None, folders) added beside the sample's files."""
    def corrupt(s: ri.Sample) -> None:
        for name, data in entries.items():
            p = s.path / name
            if data is None:
                p.mkdir()
            else:
                p.write_bytes(data)
    return corrupt


def nmea_retyped(s: ri.Sample) -> None:
    """GGA/RMC renamed to sentence types no reader knows, checksums made valid again."""
    text = s.path.read_text()
    out = [ri.nmea_sentence(ln[1:].split("*")[0].replace("GPGGA", "GPGGX")
                            .replace("GPRMC", "GPRMX")) for ln in text.splitlines()]
    s.path.write_text("\r\n".join(out) + "\r\n")


def both(*corruptions: Corruption) -> Corruption:
    def corrupt(s: ri.Sample) -> None:
        for c in corruptions:
            c(s)
    return corrupt


# ----------------------------------------------------------------------------- outcomes
@dataclass(frozen=True)
class Bad:
    """A BadInputError: one line, matching `match`, naming `names` (default: the input's
    name), with a fix; `row` checked when given."""

    match: str
    names: str | None = None
    row: int | None = None


@dataclass(frozen=True)
class Skips:
    """Rows skipped and counted: `counts` (reason -> rows) under the label of `table`; the
    `stream` is `kept` rows longer than the pristine input's (default: -sum of the counts)."""

    counts: dict[str, int]
    table: str = "gnss"
    stream: str = "gnss"
    kept: int | None = None


@dataclass(frozen=True)
class Warns:
    """A photo read with `count` warnings matching `match`, and the field `unset` None."""

    match: str
    unset: str | None = None
    count: int = 1


@dataclass(frozen=True)
class Listed:
    """list_photos: `photos` photos, and `skipped` lines each matching `match`."""

    photos: int
    skipped: int
    match: str = ""


@dataclass(frozen=True)
class Accepts:
    """A valid result for which `check` holds (described by `what`)."""

    what: str
    check: Callable[[Any], bool] = field(compare=False)


Outcome = Bad | Skips | Warns | Listed | Accepts


# ----------------------------------------------------------------------------- readers
@dataclass(frozen=True)
class Reader:
    build: Callable[[Path], ri.Sample]
    read: Callable[[Path], Any]


READERS: dict[str, Reader] = {
    "sl-folder": Reader(ri.sensorlogger_folder, read_log),
    "sl-zip": Reader(lambda r: ri.sensorlogger_folder(r, zipped=True), read_log),
    "sl-json": Reader(ri.sensorlogger_json, read_log),
    "phyphox": Reader(ri.phyphox_folder, read_log),
    "phyphox-zip": Reader(lambda r: ri.phyphox_folder(r, zipped=True), read_log),
    "gnsslogger": Reader(ri.gnsslogger, read_log),
    "gpx": Reader(ri.gpx, read_log),
    "nmea": Reader(ri.nmea, read_log),
    "photo": Reader(ri.photo, read_photo_meta),
    "photo-folder": Reader(ri.photo_folder, list_photos),
    "calibration": Reader(ri.calibration_file, read_calibration),
    "options": Reader(ri.options_file, ri.read_options),
}
LOG_READERS = ("sl-folder", "sl-zip", "sl-json", "phyphox", "gnsslogger", "gpx", "nmea")
TIME_RANGE = "timestamp before 1980 or after 2100"
HACC = "horizontal accuracy <= 0 (invalid fix)"
NAN = "NaN or inf value"
HEIGHT = "height out of range -1000..100000 m"
IS_IDENTITY: Callable[[Any], bool] = lambda cal: cal.is_identity()  # noqa: E731


def _defaults(o: dict[str, Any]) -> bool:
    return o["fuse"] == FuseOptions() and o["sfm"] == SfmOptions()


@dataclass(frozen=True)
class Case:
    row: str
    reader: str
    corrupt: Corruption
    expect: Outcome

    @property
    def id(self) -> str:
        return f"{self.row} / {self.reader}"


def per_log(row: str, corrupt: Corruption, expect: Outcome, *,
            only: tuple[str, ...] = LOG_READERS, **other: Outcome) -> list[Case]:
    """The same corruption and outcome for each log reader in `only` (`other` overrides the
    outcome for some: ``nmea=Skips(...)``)."""
    return [Case(row, r, corrupt, other.get(r.replace("-", "_"), expect)) for r in only]


S = "Location.csv"
A = "TotalAcceleration.csv"
TABLE: list[Case] = [
    # row                       reader           corruption                  expected outcome
    # --- empty file
    Case("empty file", "sl-folder", emptied(S), Bad("the file is empty", S)),
    Case("empty file", "sl-zip", on_archive(lambda b: b""), Bad("the file is empty")),
    Case("empty file", "sl-json", emptied(), Bad("the file is empty")),
    Case("empty file", "phyphox", emptied(S), Bad("the file is empty", S)),
    Case("empty file", "gnsslogger", emptied(), Bad("the file is empty")),
    Case("empty file", "gpx", emptied(), Bad("the file is empty")),
    Case("empty file", "nmea", emptied(), Bad("the file is empty")),
    Case("empty file", "photo", emptied(), Bad("empty file, not an image")),
    Case("empty file", "photo-folder", add_files({"empty.jpg": b""}),
         Listed(1, 1, "empty.jpg: empty file")),
    Case("empty file", "calibration", emptied(), Accepts("the identity", IS_IDENTITY)),
    Case("empty file", "options", emptied(), Accepts("the defaults", _defaults)),
    # --- truncated file
    Case("truncated", "sl-folder", cut_last_line(3, S),
         Skips({"wrong number of fields (truncated row?)": 1})),
    Case("truncated", "sl-zip", on_archive(lambda b: b[:len(b) // 2]),
         Bad("not a readable zip archive")),
    Case("truncated", "sl-json", cut_at(0.5), Bad("malformed JSON", row=1)),
    Case("truncated", "phyphox", cut_last_line(2, "Accelerometer.csv"),
         Skips({"wrong number of fields (truncated row?)": 1}, "accel", "accelerometer")),
    Case("truncated", "gnsslogger", cut_last_line(4), Skips({NAN: 1}, "mag", "magnetometer")),
    Case("truncated", "gpx", cut_at(0.5), Bad("malformed XML")),
    Case("truncated", "nmea", cut_last_line(5), Skips({"no checksum": 1}, "file", kept=0)),
    Case("truncated", "photo", cut_at(0.6), Warns("no end-of-image marker")),
    Case("truncated", "calibration", cut_after("camera_from_device = [\n"),
         Bad("TOML syntax error")),
    Case("truncated", "options", cut_after('mode = "def'), Bad("not valid TOML")),
    # --- truncated inside the header
    Case("truncated header", "sl-folder", cut_after("time,seconds_el", S),
         Bad("missing column 'latitude'", S, row=1)),
    Case("truncated header", "phyphox", cut_after('"Time (s)","Lat', S),
         Bad("no Latitude column", S, row=1)),
    Case("truncated header", "gnsslogger", cut_after("# Fix,Provider,Lat"),
         Bad("no Fix or sensor rows")),
    Case("truncated header", "photo", on_file(lambda b: b[:b.index(b"Exif") + 100]),
         Bad("header is truncated or damaged")),
    # --- binary garbage
    Case("binary garbage", "sl-folder", replaced(GARBAGE, "Gyroscope.csv"),
         Bad("binary data", "Gyroscope.csv")),
    Case("binary garbage", "sl-zip", on_archive(lambda b: b"PK\x03\x04" + GARBAGE),
         Bad("not a readable zip archive")),
    Case("binary garbage", "sl-json", replaced(GARBAGE), Bad("binary data")),
    Case("binary garbage", "phyphox", replaced(GARBAGE, S), Bad("binary data", S)),
    Case("binary garbage", "gnsslogger", replaced(GARBAGE), Bad("binary data")),
    Case("binary garbage", "gpx", replaced(GARBAGE), Bad("binary data")),
    Case("binary garbage", "nmea", replaced(GARBAGE), Bad("binary data")),
    Case("binary garbage", "photo", replaced(GARBAGE), Bad("not a JPEG, PNG or TIFF")),
    Case("binary garbage", "photo-folder", add_files({"noise.jpg": GARBAGE}),
         Listed(1, 1, "noise.jpg: not a JPEG, PNG or TIFF")),
    Case("binary garbage", "calibration", replaced(GARBAGE), Bad("not UTF-8 text")),
    Case("binary garbage", "options", replaced(GARBAGE), Bad("not UTF-8 text")),
    # --- wrong header
    Case("wrong header", "sl-folder", replace_text(",latitude", ",lat", S),
         Bad("missing column 'latitude'", S, row=1)),
    Case("wrong header", "sl-zip", replace_text(",latitude", ",lat", S),
         Bad("missing column 'latitude'", f"Recording.zip:{S}", row=1)),
    Case("wrong header", "sl-json", on_file(lambda b: b'{"records": ' + b + b"}"),
         Bad("not a list of records")),
    Case("wrong header", "phyphox", replace_text('"Latitude (°)"', '"Lat (°)"', S),
         Bad("no Latitude column", S, row=1)),
    Case("wrong header", "gnsslogger", replace_text(",LatitudeDegrees,", ",LatDeg,"),
         Bad("missing column 'LatitudeDegrees'")),
    Case("wrong header", "gpx", both(replace_text("<gpx ", "<kml "),
                                     replace_text("</gpx>", "</kml>")), Bad("not <gpx>")),
    Case("wrong header", "nmea", nmea_retyped, Bad("no readable GGA or RMC")),
    Case("wrong header", "photo", tiff_header, Warns("no valid TIFF header", "lat_deg")),
    Case("wrong header", "calibration", replace_text("[accelerometer]", "[accelerometr]"),
         Bad("accelerometr: unknown section")),
    Case("wrong header", "options", replace_text("[fuse]", "[fusion]"),
         Bad(r"unknown section \[fusion\]")),
    # --- missing header
    Case("missing header", "sl-folder", drop_line("", S), Bad("missing column 'time'", S)),
    Case("missing header", "sl-zip", drop_line("", S),
         Bad("missing column 'time'", f"Recording.zip:{S}")),
    Case("missing header", "phyphox", drop_line("", S), Bad(r"missing column 'Time \(s\)'", S)),
    Case("missing header", "gnsslogger", drop_line("# UncalAccel,"),
         Skips({"UncalAccel rows without a '# UncalAccel,...' header line": 10}, "file",
               "accelerometer")),
    Case("missing header", "gpx", drop_line("<gpx "), Bad("malformed XML")),
    Case("missing header", "photo", exif_removed, Warns("no EXIF in the file", "lat_deg")),
    Case("missing header", "calibration", drop_line("[accelerometer]"),
         Bad("scale: unknown key")),
    Case("missing header", "options", drop_line("[fuse]"), Bad("'mode' is not a section")),
    # --- non-UTF-8 text
    Case("non-UTF-8", "sl-folder", latin1(4, S), Bad("not UTF-8 text", S, row=4)),
    Case("non-UTF-8", "sl-zip", latin1(4, S), Bad("not UTF-8 text", f"zip:{S}", row=4)),
    Case("non-UTF-8", "sl-json", latin1(1), Bad("not UTF-8 text", row=1)),
    Case("non-UTF-8", "phyphox", reencoded_latin1(S), Bad("not UTF-8 text", S, row=1)),
    Case("non-UTF-8", "gnsslogger", latin1(3), Bad("not UTF-8 text", row=3)),
    Case("non-UTF-8", "gpx", latin1(3), Bad("not UTF-8 text", row=3)),
    Case("non-UTF-8", "nmea", latin1(2), Bad("not UTF-8 text", row=2)),
    Case("non-UTF-8", "photo", exif_tag("0th", piexif.ImageIFD.Make, "Malmö".encode("latin-1")),
         Warns("EXIF Make = .* is unreadable", "make")),
    Case("non-UTF-8", "photo-folder", add_files({"caf\udce9.txt": b"notes\n"}),
         Listed(1, 1, r"caf\\xe9.txt: not a JPEG")),
    Case("non-UTF-8", "calibration", latin1(1), Bad("not UTF-8 text .*line 1")),
    Case("non-UTF-8", "options", latin1(1), Bad("not UTF-8 text", row=1)),
    # --- NaN / inf values
    *per_log("NaN/inf", rows("gnss", {2: {"lat": "NaN"}, 5: {"lon": "inf"}}), Skips({NAN: 2}),
             nmea=Skips({"unreadable GGA fields": 2, "unreadable RMC fields": 2}, "file",
                        kept=-2)),
    Case("NaN/inf in the IMU", "sl-folder", rows("accel", {3: {"x": "nan"}, 8: {"x": "-inf"}}),
         Skips({NAN: 2}, "accel", "accelerometer")),
    Case("NaN/inf", "photo", exif_tag("GPS", piexif.GPSIFD.GPSAltitude, (1, 0)),
         Warns(r"GPSAltitude = \(1, 0\) is unreadable", "alt_m")),
    Case("NaN/inf", "calibration", replace_text("scale = [1.0023", "scale = [nan"),
         Bad("non-finite value")),
    Case("NaN/inf", "options", replace_text("rate_hz = 20.0", "rate_hz = inf"),
         Bad("rate_hz = inf is not a finite number")),
    # --- negative or zero accuracies
    *per_log("accuracy <= 0", rows("gnss", {3: {"hacc": "0"}, 6: {"hacc": "-1"}}),
             Skips({HACC: 2}), nmea=Skips({HACC: 2}, "file")),
    Case("accuracy <= 0", "photo", exif(gps_accuracy_m=0.0),
         Warns("GPSHPositioningError = 0 is not a positive number", "gps_accuracy_m")),
    Case("value = 0", "calibration", replace_text("scale = [1.0023", "scale = [0.0"),
         Bad("outside 0.5 <= scale <= 2.0")),
    Case("value = 0", "options", replace_text("kernels = 5", "kernels = 0"),
         Bad("kernels = 0 is out of range")),
    Case("value < 0", "calibration", replace_text("offset_rad_s = [0.0019", "offset_rad_s = [-9"),
         Bad(r"outside \|offset\| <= 0.5 rad/s")),
    Case("value < 0", "options", replace_text("rate_hz = 20.0", "rate_hz = -1.0"),
         Bad("rate_hz = -1.0 is out of range: 0 < rate_hz")),
    # --- lat/lon (0, 0)
    *per_log("lat/lon (0, 0)", rows("gnss", {4: {"lat": "0", "lon": "0"}}),
             Skips({"lat/lon (0, 0): no fix": 1}),
             nmea=Skips({"lat/lon (0, 0): no fix": 1}, "file")),
    Case("lat/lon (0, 0)", "photo", exif(lat_deg=0.0, lon_deg=0.0),
         Warns(r"GPS position is \(0, 0\)", "lat_deg")),
    # --- timestamps reversed, duplicated, in 1970, in 2100
    *per_log("time reversed", reverse_first("gnss", 4), Skips({"time goes backwards": 3}),
             nmea=Skips({"time goes backwards": 3}, "file")),
    *per_log("rows duplicated", duplicate("gnss", [2, 5, 7]), Skips({"duplicate row": 3}, kept=0),
             nmea=Skips({"duplicate row": 3}, "file", kept=0)),
    *per_log("time repeated", repeat_time("gnss", 4), Skips({"repeated timestamp": 1}),
             nmea=Skips({"repeated timestamp": 1}, "file")),
    *per_log("time in 1970", times("gnss", {2: 5.0, 3: 6.0}), Skips({TIME_RANGE: 2}),
             nmea=Skips({TIME_RANGE: 2}, "file")),
    *per_log("time in 2100", times("gnss", {2: 4.2e9, 3: 4.2e9 + 1.0}), Skips({TIME_RANGE: 2}),
             only=tuple(r for r in LOG_READERS if r != "nmea")),  # NMEA years have 2 digits
    Case("time in 1970", "photo", exif(capture_time=datetime(1970, 1, 1, 0, 0, 5, tzinfo=UTC)),
         Warns("gives the year 1970, outside 1980..2100", "time_unix_s", count=3)),
    Case("time in 2100", "photo", exif(capture_time=datetime(2100, 6, 1, tzinfo=UTC)),
         Warns("gives the year 2100, outside 1980..2100", "time_unix_s", count=3)),
    # --- absurd values
    *per_log("a > 1000 g", rows("accel", {3: {"x": "2e4"}, 4: {"x": "-1.5e4"},
                                            7: {"x": "1e300"}}),
             Skips({"norm > 1000 g": 3}, "accel", "accelerometer"),
             only=("sl-folder", "sl-zip", "sl-json", "phyphox", "gnsslogger")),
    *per_log("height 1e6 m", rows("gnss", {3: {"h": "1e6"}}), Skips({HEIGHT: 1}),
             nmea=Skips({HEIGHT: 1}, "file")),
    Case("a > 1000 g", "photo",
         exif(image_description={"MAPAccelerometerVector": {"x": 5000.0, "y": 0.0, "z": 0.0}}),
         Warns("beyond 1000 g", "accel_device_g")),
    Case("a > 1000 g", "calibration", replace_text("offset_m_s2 = [0.1149", "offset_m_s2 = [1e4"),
         Bad(r"outside \|offset\| <= 5.0 m/s\^2")),
    Case("a > 1000 g", "options", replace_text("threads = 2", "threads = 100000"),
         Bad("threads = 100000 is out of range")),
    # --- numbers too long for a float or an int conversion, nesting too deep
    Case("huge integer", "sl-folder", rows("gnss", {2: {"time": "9" * 400}}), Skips({NAN: 1})),
    Case("huge integer", "sl-json", on_file(lambda b: b[:-1] + b", " + b"9" * 5000 + b"]"),
         Bad("unreadable JSON")),
    Case("huge integer", "calibration", replace_text("scale = [1.0023", "scale = [" + "9" * 400),
         Bad("non-finite value")),
    Case("huge integer", "options", replace_text("threads = 2", "threads = " + "9" * 400),
         Bad("is too large")),
    Case("integer of 5000 digits", "options",
         replace_text("threads = 2", "threads = " + "9" * 5000), Bad("not valid TOML")),
    Case("nested 100000 deep", "sl-json", replaced(b"[" * 100_000), Bad("nested too deeply")),
    Case("nested 100000 deep", "gpx",
         replaced(b"<gpx>" + b"<a>" * 100_000 + b"</a>" * 100_000 + b"</gpx>"),
         Bad("no track points")),
    Case("nested 100000 deep", "calibration", replaced(b"a = " + b"[" * 100_000),
         Bad("nested too deeply")),
    Case("nested 100000 deep", "options", replaced(b"a = " + b"[" * 100_000),
         Bad("nested too deeply")),
    # --- zips: entries leaving the folder, bombs
    Case("zip entry ../", "sl-zip", zip_entry("../evil.csv"), Bad("outside the archive")),
    Case("zip entry ../", "phyphox-zip", zip_entry("meta/../../evil.csv"),
         Bad("outside the archive")),
    Case("zip entry /abs", "sl-zip", zip_entry("/etc/evil.csv"), Bad("outside the archive")),
    Case("zip entry /abs", "phyphox-zip", zip_entry("C:/evil.csv"), Bad("outside the archive")),
    Case("zip bomb", "sl-zip", zip_bomb(A), Bad("zip bomb")),
    Case("zip bomb", "phyphox-zip", zip_bomb("Accelerometer.csv"), Bad("zip bomb")),
    Case("zip bomb, sizes lie", "sl-zip", zip_sizes_lie(A),
         Bad(f"{A}: cannot decompress the entry \\(Bad CRC-32")),
    Case("zip bomb, sizes lie", "phyphox-zip", zip_sizes_lie("Accelerometer.csv"),
         Bad(r"Accelerometer.csv: cannot decompress the entry \(Bad CRC-32")),
    # --- a photo folder with non-images
    Case("non-images", "photo-folder",
         add_files({"README.txt": b"photos of the street\n", "renamed.jpg": b"not a jpeg\n",
                    "empty.png": b"", "masks": None, "track.gpx": ri.gpx_text([]).encode()}),
         Listed(1, 5)),
    Case("non-images", "photo", replaced(b"# my notes\n"), Bad("not a JPEG, PNG or TIFF")),
]


# ----------------------------------------------------------------------------- checks
def read_with_deadline(read: Callable[[Path], Any], path: Path) -> Any:
    """`read(path)`: its result or its FusemapError; any other exception fails the case."""
    try:
        with ri.deadline(CASE_DEADLINE_S):
            return read(path)
    except FusemapError as e:
        return e
    except ri.Hang as e:
        pytest.fail(f"{path}: {e}")
    except Exception as e:  # noqa: BLE001 - the point of the table
        pytest.fail(f"{path}: {type(e).__name__} escaped the reader: {e}")


def _stream_len(log: SensorLog, name: str) -> int:
    s = getattr(log, name)
    return 0 if s is None else len(s)


def check_bad(got: Any, expect: Bad, sample: ri.Sample) -> None:
    assert isinstance(got, BadInputError), f"expected BadInputError, got {got!r}"
    text = str(got)
    assert "\n" not in text and text == " ".join(text.split()), text
    assert re.search(expect.match, text), text
    assert (expect.names or sample.path.name) in text, text
    assert got.fix and text.endswith("; " + got.fix), text  # says what to do
    if expect.row is not None:
        assert got.row == expect.row, text


def check_skips(got: Any, expect: Skips, sample: ri.Sample, base: SensorLog) -> None:
    assert isinstance(got, SensorLog), f"expected a log, got {got!r}"
    label = sample.label(expect.table)
    delta = {k: got.rejected.get(k, 0) - base.rejected.get(k, 0)
             for k in set(got.rejected) | set(base.rejected)}
    assert {k: v for k, v in delta.items() if v} == \
        {f"{label}: {reason}": n for reason, n in expect.counts.items()}
    kept = -sum(expect.counts.values()) if expect.kept is None else expect.kept
    assert _stream_len(got, expect.stream) == _stream_len(base, expect.stream) + kept


def check_warns(got: Any, expect: Warns, base: PhotoMeta) -> None:
    assert isinstance(got, PhotoMeta), f"expected photo metadata, got {got!r}"
    hits = [w for w in got.warnings if re.search(expect.match, w)]
    assert len(hits) == expect.count, got.warnings
    assert not [w for w in base.warnings if re.search(expect.match, w)]
    assert all("\n" not in w for w in got.warnings)
    if expect.unset is not None:
        assert getattr(base, expect.unset) is not None
        assert getattr(got, expect.unset) is None


def check_listed(got: Any, expect: Listed) -> None:
    assert isinstance(got, tuple), f"expected (photos, skipped), got {got!r}"
    photos, skipped = got
    assert len(photos) == expect.photos and len(skipped) == expect.skipped, got
    assert all(re.search(expect.match, s) and "\n" not in s for s in skipped), skipped
    assert all(s.encode("utf-8") for s in skipped)  # printable: no lone surrogates


@pytest.mark.parametrize("case", TABLE, ids=[c.id for c in TABLE])
def test_corruption_table(case: Case, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    reader = READERS[case.reader]
    root = tmp_path / "input"
    root.mkdir()
    base = read_with_deadline(reader.read, reader.build(root).pack())
    assert not isinstance(base, FusemapError), f"the pristine input fails: {base}"
    shutil.rmtree(root)
    root.mkdir()  # the same paths again, so that labels match the pristine read's
    sample = reader.build(root)
    case.corrupt(sample)
    with caplog.at_level(logging.WARNING):
        got = read_with_deadline(reader.read, sample.pack())
    e = case.expect
    if isinstance(e, Bad):
        check_bad(got, e, sample)
    elif isinstance(e, Skips):
        check_skips(got, e, sample, base)
    elif isinstance(e, Warns):
        check_warns(got, e, base)
    elif isinstance(e, Listed):
        check_listed(got, e)
    else:
        assert not isinstance(got, FusemapError) and e.check(got), (e.what, got)
        if case.reader == "calibration":
            assert "identity" in caplog.text  # an empty calibration file is not silent


def test_table_covers_every_reader_and_row() -> None:
    readers = {c.reader for c in TABLE}
    assert readers == set(READERS)
    rows_of = {r: {c.row for c in TABLE if c.reader == r} for r in readers}
    for r in LOG_READERS:
        assert {"empty file", "truncated", "binary garbage", "wrong header", "non-UTF-8",
                "NaN/inf", "accuracy <= 0", "lat/lon (0, 0)", "time reversed",
                "rows duplicated", "time in 1970"} <= rows_of[r], r
    assert len({c.id for c in TABLE}) == len(TABLE)  # every row reads on its own


# ----------------------------------------------------------------------------- CLI rows
def fusemap_command() -> list[str]:
    script = Path(sys.executable).with_name("fusemap")
    return [str(script)] if script.exists() else [sys.executable, "-m", "cli"]


def project_with_log(root: Path) -> Path:
    project = root / "project"
    shutil.copytree(ri.sensorlogger_folder(root).path, project / "sensors")
    return project


def only_corrupt_zip(root: Path) -> Path:
    project = root / "project"
    (project / "sensors").mkdir(parents=True)
    (project / "sensors" / "recording.zip").write_bytes(b"PK\x03\x04" + GARBAGE)
    return project


def only_log_binary_location(root: Path) -> Path:
    project = project_with_log(root)
    (project / "sensors" / S).write_bytes(GARBAGE)
    return project


def with_file(name: str, text: str) -> Callable[[Path], Path]:
    def make(root: Path) -> Path:
        project = project_with_log(root)
        (project / name).write_text(text, encoding="utf-8")
        return project
    return make


def only_non_images(root: Path) -> Path:
    project = root / "project"
    images = project / "images"
    images.mkdir(parents=True)
    (images / "README.txt").write_text("photos of the street\n")
    (images / "renamed.jpg").write_text("not a jpeg\n")
    (images / "noise.png").write_bytes(GARBAGE)
    return project


CLI_TABLE = [
    # id                                  command  project                         names
    ("fuse, the only log a corrupt zip", "fuse", only_corrupt_zip, "recording.zip"),
    ("fuse, Location.csv binary", "fuse", only_log_binary_location, S),
    ("fuse, calibration.toml huge integer", "fuse",
     with_file("calibration.toml", "[gyroscope]\noffset_rad_s = [0, 0, " + "9" * 400 + "]\n"),
     "calibration.toml"),
    ("fuse, fusemap.toml kernels = 0", "fuse", with_file("fusemap.toml", "[fuse]\nkernels = 0\n"),
     "fusemap.toml"),
    ("fuse, fusemap.toml rate_hz = nan", "fuse",
     with_file("fusemap.toml", "[fuse]\nrate_hz = nan\n"), "fusemap.toml"),
    ("run, only non-images", "run", only_non_images, "images"),
]


@pytest.mark.parametrize(("command", "make", "names"), [c[1:] for c in CLI_TABLE],
                         ids=[c[0] for c in CLI_TABLE])
def test_cli_bad_input_exits_2(command: str, make: Callable[[Path], Path], names: str,
                               tmp_path: Path) -> None:
    project = make(tmp_path)
    r = subprocess.run([*fusemap_command(), "--quiet", command, str(project)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=CLI_DEADLINE_S)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"fusemap {command}: "), r.stderr
    assert names in lines[0] and "; " in lines[0], lines[0]
    assert not (project / "out" / "trajectory.csv").exists()


def test_cli_bad_input_without_quiet(tmp_path: Path) -> None:
    """Without --quiet the progress lines come first; the message is still the last line."""
    project = only_corrupt_zip(tmp_path)
    r = subprocess.run([*fusemap_command(), "fuse", str(project)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=CLI_DEADLINE_S)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.splitlines()
    assert lines[-1].startswith("fusemap fuse: ") and "recording.zip" in lines[-1]
    assert sum(ln.count("recording.zip") for ln in lines) == 1, r.stderr  # said once
