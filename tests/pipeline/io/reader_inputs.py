"""Small, valid inputs for every reader, and editors that change their rows by meaning.

Used by test_corruption.py and test_properties.py.  Each `Sample` is written into a folder: a
Sensor Logger export (folder, zip, JSON) made by `write_sensor_logger`, the real phyphox and
GnssLogger samples of tests/data/real, GPX and NMEA tracks of the same fixes, a real Lund photo
with phone EXIF written by `write_photo_exif`, a calibration.toml and a fusemap.toml.  A
`RowTable` holds the rows of one file as dicts of the format's own fields and knows the format's
names for the fields a corruption changes (time, lat, lon, hacc, h, x), so one corruption (say,
"rows 2 and 3 in 1970") applies to every format.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import signal
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import GnssFixes, SensorLog, Vector3Stream, write_sensor_logger
from pipeline.stages.calibrate import TABLE2, Calibration, write_calibration

REAL = Path(__file__).resolve().parents[2] / "data" / "real"
LUND_PHOTO = REAL / "mapillary_lund" / "01.jpg"
PHYPHOX = REAL / "phyphox_indoor_walk"
GNSSLOGGER = REAL / "gnsslogger_pixel_sample" / "gnss_log_pixel7.txt"

T0 = 1_700_000_000.0  # 2023-11-14T22:13:20Z: the synthetic log's start
G0 = 9.80665
N_FIXES = 10  # fixes of the synthetic log, 1 Hz
#: phyphox's experiment time 0 is this UNIX time (meta/time.csv written beside the real sample)
PHYPHOX_START = T0
#: data rows kept of the real phyphox sensor files (the real Location.csv is kept whole)
PHYPHOX_ROWS = 400


def synthetic_log(seed: int = 7, duration_s: float = 10.0) -> SensorLog:
    """A small phone log in the data model's units: a phone held still, GNSS at 1 Hz."""
    rng = np.random.default_rng(seed)

    def times(rate_hz: float, offset_s: float) -> np.ndarray:
        return T0 + offset_s + np.arange(int(duration_s * rate_hz)) / rate_hz

    ta, tg, tw, tm = times(20.0, 0.0), times(10.0, 0.001), times(20.0, 0.003), times(10.0, 0.005)
    grav = np.tile([0.3, 1.1, G0], (tg.size, 1))
    grav *= G0 / np.linalg.norm(grav, axis=1, keepdims=True)
    accel = np.column_stack([np.interp(ta, tg, grav[:, k]) for k in range(3)]) \
        + rng.normal(0.0, 0.05, (ta.size, 3))
    tf = T0 + 0.5 + np.arange(N_FIXES, dtype=float)
    n = tf.size
    gnss = GnssFixes(tf, 55.7 + rng.normal(0, 1e-5, n), 13.19 + rng.normal(0, 1e-5, n),
                     60.0 + rng.normal(0, 0.5, n), rng.uniform(3.0, 5.0, n),
                     rng.uniform(4.0, 6.0, n), np.full(n, 0.1), np.full(n, 90.0), "synthetic")
    tq = times(5.0, 0.002)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (tq.size, 1))
    return SensorLog(
        "synthetic",
        accelerometer=Vector3Stream("accelerometer", ta, accel, "m/s^2", "synthetic"),
        gyroscope=Vector3Stream("gyroscope", tw, rng.normal(0.0, 0.01, (tw.size, 3)), "rad/s",
                                "synthetic"),
        magnetometer=Vector3Stream("magnetometer", tm, np.array([20.0, -5.0, -35.0])
                                   + rng.normal(0.0, 0.3, (tm.size, 3)), "uT", "synthetic"),
        gravity=Vector3Stream("gravity", tg, grav, "m/s^2", "synthetic"),
        gnss=gnss, orientation_t_s=tq, orientation_wxyz=q,
        metadata={"device": "Pixel 7", "timezone": "Europe/Stockholm"}, source="synthetic")


def zip_dir(folder: Path, dest: Path, method: int = zipfile.ZIP_DEFLATED) -> Path:
    """`folder`'s files in a zip at `dest` (names relative to `folder`)."""
    with zipfile.ZipFile(dest, "w", method) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(folder).as_posix())
    return dest


