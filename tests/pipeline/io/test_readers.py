"""Sensor-log readers: round trips, detection from content, real samples, bad input."""

from __future__ import annotations

import csv
import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import BadInputError, FusemapError
from pipeline.io import (
    GnssFixes,
    SensorLog,
    Vector3Stream,
    ZipLimits,
    read_log,
    read_logs,
    write_sensor_logger,
)

REPO_REAL = Path(__file__).resolve().parents[2] / "data" / "real"
SHARED_REAL = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real"

time_atol_s = 1e-9  # Sensor Logger stores ns; float64 seconds must come back unchanged
value_atol = 1e-9
g0 = 9.80665


def real_sample(name: str) -> Path:
    """A real sample: the repo's copy (CI has only the repo), else the shared data set."""
    for root in (REPO_REAL, SHARED_REAL):
        if (root / name).exists():
            return root / name
    pytest.skip(f"real sample {name} not available")


# ----------------------------------------------------------------------------- fixtures
def make_log(rng: np.random.Generator, t0: float = 1_700_000_000.25) -> SensorLog:
    """A small synthetic phone log in the data model's units."""
    n = 400
    ta = t0 + np.arange(n) * 0.01 + rng.uniform(0.0, 1e-3, n)
    tg = np.linspace(ta[0] - 1e-3, ta[-1] + 1e-3, 200)
    up = np.column_stack([0.1 * np.sin(tg), 0.2 * np.cos(tg), np.ones_like(tg)])
    grav = g0 * up / np.linalg.norm(up, axis=1, keepdims=True)
    g_at = np.column_stack([np.interp(ta, tg, grav[:, k]) for k in range(3)])
    accel = g_at + rng.normal(0.0, 0.3, (n, 3))
    tw = t0 + 0.003 + np.arange(n) * 0.01
    gyro = rng.normal(0.0, 0.2, (n, 3))
    tm = t0 + 0.005 + np.arange(n // 2) * 0.02
    mag = np.array([20.0, -5.0, -35.0]) + rng.normal(0.0, 0.5, (n // 2, 3))
    tf = t0 + np.arange(5) * 1.0 + 0.5
    gnss = GnssFixes(tf, 47.3769 + rng.normal(0, 1e-5, 5), 8.5417 + rng.normal(0, 1e-5, 5),
                     450.0 + rng.normal(0, 1.0, 5), rng.uniform(3.0, 5.0, 5),
                     np.array([4.0, np.nan, 5.0, 6.0, 4.5]),
                     np.array([1.2, 1.3, np.nan, 1.1, 1.0]),
                     np.array([10.0, np.nan, 12.5, 359.5, 0.0]), "synthetic")
    tq = t0 + np.arange(40) * 0.05
    q = rng.normal(size=(40, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return SensorLog(
        "synthetic",
        accelerometer=Vector3Stream("accelerometer", ta, accel, "m/s^2", "synthetic"),
        gyroscope=Vector3Stream("gyroscope", tw, gyro, "rad/s", "synthetic"),
        magnetometer=Vector3Stream("magnetometer", tm, mag, "uT", "synthetic"),
        gravity=Vector3Stream("gravity", tg, grav, "m/s^2", "synthetic"),
        gnss=gnss, orientation_t_s=tq, orientation_wxyz=q,
        metadata={"device": "Pixel 7", "timezone": "Europe/Zurich"}, source="synthetic")


def assert_same_log(a: SensorLog, b: SensorLog) -> None:
    for name in ("accelerometer", "gyroscope", "magnetometer", "gravity"):
        sa, sb = getattr(a, name), getattr(b, name)
        assert (sa is None) == (sb is None), name
        if sa is not None:
            assert sb.unit == sa.unit
            np.testing.assert_allclose(sb.t_s, sa.t_s, rtol=0, atol=time_atol_s, err_msg=name)
            np.testing.assert_allclose(sb.xyz, sa.xyz, rtol=0, atol=value_atol, err_msg=name)
    assert (a.gnss is None) == (b.gnss is None)
    if a.gnss is not None:
        np.testing.assert_allclose(b.gnss.t_s, a.gnss.t_s, rtol=0, atol=time_atol_s)
        for f in ("lat_deg", "lon_deg", "h_m", "horizontal_accuracy_m", "vertical_accuracy_m",
                  "speed_m_s", "bearing_deg"):
            np.testing.assert_allclose(getattr(b.gnss, f), getattr(a.gnss, f), rtol=0,
                                       atol=value_atol, err_msg=f)
    if a.orientation_t_s is not None:
        np.testing.assert_allclose(b.orientation_t_s, a.orientation_t_s, rtol=0,
                                   atol=time_atol_s)
        np.testing.assert_allclose(b.orientation_wxyz, a.orientation_wxyz, rtol=0,
                                   atol=value_atol)


@pytest.fixture
def sl_log(rng: np.random.Generator) -> SensorLog:
    return make_log(rng)


@pytest.fixture
def sl_folder(tmp_path: Path, sl_log: SensorLog) -> Path:
    folder = tmp_path / "Recording"
    write_sensor_logger(sl_log, folder)
    return folder


def zip_folder(folder: Path, dest: Path, prefix: str = "") -> Path:
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, prefix + p.relative_to(folder).as_posix())
    return dest


def edit_csv(path: Path, edit) -> None:
    """Rewrite a CSV through `edit(header, rows) -> rows` (rows as dicts by column name)."""
    with path.open(newline="") as f:
        r = csv.DictReader(f)
        header = list(r.fieldnames or [])
        rows = list(r)
    rows = edit(header, rows)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, header, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def nmea(body: str) -> str:
    check = 0
    for ch in body:
        check ^= ord(ch)
    return f"${body}*{check:02X}"


# ----------------------------------------------------------------------------- round trips
def test_sensor_logger_folder_round_trip(sl_folder: Path, sl_log: SensorLog):
    back = read_log(sl_folder)
    assert back.format == "sensorlogger"
    assert back.time_is_utc
    assert back.metadata["platform"] == "android"
    assert back.metadata["device"] == "Pixel 7"
    assert back.metadata["timezone"] == "Europe/Zurich"
    assert back.rejected == {}
    assert_same_log(sl_log, back)


def test_writer_uses_the_apps_files_and_headers(sl_folder: Path):
    first = {p.name: p.read_text().splitlines()[0] for p in sl_folder.iterdir()}
    zyx = "time,seconds_elapsed,z,y,x"
    for name in ("TotalAcceleration.csv", "Accelerometer.csv", "Gravity.csv", "Gyroscope.csv",
                 "Magnetometer.csv"):
        assert first[name] == zyx
    assert first["Location.csv"] == ("time,seconds_elapsed,bearingAccuracy,speedAccuracy,"
                                     "verticalAccuracy,horizontalAccuracy,speed,bearing,"
                                     "altitude,longitude,latitude")
    assert first["Orientation.csv"] == "time,seconds_elapsed,qz,qy,qx,qw,roll,pitch,yaw"
    assert first["Metadata.csv"].startswith("version,device name,recording epoch time")
    row = (sl_folder / "Gyroscope.csv").read_text().splitlines()[1].split(",")
    assert row[0].isdigit() and len(row[0]) == 19  # UNIX ns as an integer


@pytest.mark.parametrize("prefix", ["", "Recording_2023-11-14/"])
def test_sensor_logger_zip_round_trip(sl_folder: Path, sl_log: SensorLog, tmp_path: Path,
                                     prefix: str):
    z = zip_folder(sl_folder, tmp_path / "rec.zip", prefix)
    back = read_log(z)
    assert back.format == "sensorlogger"
    assert_same_log(sl_log, back)
    assert back.accelerometer is not None and "rec.zip:" in back.accelerometer.source


def test_sensor_logger_ios_signs(tmp_path: Path, rng: np.random.Generator):
    log = make_log(rng)
    write_sensor_logger(log, tmp_path / "ios", platform="ios")
    z_col = [float(ln.split(",")[2]) for ln in
             (tmp_path / "ios" / "TotalAcceleration.csv").read_text().splitlines()[1:]]
    assert np.mean(z_col) < -9.0  # iOS writes gravity along -z for a phone lying face up
    back = read_log(tmp_path / "ios")
    assert back.metadata["platform"] == "ios"
    assert_same_log(log, back)


def test_accelerometer_plus_gravity_when_no_total_acceleration(sl_folder: Path,
                                                               sl_log: SensorLog):
    (sl_folder / "TotalAcceleration.csv").unlink()
    back = read_log(sl_folder)
    assert_same_log(sl_log, back)


def test_accelerometer_without_gravity_is_refused(sl_folder: Path):
    (sl_folder / "TotalAcceleration.csv").unlink()
    (sl_folder / "Gravity.csv").unlink()
    with pytest.raises(BadInputError, match="TotalAcceleration") as e:
        read_log(sl_folder)
    assert e.value.path is not None and e.value.path.endswith("Accelerometer.csv")


def test_uncalibrated_is_used_only_without_calibrated(sl_folder: Path):
    gyro = sl_folder / "Gyroscope.csv"
    shutil.copy(gyro, sl_folder / "GyroscopeUncalibrated.csv")
    edit_csv(sl_folder / "GyroscopeUncalibrated.csv",
             lambda h, rows: [{**r, "x": str(float(r["x"]) + 0.5)} for r in rows])
    assert read_log(sl_folder).gyroscope.source.endswith("/Gyroscope.csv")
    gyro.unlink()
    back = read_log(sl_folder)
    assert back.gyroscope.source.endswith("GyroscopeUncalibrated.csv")


def sl_json_records(folder: Path) -> list[dict]:
    """Sensor Logger's JSON export of the CSVs in `folder`: one record per row, 'sensor' named
    like the file; Gyroscope values given as JSON numbers (the rest as strings, like the app)."""
    records: list[dict] = []
    for p in sorted(folder.glob("*.csv")):
        with p.open(newline="") as f:
            for row in csv.DictReader(f):
                rec: dict = {"sensor": p.stem, **row}
                if p.stem == "Gyroscope":
                    rec = {"sensor": p.stem, "time": int(row["time"]),
                           **{k: float(v) for k, v in row.items() if k != "time"}}
                records.append(rec)
    return records


def test_json_export_round_trip(sl_folder: Path, sl_log: SensorLog, tmp_path: Path):
    path = tmp_path / "recording.json"
    path.write_text(json.dumps(sl_json_records(sl_folder), indent=1))
    back = read_log(path)
    assert back.format == "sensorlogger-json"
    assert back.metadata["device"] == "Pixel 7"
    assert_same_log(sl_log, back)


GPX = """<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.1" creator="fusemap tests" xmlns="http://www.topografix.com/GPX/1/1">
 <trk><name>walk</name><trkseg>
  <trkpt lat="47.3769" lon="8.5417"><ele>408.5</ele><time>2023-06-01T10:00:00Z</time>
   <geoidheight>47.4</geoidheight><hdop>0.9</hdop></trkpt>
  <trkpt lat="47.37695" lon="8.54175"><ele>409.0</ele><time>2023-06-01T10:00:01.500Z</time>
   <geoidheight>47.4</geoidheight></trkpt>
  <trkpt lat="47.3770" lon="8.5418"><ele>409.5</ele><time>2023-06-01T12:00:02+02:00</time>
  </trkpt>
  <trkpt lat="0" lon="0"><ele>0</ele><time>2023-06-01T10:00:03Z</time></trkpt>
  <trkpt lat="47.3771" lon="8.5419"><ele>410</ele></trkpt>
 </trkseg></trk>
</gpx>
"""


def test_gpx(tmp_path: Path):
    p = tmp_path / "walk.gpx"
    p.write_text(GPX)
    log = read_log(p)
    assert log.format == "gpx"
    g = log.gnss
    t0 = 1685613600.0  # 2023-06-01T10:00:00Z
    np.testing.assert_allclose(g.t_s, [t0, t0 + 1.5, t0 + 2.0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(g.lat_deg, [47.3769, 47.37695, 47.3770])
    np.testing.assert_allclose(g.lon_deg, [8.5417, 8.54175, 8.5418])
    np.testing.assert_allclose(g.h_m, [408.5 + 47.4, 409.0 + 47.4, 409.5])  # ele + geoidheight
    np.testing.assert_allclose(g.horizontal_accuracy_m[:1], [0.9 * 5.0])
    assert np.isnan(g.horizontal_accuracy_m[1:]).all()
    assert log.rejected == {f"{p}: lat/lon (0, 0): no fix": 1,
                            f"{p}: missing or unreadable <time>": 1}


def test_gpx_with_a_dtd_is_refused(tmp_path: Path):
    p = tmp_path / "evil.gpx"
    p.write_text(GPX.replace("<gpx ", '<!DOCTYPE gpx [<!ENTITY a "aaaa">]>\n<gpx ', 1))
    with pytest.raises(BadInputError, match="DTD") as e:
        read_log(p)
    assert e.value.path == str(p)


NMEA_LINES = [
    nmea("GPGGA,235959.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
    nmea("GPRMC,235959.00,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"),
    nmea("GPGSV,1,1,01,05,40,083,46"),
    nmea("GPGGA,000000.00,4807.040,S,01131.002,W,2,08,1.2,546.0,M,46.9,M,,"),
    nmea("GPRMC,000000.00,A,4807.040,S,01131.002,W,010.0,090.0,240394,003.1,W"),
    nmea("GPGGA,000001.00,4807.041,N,01131.003,E,0,00,,,M,,M,,"),  # quality 0: no fix
    nmea("GPGGA,000002.00,4807.042,N,01131.004,E,1,08,1.0,547.0,M,46.9,M,,")[:-2] + "00",
    nmea("GNRMC,000003.00,A,4807.043,N,01131.005,E,000.0,,240394,,,A"),  # RMC only
    "garbage line",
]


def test_nmea(tmp_path: Path):
    p = tmp_path / "gps.nmea"
    p.write_text("\r\n".join(NMEA_LINES) + "\r\n")
    log = read_log(p)
    assert log.format == "nmea"
    g = log.gnss
    t0 = 764467199.0  # 1994-03-23T23:59:59Z; the next fixes are after midnight, on the 24th
    np.testing.assert_allclose(g.t_s, [t0, t0 + 1.0, t0 + 4.0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(g.lat_deg, [48 + 7.038 / 60, -(48 + 7.040 / 60), 48 + 7.043 / 60])
    np.testing.assert_allclose(g.lon_deg, [11 + 31.0 / 60, -(11 + 31.002 / 60), 11 + 31.005 / 60])
    np.testing.assert_allclose(g.h_m[:2], [545.4 + 46.9, 546.0 + 46.9])  # MSL + separation
    assert np.isnan(g.h_m[2])
    np.testing.assert_allclose(g.horizontal_accuracy_m[:2], [0.9 * 5.0, 1.2 * 5.0])
    np.testing.assert_allclose(g.speed_m_s[:2], [22.4 * 1852 / 3600, 10.0 * 1852 / 3600])
    np.testing.assert_allclose(g.bearing_deg[:2], [84.4, 90.0])
    assert log.rejected == {f"{p}: GGA without a fix (quality 0)": 1,
                            f"{p}: bad checksum": 1, f"{p}: not an NMEA sentence": 1}


def test_nmea_without_rmc_is_refused(tmp_path: Path):
    p = tmp_path / "gga.nmea"
    p.write_text(NMEA_LINES[0] + "\n" + NMEA_LINES[3] + "\n")
    with pytest.raises(BadInputError, match="RMC"):
        read_log(p)


# ----------------------------------------------------------------------------- detection
def test_format_is_detected_from_content(sl_folder: Path, tmp_path: Path):
    gnss_txt = real_sample("gnsslogger_pixel_sample") / "gnss_log_pixel7.txt"
    cases = {"track.csv": GPX.encode(), "gps.txt": "\n".join(NMEA_LINES).encode(),
             "rec.gpx": json.dumps(sl_json_records(sl_folder)).encode(),
             "rec.json": zip_folder(sl_folder, tmp_path / "z.zip").read_bytes(),
             "log.nmea": gnss_txt.read_bytes()}
    want = {"track.csv": "gpx", "gps.txt": "nmea", "rec.gpx": "sensorlogger-json",
            "rec.json": "sensorlogger", "log.nmea": "gnsslogger"}
    for name, data in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        assert read_log(p).format == want[name], name


def test_sensor_logger_files_with_other_extensions(sl_folder: Path):
    (sl_folder / "Location.csv").rename(sl_folder / "gps_fixes.txt")  # known by its columns
    (sl_folder / "Gyroscope.csv").rename(sl_folder / "Gyroscope.dat")  # known by its stem
    back = read_log(sl_folder)
    assert back.gnss is not None and back.gnss.source.endswith("gps_fixes.txt")
    assert back.gyroscope is not None and back.gyroscope.source.endswith("Gyroscope.dat")


def test_read_logs(sl_folder: Path, tmp_path: Path):
    sensors = tmp_path / "sensors"
    sensors.mkdir()
    shutil.copytree(sl_folder, sensors / "Recording")
    (sensors / "walk.gpx").write_text(GPX)
    (sensors / "gps.log").write_text("\n".join(NMEA_LINES))
    (sensors / ".DS_Store").write_bytes(b"\x00\x01")
    assert sorted(log.format for log in read_logs(sensors)) == ["gpx", "nmea", "sensorlogger"]
    (sensors / "notes.txt").write_text("nothing to see")
    with pytest.raises(BadInputError, match="notes.txt"):
        read_logs(sensors)
    errors: list[BadInputError] = []
    assert len(read_logs(sensors, errors=errors)) == 3
    assert len(errors) == 1 and errors[0].path.endswith("notes.txt")


def test_read_logs_loose_csvs_are_one_log(sl_folder: Path, tmp_path: Path):
    sensors = tmp_path / "sensors"
    shutil.copytree(sl_folder, sensors)
    (sensors / "walk.gpx").write_text(GPX)
    logs = read_logs(sensors)
    assert sorted(log.format for log in logs) == ["gpx", "sensorlogger"]


# ----------------------------------------------------------------------------- real samples
def test_real_phyphox_indoor_walk():
    folder = real_sample("phyphox_indoor_walk")
    log = read_log(folder)
    assert log.format == "phyphox"
    assert not log.time_is_utc  # no meta/time.csv
    a, w, m = log.accelerometer, log.gyroscope, log.magnetometer
    assert a is not None and w is not None and m is not None
    min_rows = 10_000  # 105 s at ~100 Hz
    assert len(a) > min_rows and len(w) > min_rows and len(m) > min_rows
    mean_norm = float(np.mean(np.linalg.norm(a.xyz, axis=1)))
    assert abs(mean_norm - g0) < 0.3
    rate_hz = 1.0 / float(np.median(np.diff(a.t_s)))
    assert 90.0 < rate_hz < 110.0
    assert float(np.median(np.linalg.norm(m.xyz, axis=1))) == pytest.approx(40.0, abs=20.0)
    g = log.gnss
    assert g is not None and len(g) >= 30  # the sample's Location.csv has 34 rows (~1 Hz)
    assert np.all(np.diff(g.t_s) > 0)
    np.testing.assert_allclose(g.lat_deg, 43.5650, atol=0.001)
    np.testing.assert_allclose(g.lon_deg, 1.3925, atol=0.001)
    assert np.isnan(g.speed_m_s[0]) and np.isnan(g.bearing_deg[0])  # phyphox writes -1
    assert np.nanmin(g.horizontal_accuracy_m) > 20.0  # indoor
    assert log.rejected == {}


def test_real_phyphox_zip_with_time_map(tmp_path: Path):
    folder = real_sample("phyphox_indoor_walk")
    export = tmp_path / "export"
    shutil.copytree(folder, export)
    (export / "meta").mkdir()
    (export / "meta" / "time.csv").write_text(
        '"event","experiment time","system time","system time text"\n'
        '"START",0.000000000E0,1.700000000123E9,"2023-11-14 22:13:20.123 UTC+00:00"\n'
        '"PAUSE",1.060000000E2,1.700000106123E9,"2023-11-14 22:15:06.123 UTC+00:00"\n')
    log = read_log(zip_folder(export, tmp_path / "phyphox.zip"))
    relative = read_log(folder)
    assert log.time_is_utc
    np.testing.assert_allclose(log.accelerometer.t_s,
                               1.700000000123e9 + relative.accelerometer.t_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(log.gnss.lat_deg, relative.gnss.lat_deg)


def test_phyphox_linear_acceleration_lacks_gravity(tmp_path: Path, rng: np.random.Generator):
    t = np.arange(200) * 0.01
    a = rng.normal(0.0, 0.3, (200, 3))
    lines = ['"Time (s)","Linear Acceleration x (m/s^2)","Linear Acceleration y (m/s^2)",'
             '"Linear Acceleration z (m/s^2)","Absolute acceleration (m/s^2)"']
    lines += [f"{ti:.9E},{x:.9E},{y:.9E},{z:.9E},{np.hypot(x, y):.9E}" for ti, (x, y, z)
              in zip(t, a, strict=True)]
    (tmp_path / "Raw Data.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(BadInputError, match="gravity") as e:
        read_log(tmp_path)
    assert e.value.path.endswith("Raw Data.csv")


def test_real_gnsslogger_pixel7():
    path = real_sample("gnsslogger_pixel_sample") / "gnss_log_pixel7.txt"
    log = read_log(path)
    assert log.format == "gnsslogger"
    assert log.metadata["device"] == "Google Pixel 7"
    assert log.metadata["gnsslogger fix provider used"] == "GPS"
    g = log.gnss
    assert g is not None and len(g) > 80
    span_s = float(g.t_s[-1] - g.t_s[0])
    assert 540.0 < span_s < 580.0
    np.testing.assert_allclose(g.lat_deg, 37.4265, atol=0.002)
    np.testing.assert_allclose(g.lon_deg, -122.1737, atol=0.002)
    assert np.all(g.horizontal_accuracy_m > 0) and np.all(np.diff(g.t_s) > 0)
    assert 1.69e9 < g.t_s[0] < 1.71e9  # 2023-11-07 UTC
    fix_label = f"{path} [Fix]"
    # the other providers' fixes are good rows left out, not rejected ones
    assert log.unused == {f"{fix_label}: provider FLP (GPS preferred)": 95,
                          f"{fix_label}: provider NLP (GPS preferred)": 54}
    assert not any(k.startswith(fix_label) for k in log.rejected)
    for s in (log.accelerometer, log.gyroscope, log.magnetometer):
        assert s is not None and len(s) == 10
    assert abs(float(np.mean(np.linalg.norm(log.accelerometer.xyz, axis=1))) - g0) < 1.5


# ----------------------------------------------------------------------------- bad input
def test_bad_input_error_is_one_line():
    e = BadInputError("latitude 123.4 out of range -90..90", path="sensors/Location.csv", row=17,
                      fix="fix or delete the row")
    assert str(e) == ("sensors/Location.csv, row 17: latitude 123.4 out of range -90..90; fix or"
                      " delete the row")
    assert isinstance(e, FusemapError)
    assert str(BadInputError("x\ny", fix="")) == "x y"


@pytest.mark.parametrize("content, match", [
    (b"", "empty"),
    (b"   \n\n", "empty"),
    (np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes() + b"\x00",
     "binary"),
    ("time,seconds_elapsed,z,y,x\n1700000000000000000,0,1,2,caf\xe9\n".encode("latin-1"),
     "UTF-8"),
    (b"time,seconds_el", "not a sensor log"),  # truncated inside the header
    (b"[{\"sensor\": \"Accelerometer\", \"time\": ", "malformed JSON"),
    (b"<gpx><trk><trkseg><trkpt lat=", "malformed XML"),
    (b"just some notes\n", "not a sensor log"),
])
def test_unreadable_files(tmp_path: Path, content: bytes, match: str):
    p = tmp_path / "Gravity.csv"
    p.write_bytes(content)
    with pytest.raises(BadInputError, match=match) as e:
        read_log(p)
    assert e.value.path == str(p)
    assert str(e.value).startswith(str(p))


def test_missing_column(sl_folder: Path):
    def drop_latitude(header: list[str], rows: list[dict]) -> list[dict]:
        header.remove("latitude")
        return [{k: v for k, v in r.items() if k != "latitude"} for r in rows]

    edit_csv(sl_folder / "Location.csv", drop_latitude)
    with pytest.raises(BadInputError, match="missing column 'latitude'") as e:
        read_log(sl_folder)
    assert e.value.path.endswith("Location.csv") and e.value.row == 1


def test_bad_location_rows_are_skipped_and_counted(sl_folder: Path):
    loc = sl_folder / "Location.csv"

    def edit(header, rows):
        rows = [dict(r) for r in rows * 3]  # 15 rows, times made distinct below
        base = int(rows[0]["time"])
        for i, r in enumerate(rows):
            r["time"] = str(base + i * 1_000_000_000)
        rows[1]["latitude"] = "NaN"
        rows[2]["horizontalAccuracy"] = "-1"
        rows[3]["horizontalAccuracy"] = "0"
        rows[4]["latitude"], rows[4]["longitude"] = "0", "0"
        rows[5]["time"] = "1000000000"  # 1970
        rows[6]["time"] = str(4_102_444_800 * 10**9 + 5)  # 2100
        rows[7]["latitude"] = "123.4"
        rows[9], rows[10] = rows[10], rows[9]  # one row now goes back in time
        return rows[:12] + [dict(rows[11])] + rows[12:]  # an exact duplicate

    edit_csv(loc, edit)
    log = read_log(sl_folder)
    want = {"NaN or inf value": 1, "horizontal accuracy <= 0 (invalid fix)": 2,
            "lat/lon (0, 0): no fix": 1, "timestamp before 1980 or after 2100": 2,
            "latitude out of range -90..90": 1, "time goes backwards": 1, "duplicate row": 1}
    assert log.rejected == {f"{loc}: {k}": v for k, v in want.items()}
    assert len(log.gnss) == 16 - sum(want.values())
    assert np.all(np.diff(log.gnss.t_s) > 0)


def test_bad_vector_rows_are_skipped_and_counted(sl_folder: Path):
    gyro = sl_folder / "Gyroscope.csv"
    lines = gyro.read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 1)[0] + ",nan"
    lines[8] = lines[8].rsplit(",", 1)[0] + ",inf"
    lines.insert(12, lines[11])  # duplicate
    lines[20] = lines[20][:25]  # a row cut short
    lines.append(lines[-1][:-3])  # a truncated last line (one field short or a shorter number)
    gyro.write_text("\n".join(lines))
    log = read_log(sl_folder)
    counts = {k.split(": ", 1)[1]: v for k, v in log.rejected.items()}
    assert counts["NaN or inf value"] == 2
    assert counts["duplicate row"] == 1
    assert counts["wrong number of fields (truncated row?)"] >= 1
    assert all(k.startswith(str(gyro)) for k in log.rejected)


def test_all_rows_invalid_is_bad_input(sl_folder: Path):
    edit_csv(sl_folder / "Location.csv",
             lambda h, rows: [{**r, "horizontalAccuracy": "-1"} for r in rows])
    with pytest.raises(BadInputError, match="no valid location rows") as e:
        read_log(sl_folder)
    assert e.value.path.endswith("Location.csv")


def test_header_only_file_is_bad_input(sl_folder: Path):
    mag = sl_folder / "Magnetometer.csv"
    mag.write_text(mag.read_text().splitlines()[0] + "\n")
    with pytest.raises(BadInputError, match="only a header"):
        read_log(sl_folder)


def test_gyroscope_in_deg_per_s_is_refused(sl_folder: Path):
    edit_csv(sl_folder / "Gyroscope.csv", lambda h, rows: [
        {**r, **{a: str(float(r[a]) * 180.0 / np.pi * 100) for a in "xyz"}} for r in rows])
    with pytest.raises(BadInputError, match="deg/s") as e:
        read_log(sl_folder)
    assert e.value.path.endswith("Gyroscope.csv")


def test_accelerometer_in_g_is_refused(sl_folder: Path):
    edit_csv(sl_folder / "TotalAcceleration.csv", lambda h, rows: [
        {**r, **{a: str(float(r[a]) / g0) for a in "xyz"}} for r in rows])
    with pytest.raises(BadInputError, match="units of g") as e:
        read_log(sl_folder)
    assert e.value.path.endswith("TotalAcceleration.csv")


@pytest.mark.parametrize("name", ["../evil.csv", "/etc/evil.csv", "C:/evil.csv",
                                  "Recording/../../evil.csv"])
def test_zip_with_paths_leaving_the_folder_is_refused(sl_folder: Path, tmp_path: Path,
                                                      name: str):
    z = zip_folder(sl_folder, tmp_path / "rec.zip")
    with zipfile.ZipFile(z, "a") as zf:
        zf.writestr(zipfile.ZipInfo(name), "time,seconds_elapsed,z,y,x\n")
    with pytest.raises(BadInputError, match="outside the archive") as e:
        read_log(z)
    assert e.value.path == str(z)


def test_zip_bomb_is_refused(tmp_path: Path):
    z = tmp_path / "bomb.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("TotalAcceleration.csv", b"0" * (11 * 2**20))  # 11 MiB -> ~11 kB
    assert z.stat().st_size < 100_000
    with pytest.raises(BadInputError, match="zip bomb") as e:
        read_log(z)
    assert e.value.path == str(z)


def test_zip_total_size_is_bounded(sl_folder: Path, tmp_path: Path):
    z = zip_folder(sl_folder, tmp_path / "rec.zip")
    with pytest.raises(BadInputError, match="decompress to more than"):
        read_log(z, zip_limits=ZipLimits(max_total_bytes=10_000))
    assert read_log(z).format == "sensorlogger"  # the default bound lets it through


def test_damaged_zip_is_bad_input(sl_folder: Path, tmp_path: Path):
    data = zip_folder(sl_folder, tmp_path / "rec.zip").read_bytes()
    (tmp_path / "cut.zip").write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInputError, match="zip"):
        read_log(tmp_path / "cut.zip")


def test_corrupted_logs_raise_only_bad_input(sl_folder: Path, tmp_path: Path,
                                             rng: np.random.Generator):
    """Truncated or byte-flipped files either read or raise BadInputError, nothing else."""
    sources = {"loc.csv": (sl_folder / "Location.csv").read_bytes(),
               "rec.json": json.dumps(sl_json_records(sl_folder)[:300]).encode(),
               "walk.gpx": GPX.encode(), "gps.nmea": "\n".join(NMEA_LINES).encode(),
               "rec.zip": zip_folder(sl_folder, tmp_path / "z.zip").read_bytes()}
    trials_per_file = 12
    for name, data in sources.items():
        for k in range(trials_per_file):
            b = bytearray(data)
            if k % 2:
                b = b[: int(rng.integers(1, len(b)))]
            else:
                for i in rng.integers(0, len(b), 3):
                    b[i] = int(rng.integers(0, 256))
            p = tmp_path / f"mut_{k}_{name}"
            p.write_bytes(bytes(b))
            try:
                read_log(p)
            except BadInputError:
                pass


def test_writer_refuses_relative_time(rng: np.random.Generator, tmp_path: Path):
    log = make_log(rng)
    log.time_is_utc = False
    with pytest.raises(ValueError, match="UTC"):
        write_sensor_logger(log, tmp_path / "x")


def test_zip_is_read_in_memory(sl_folder: Path, tmp_path: Path):
    z = zip_folder(sl_folder, tmp_path / "rec.zip")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    read_log(z)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_streams_are_sorted_and_typed(sl_folder: Path):
    log = read_log(sl_folder)
    for s in log.streams():
        assert s.t_s.dtype == np.float64 and s.xyz.dtype == np.float64
        assert s.xyz.shape == (len(s), 3)
        assert np.all(np.diff(s.t_s) > 0)


def test_phyphox_semicolon_decimal_comma_and_deg_s(tmp_path: Path, rng: np.random.Generator):
    """phyphox's 'CSV (Semicolon, decimal comma)' export; a gyro labelled in deg/s is converted
    (and the conversion noted), never taken as rad/s."""
    t = np.arange(300) * 0.01
    a = np.array([0.0, 0.0, g0]) + rng.normal(0.0, 0.1, (300, 3))
    w_deg = rng.normal(0.0, 10.0, (300, 3))

    def write(name: str, header: str, v: np.ndarray) -> None:
        rows = [";".join(f"{x:.9E}".replace(".", ",") for x in (ti, *vi))
                for ti, vi in zip(t, v, strict=True)]
        (tmp_path / name).write_text(header + "\n" + "\n".join(rows) + "\n")

    write("Accelerometer.csv", '"Time (s)";"X (m/s^2)";"Y (m/s^2)";"Z (m/s^2)"', a)
    write("Gyroscope.csv", '"Time (s)";"X (°/s)";"Y (°/s)";"Z (°/s)"', w_deg)
    log = read_log(tmp_path)
    assert log.format == "phyphox"
    np.testing.assert_allclose(log.accelerometer.xyz, a, rtol=1e-8)
    np.testing.assert_allclose(log.gyroscope.xyz, np.deg2rad(w_deg), rtol=1e-8)
    assert log.metadata["units converted Gyroscope.csv"] == "°/s -> rad/s"


def test_read_logs_phyphox_extracted_into_sensors(tmp_path: Path):
    sensors = tmp_path / "sensors"
    shutil.copytree(real_sample("phyphox_indoor_walk"), sensors)
    (sensors / "LICENSE").unlink()  # read_logs refuses files that are not logs
    (sensors / "meta").mkdir()
    (sensors / "meta" / "time.csv").write_text(
        '"event","experiment time","system time","system time text"\n'
        '"START",0.000000000E0,1.700000000123E9,"2023-11-14 22:13:20.123 UTC+00:00"\n')
    logs = read_logs(sensors)
    assert [log.format for log in logs] == ["phyphox"] and logs[0].time_is_utc