def json_records(folder: Path) -> list[dict[str, Any]]:
    """Sensor Logger's JSON export of the CSVs in `folder`: a record per row, values as strings
    (as the app writes them), "sensor" named like the file."""
    records: list[dict[str, Any]] = []
    for p in sorted(folder.glob("*.csv")):
        with p.open(newline="") as f:
            records += [{"sensor": p.stem, **row} for row in csv.DictReader(f)]
    return records


# ----------------------------------------------------------------------------- row editing
@dataclass
class RowTable:
    """The rows of one file (or of one row type in it) as dicts of the format's own fields.

    `fields` maps a meaning (time, lat, lon, hacc, h, x) to the format's field; `time_text`
    writes UNIX seconds as the format does; `save(rows)` writes the rows back into the file.
    `label` is how the reader names these rows in `SensorLog.rejected`.
    """

    label: str
    rows: list[dict[str, str]]
    fields: dict[str, str]
    time_text: Callable[[float], str]
    save: Callable[[list[dict[str, str]]], None]

    def set(self, i: int, meaning: str, text: str) -> None:
        self.rows[i][self.fields[meaning]] = text

    def set_time(self, i: int, unix_s: float) -> None:
        self.set(i, "time", self.time_text(unix_s))

    def write(self) -> None:
        self.save(self.rows)


def _csv_table(path: Path, label: str, fields: dict[str, str],
               time_text: Callable[[float], str]) -> RowTable:
    text = path.read_text(encoding="utf-8")
    reader = csv.reader(io.StringIO(text))
    header = next(reader)
    rows = [dict(zip(header, r, strict=True)) for r in reader if r]

    def save(rows: list[dict[str, str]]) -> None:
        out = io.StringIO()
        w = csv.writer(out, lineterminator="\n")
        w.writerow(header)
        w.writerows([[r[c] for c in header] for r in rows])
        path.write_text(out.getvalue(), encoding="utf-8")

    return RowTable(label, rows, fields, time_text, save)


def _ns(unix_s: float) -> str:
    return str(round(unix_s * 1e9))


_SL_FIX_FIELDS = {"time": "time", "lat": "latitude", "lon": "longitude",
                  "hacc": "horizontalAccuracy", "h": "altitude"}
_SL_VECTOR_FIELDS = {"time": "time", "x": "x"}


# ----------------------------------------------------------------------------- samples
@dataclass
class Sample:
    """One reader's input: `path` is what the reader is given; `files` are the files a
    whole-file corruption may hit (by name), `main` the default one; `tables` the row editors
    ("gnss", "accel", "mag").  `pack()` finishes the input after corruption (zips a folder),
    then runs `after_pack`."""

    path: Path
    files: dict[str, Path]
    main: str
    tables: dict[str, RowTable] = field(default_factory=dict)
    pack_folder: Path | None = None  # zipped into `path` by pack()
    after_pack: list[Callable[[Sample], None]] = field(default_factory=list)

    def file(self, name: str | None = None) -> Path:
        return self.files[name or self.main]

    def pack(self) -> Path:
        if self.pack_folder is not None:
            zip_dir(self.pack_folder, self.path)
        for f in self.after_pack:
            f(self)
        return self.path

    def label(self, table: str) -> str:
        """How `SensorLog.rejected` names the rows of `table`, or ("file") of the whole input."""
        return str(self.path) if table == "file" else self.tables[table].label


def sensorlogger_folder(root: Path, zipped: bool = False) -> Sample:
    """A Sensor Logger export (Android files and headers) of `synthetic_log`, as a folder or
    as a zip of it (then rows are edited in the folder and `pack()` zips it)."""
    folder = root / "Recording"
    write_sensor_logger(synthetic_log(), folder)
    files = {p.name: p for p in folder.iterdir()}
    path = root / "Recording.zip" if zipped else folder
    prefix = f"{path}:" if zipped else f"{folder}/"
    tables = {
        "gnss": _csv_table(files["Location.csv"], prefix + "Location.csv", _SL_FIX_FIELDS, _ns),
        "accel": _csv_table(files["TotalAcceleration.csv"], prefix + "TotalAcceleration.csv",
                            _SL_VECTOR_FIELDS, _ns),
    }
    return Sample(path, files, "Location.csv", tables, pack_folder=folder if zipped else None)


def sensorlogger_json(root: Path) -> Sample:
    """Sensor Logger's JSON export of the same recording."""
    src = root / "csv"
    write_sensor_logger(synthetic_log(), src)
    records = json_records(src)
    path = root / "recording.json"

    def table(sensor: str, fields: dict[str, str]) -> RowTable:
        def save(rows: list[dict[str, str]]) -> None:
            others = [r for r in records if r["sensor"] != sensor]
            records[:] = others + [{"sensor": sensor, **r} for r in rows]
            path.write_text(json.dumps(records), encoding="utf-8")
        rows = [{k: v for k, v in r.items() if k != "sensor"} for r in records
                if r["sensor"] == sensor]
        return RowTable(f"{path} [{sensor}]", rows, fields, _ns, save)

    path.write_text(json.dumps(records), encoding="utf-8")
    return Sample(path, {path.name: path}, path.name,
                  {"gnss": table("Location", _SL_FIX_FIELDS),
                   "accel": table("TotalAcceleration", _SL_VECTOR_FIELDS)})


def _phyphox_time(unix_s: float) -> str:
    return f"{unix_s - PHYPHOX_START:.9E}"


def phyphox_folder(root: Path, zipped: bool = False, rows: int = PHYPHOX_ROWS) -> Sample:
    """The real phyphox export (sensor files cut to `rows` rows), with a meta/time.csv that
    puts experiment time 0 at `PHYPHOX_START` so its times are UTC."""
    folder = root / "phyphox"
    (folder / "meta").mkdir(parents=True)
    for p in sorted(PHYPHOX.glob("*.csv")):
        lines = p.read_bytes().splitlines(keepends=True)
        keep = lines if p.name == "Location.csv" else lines[:rows + 1]
        (folder / p.name).write_bytes(b"".join(keep))
    (folder / "meta" / "time.csv").write_text(
        '"event","experiment time","system time","system time text"\n'
        f'"START",0.000000000E0,{PHYPHOX_START:.9E},"2023-11-14 22:13:20.000 UTC+00:00"\n',
        encoding="utf-8")
    files = {p.name: p for p in folder.glob("*.csv")}
    path = root / "phyphox.zip" if zipped else folder
    prefix = f"{path}:" if zipped else f"{folder}/"
    fix_fields = {"time": "Time (s)", "lat": "Latitude (°)", "lon": "Longitude (°)",
                  "hacc": "Horizontal Accuracy (m)", "h": "Height (m)"}
    tables = {
        "gnss": _csv_table(files["Location.csv"], prefix + "Location.csv", fix_fields,
                           _phyphox_time),
        "accel": _csv_table(files["Accelerometer.csv"], prefix + "Accelerometer.csv",
                            {"time": "Time (s)", "x": "X (m/s^2)"}, _phyphox_time),
    }
    return Sample(path, files, "Location.csv", tables, pack_folder=folder if zipped else None)


def gnsslogger_text(rows_per_kind: int | None = None) -> bytes:
    """The real GnssLogger log; with `rows_per_kind`, only the first rows of each row type
    (every '#' line kept)."""
    data = GNSSLOGGER.read_bytes()
    if rows_per_kind is None:
        return data
    seen: dict[bytes, int] = {}
    out = []
    for ln in data.splitlines(keepends=True):
        kind = ln.split(b",", 1)[0]
        if not ln.startswith(b"#"):
            seen[kind] = seen.get(kind, 0) + 1
            if seen[kind] > rows_per_kind:
                continue
        out.append(ln)
    return b"".join(out)


def gnsslogger(root: Path) -> Sample:
    """The real GnssLogger log; tables: its GPS fixes, UncalAccel and UncalMag rows."""
    path = root / "gnss_log.txt"
    path.write_bytes(gnsslogger_text())
    lines = path.read_text(encoding="utf-8").splitlines()
    decl = {ln[2:].split(",", 1)[0]: ln[2:].split(",") for ln in lines if ln.startswith("# ")
            and "," in ln}

    def table(kind: str, fields: dict[str, str], keep: Callable[[dict[str, str]], bool],
              time_text: Callable[[float], str]) -> RowTable:
        header = decl[kind]
        at = [i for i, ln in enumerate(lines) if ln.split(",", 1)[0] == kind
              and keep(dict(zip(header, ln.split(","), strict=False)))]

        def save(rows: list[dict[str, str]]) -> None:
            others = [ln for i, ln in enumerate(lines) if i not in set(at)]
            new = [",".join(r.get(c, "") for c in header) for r in rows]
            path.write_text("\n".join(others[:at[0]] + new + others[at[0]:]) + "\n",
                            encoding="utf-8")
        rows = [dict(zip(header, lines[i].split(","), strict=False)) for i in at]
        return RowTable(f"{path} [{kind}]", rows, fields, time_text, save)

    def ms(unix_s: float) -> str:
        return str(round(unix_s * 1000))

    tables = {
        "gnss": table("Fix", {"time": "UnixTimeMillis", "lat": "LatitudeDegrees",
                              "lon": "LongitudeDegrees", "hacc": "AccuracyMeters",
                              "h": "AltitudeMeters"}, lambda r: r.get("Provider") == "GPS", ms),
        "accel": table("UncalAccel", {"time": "utcTimeMillis", "x": "UncalAccelXMps2"},
                       lambda r: True, ms),
        "mag": table("UncalMag", {"time": "utcTimeMillis", "x": "UncalMagXMicroT"},
                     lambda r: True, ms),
    }
    return Sample(path, {path.name: path}, path.name, tables)


def _fix_rows() -> list[dict[str, str]]:
    """The synthetic log's fixes as text fields: UNIX time, lat, lon, hdop, height."""
    g = synthetic_log().gnss
    assert g is not None
    return [{"time": repr(float(t)), "lat": f"{lat:.8f}", "lon": f"{lon:.8f}", "hdop": "0.8",
             "h": f"{h:.3f}"} for t, lat, lon, h in zip(g.t_s, g.lat_deg, g.lon_deg, g.h_m,
                                                        strict=True)]


def _iso(unix_s: float) -> str:
    return datetime.fromtimestamp(unix_s, UTC).isoformat(timespec="milliseconds")


def gpx_text(rows: list[dict[str, str]]) -> str:
    pts = "\n".join(
        f'   <trkpt lat="{r["lat"]}" lon="{r["lon"]}"><ele>{r["h"]}</ele>'
        f'<time>{_iso(float(r["time"])) if _is_number(r["time"]) else r["time"]}</time>'
        f'<hdop>{r["hdop"]}</hdop></trkpt>' for r in rows)
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<gpx version="1.1" creator="fusemap tests" xmlns="http://www.topografix.com/GPX/1/1">'
            f"\n <trk><name>walk</name><trkseg>\n{pts}\n </trkseg></trk>\n</gpx>\n")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def nmea_sentence(body: str) -> str:
    check = 0
    for ch in body:
        check ^= ord(ch)
    return f"${body}*{check:02X}"


def _nmea_angle(text: str, deg_digits: int, hemis: str) -> tuple[str, str]:
    try:
        v = float(text)
    except ValueError:
        return text, hemis[0]
    if not math.isfinite(v):
        return text, hemis[0]
    a = abs(v)
    d = int(a)
    return f"{d:0{deg_digits}d}{(a - d) * 60:07.4f}", hemis[1] if v < 0 else hemis[0]


def nmea_text(rows: list[dict[str, str]]) -> str:
    """A GGA + RMC pair per fix; a field that is not a finite number is written as it is."""
    out = []
    for r in rows:
        t = datetime.fromtimestamp(float(r["time"]), UTC)
        tod = f"{t:%H%M%S}.{t.microsecond // 10_000:02d}"
        lat, ns = _nmea_angle(r["lat"], 2, "NS")
        lon, ew = _nmea_angle(r["lon"], 3, "EW")
        out.append(nmea_sentence(f"GPGGA,{tod},{lat},{ns},{lon},{ew},1,08,{r['hdop']},"
                                 f"{r['h']},M,0.0,M,,"))
        out.append(nmea_sentence(f"GPRMC,{tod},A,{lat},{ns},{lon},{ew},000.2,090.0,"
                                 f"{t:%d%m%y},,,A"))
    return "\r\n".join(out) + "\r\n"


_TRACK_FIELDS = {"time": "time", "lat": "lat", "lon": "lon", "hacc": "hdop", "h": "h"}


def _track(root: Path, name: str, render: Callable[[list[dict[str, str]]], str]) -> Sample:
    path = root / name

    def save(rows: list[dict[str, str]]) -> None:
        path.write_text(render(rows), encoding="utf-8")

    table = RowTable(str(path), _fix_rows(), _TRACK_FIELDS, repr, save)
    table.write()
    return Sample(path, {name: path}, name, {"gnss": table})


def gpx(root: Path) -> Sample:
    """A GPX 1.1 track of the synthetic fixes (hdop 0.8: 4 m accuracy)."""
    return _track(root, "track.gpx", gpx_text)


def nmea(root: Path) -> Sample:
    """NMEA 0183 GGA + RMC pairs of the synthetic fixes."""
    return _track(root, "track.nmea", nmea_text)


# ----------------------------------------------------------------------------- photos
PHOTO_EXIF: dict[str, Any] = dict(
    lat_deg=55.7001, lon_deg=13.1902, alt_m=20.5, gps_accuracy_m=5.0,
    capture_time=datetime.fromtimestamp(T0, timezone(timedelta(hours=1))), orientation=1,
    focal_length_mm=4.25, focal_length_35mm=26.0, make="Apple", model="iPhone 12",
    compass_deg=90.0, image_description={"MAPAccelerometerVector": {"x": 0.0, "y": -1.0,
                                                                    "z": 0.0}})


def photo(root: Path, name: str = "photo.jpg", **changes: Any) -> Sample:
    """A real Lund photo with the EXIF a phone writes (`PHOTO_EXIF`, with `changes`)."""
    from pipeline.photos import write_photo_exif

    path = root / name
    write_photo_exif(LUND_PHOTO, path, **{**PHOTO_EXIF, **changes})
    return Sample(path, {name: path}, name)


def photo_folder(root: Path) -> Sample:
    """An images/ folder holding one real photo."""
    folder = root / "images"
    folder.mkdir()
    shutil.copy(LUND_PHOTO, folder / "01.jpg")
    return Sample(folder, {"01.jpg": folder / "01.jpg"}, "01.jpg")


# ----------------------------------------------------------------------------- TOML files
def calibration_file(root: Path) -> Sample:
    """A calibration.toml as `write_calibration` writes it (Table 2 values plus a camera)."""
    path = root / "calibration.toml"
    cal = Calibration(TABLE2.accel_scale, TABLE2.accel_offset_m_s2, TABLE2.gyro_offset_rad_s,
                      camera_from_device=np.diag([1.0, -1.0, -1.0]), time_offset_s=0.25)
    write_calibration(cal, path)
    return Sample(path, {path.name: path}, path.name)


OPTIONS_TOML = """\
# fusemap options
[fuse]
mode = "default"
rate_hz = 20.0
threads = 2
kernels = 5

[sfm]
max_image_size = 1024
seed = 0
"""


def options_file(root: Path) -> Sample:
    path = root / "fusemap.toml"
    path.write_text(OPTIONS_TOML, encoding="utf-8")
    return Sample(path, {path.name: path}, path.name)


def read_options(path: Path) -> dict[str, Any]:
    """fusemap.toml as the commands read it: the sections applied to the stages' options."""
    from pipeline.options import apply_section, read_options_file
    from pipeline.stages.fuse import FuseOptions
    from pipeline.stages.sfm_options import SfmOptions

    sections = read_options_file(path)
    return {name: apply_section(cls(), sections.get(name), path, name)
            for name, cls in (("fuse", FuseOptions), ("sfm", SfmOptions))}


# --- a deadline for every case ---------------------------------------------------------------

class Hang(BaseException):
    """Raised by the alarm; a BaseException so that no reader's except clause swallows it."""


@contextmanager
def deadline(seconds: float) -> Iterator[None]:
    def on_alarm(signum: int, frame: Any) -> None:
        raise Hang(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)
