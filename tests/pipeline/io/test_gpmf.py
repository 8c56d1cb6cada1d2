"""GoPro GPMF reader: the real GoPro MAX file against an independent decoding, the frame
conversion checked physically, UTC from GPSU, and damaged or unusual files (built here)."""

from __future__ import annotations

import csv
import json
import shutil
import struct
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import BadInputError
from pipeline.io import gpmf, read_log, read_logs

REAL = Path(__file__).resolve().parents[2] / "data" / "real" / "gopro_max_walk"
MP4 = REAL / "max-heromode.mp4"
REF = REAL / "reference_decoding"
needs_real = pytest.mark.skipif(not MP4.exists(), reason=f"{MP4} not available")


def _ref(key: str) -> np.ndarray:
    with (REF / f"{key}.csv").open(encoding="utf-8") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    return np.array([[float(x) if x else np.nan for x in r] for r in rows[1:]])


@pytest.fixture(scope="module")
def tel() -> gpmf.GpmfTelemetry:
    if not MP4.exists():
        pytest.skip(f"{MP4} not available")
    return gpmf.read_telemetry(MP4)


@pytest.fixture(scope="module")
def log():
    if not MP4.exists():
        pytest.skip(f"{MP4} not available")
    return read_log(MP4)


# ----------------------------------------------------------------------------- real file
@needs_real
@pytest.mark.parametrize("key", ["ACCL", "GYRO", "MAGN", "GPS5", "CORI", "IORI", "GRAV"])
def test_streams_match_reference_decoding(tel, key):
    ref = _ref(key)
    s = tel.streams[key]
    assert len(s) == len(ref)
    np.testing.assert_array_equal(s.payload, ref[:, 1].astype(int))
    # values: the CSV has 10 significant digits
    np.testing.assert_allclose(s.values, ref[:, 5:], rtol=1e-8, atol=1e-9)
    # times: STMP spread to the next payload's STMP, like the reference, except the last
    # payload, which the reference stretches over ~1 s while the MP4 gives it 0.533 s: the
    # reader gives it the other payloads' median sample spacing
    last = int(s.payload.max())
    body = s.payload < last
    np.testing.assert_allclose(s.t_s[body], ref[body, 0], atol=1e-6)
    prev = np.diff(s.t_s[s.payload == last - 1])
    np.testing.assert_allclose(np.diff(s.t_s[s.payload == last]), np.median(prev), rtol=1e-3)
    track_end = tel.payloads[-1].t1_s + tel.stmp_minus_media_s
    assert s.t_s[-1] <= track_end + 0.05


@needs_real
def test_layout_and_metadata(tel):
    assert len(tel.payloads) == 11
    assert tel.payloads[-1].t1_s == pytest.approx(10.543)
    assert tel.clock == "STMP"
    assert tel.stmp_minus_media_s == pytest.approx(0.085608)  # CORI: one per video frame
    assert tel.device == "GoPro Max" and tel.firmware == "H19.03.01.30.00"
    assert tel.streams["ACCL"].orin == "XzY" and tel.streams["ACCL"].units == "m/s²"
    assert not tel.rejected


@needs_real
def test_gravity_along_device_up_at_the_start(log):
    a = log.accelerometer
    start = a.t_s < a.t_s[0] + 1.0
    m = a.xyz[start].mean(axis=0)
    tilt = np.degrees(np.arccos(m[1] / np.linalg.norm(m)))
    assert m[1] > 9.0 and tilt < 15.0  # held upright: +g on device +y
    assert m[2] > 0.5  # looking slightly down: up leans toward the viewer (+z)
    g = log.gravity.xyz[log.gravity.t_s < a.t_s[0] + 1.0].mean(axis=0)
    assert np.degrees(np.arccos(g @ m / np.linalg.norm(g) / np.linalg.norm(m))) < 5.0
    assert np.linalg.norm(g) == pytest.approx(9.80665, rel=1e-3)


@needs_real
def test_gyro_right_turn_is_negative_about_up(log):
    # the video pans right at the end: a clockwise turn seen from above = negative about up
    w = log.gyroscope
    end = w.t_s > w.t_s[-1] - 0.3
    assert w.xyz[end, 1].mean() < -1.0


@needs_real
def test_cori_matches_integrated_gyro(tel, log):
    from scipy.spatial.transform import Rotation

    t_c, q = gpmf.cori_world0_from_device(tel)
    w = log.gyroscope
    steps = Rotation.from_rotvec(w.xyz[:-1] * np.diff(w.t_s)[:, None])
    mats = [np.eye(3)]
    for r in steps.as_matrix():
        mats.append(mats[-1] @ r)
    rg = Rotation.from_matrix(np.array(mats))
    k = np.clip(np.searchsorted(w.t_s, t_c), 0, len(w) - 1)
    rg_rel = rg[k[0]].inv() * rg[k]
    rc = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    rc_rel = rc[0].inv() * rc
    err = np.degrees((rc_rel * rg_rel.inv()).magnitude())
    assert np.degrees(rg_rel[-1].magnitude()) > 15.0  # the check has a turn to see
    assert err.max() < 2.0


@needs_real
def test_sensorlog_gnss_and_utc(log):
    assert log.format == "gopro-gpmf" and log.time_is_utc
    assert log.orientation_wxyz is None and log.magnetometer is None  # see the module doc
    assert "uncalibrated" in log.metadata["gpmf MAGN"]
    assert "ellipsoidal" in log.metadata["gnss height"]
    g = log.gnss
    assert len(g) == 191
    assert (g.lat_deg[0], g.lon_deg[0], g.h_m[0]) == (33.12677, -117.3273436, -22.959)
    assert g.horizontal_accuracy_m[0] == pytest.approx(1.54 * 5.0)
    assert g.speed_m_s[0] == pytest.approx(1.046)
    assert np.all(np.isnan(g.bearing_deg))
    # the first payload's GPSU (23:45:14.000) is stale; the others put the first fix here
    first = datetime(2019, 11, 18, 23, 45, 15, 470_000, tzinfo=UTC).timestamp()
    assert g.t_s[0] == pytest.approx(first, abs=0.05)
    assert 1.0 < np.median(np.diff(g.t_s)) * 18.2 < 1.05  # ~18 Hz
    for s in log.streams():
        assert abs(s.t_s[0] - g.t_s[0]) < 0.1 and np.all(np.diff(s.t_s) > 0)


@needs_real
def test_detected_by_content_in_a_sensors_folder(tmp_path):
    sensors = tmp_path / "sensors"
    sensors.mkdir()
    shutil.copy(MP4, sensors / "telemetry.bin")  # the name says nothing
    (sensors / "track.nmea").write_text("not nmea\n")
    errors: list[BadInputError] = []
    logs = read_logs(sensors, errors=errors)
    assert [lg.format for lg in logs] == ["gopro-gpmf"]
    assert len(errors) == 1 and "track.nmea" in str(errors[0])


@needs_real
def test_fuse_cli_on_the_real_file(tmp_path):
    from cli.main import EXIT_OK, main

    proj = tmp_path / "walk"
    (proj / "sensors").mkdir(parents=True)
    shutil.copy(MP4, proj / "sensors" / MP4.name)
    assert main(["--quiet", "fuse", str(proj)]) == EXIT_OK
    rep = json.loads((proj / "out" / "report.json").read_text())
    assert rep["logs"][0]["format"] == "gopro-gpmf"
    assert rep["sensors"]["gnss_fixes"] == 191
    assert rep["track_agrees_with_fixes"]
    assert rep["gnss_fix_residuals"]["max_distance_m"] < 2.0


# ----------------------------------------------------------------------------- damaged real
@needs_real
def test_truncated_recording_has_no_moov(tmp_path):
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(MP4.read_bytes()[:2_000_000])  # moov is at the end of a GoPro file
    with pytest.raises(BadInputError) as e:
        read_log(cut)
    msg = str(e.value)
    assert "\n" not in msg and str(cut) in msg and "moov" in msg and "untrunc" in msg


@needs_real
def test_corrupt_payloads(tmp_path, tel):
    data = bytearray(MP4.read_bytes())
    p3 = tel.payloads[3]
    data[p3.offset + 4:p3.offset + 8] = b"\0\4\xff\xff"  # the DEVC claims 256 kB
    one = tmp_path / "one.mp4"
    one.write_bytes(bytes(data))
    lg = read_log(one)
    assert lg.rejected == {f"{one}: corrupt GPMF payload, skipped": 1}
    n_accl = int((tel.streams["ACCL"].payload == 3).sum())
    n_gps = int((tel.streams["GPS5"].payload == 3).sum())
    assert len(lg.accelerometer) == 2082 - n_accl and len(lg.gnss) == 191 - n_gps
    assert np.all(np.diff(lg.accelerometer.t_s) > 0)
    for p in tel.payloads:
        data[p.offset:p.offset + 16] = b"\xff" * 16
    bad = tmp_path / "all.mp4"
    bad.write_bytes(bytes(data))
    with pytest.raises(BadInputError, match=r"none of the 11 GPMF telemetry payloads"):
        read_log(bad)


@needs_real
def test_damaged_sample_table(tmp_path):
    data = bytearray(MP4.read_bytes())
    moov = data.rfind(b"gpmd")
    at = data.find(b"stsz", moov)
    data[at + 12:at + 16] = struct.pack(">I", 10**9)  # a sample count that cannot fit
    bad = tmp_path / "stsz.mp4"
    bad.write_bytes(bytes(data))
    with pytest.raises(BadInputError, match=r"stsz"):
        read_log(bad)


# ----------------------------------------------------------------------------- built files
def _klv(key: str, typ: str, size: int, repeat: int, data: bytes) -> bytes:
    assert len(data) == size * repeat
    return (key.encode() + typ.encode("latin-1") + bytes([size]) + struct.pack(">H", repeat)
            + data + b"\0" * (-len(data) % 4))


def _nest(key: str, *items: bytes) -> bytes:
    body = b"".join(items)
    return _klv(key, "\0", 4, len(body) // 4, body)


def _text(key: str, s: str) -> bytes:
    b = s.encode("latin-1")
    return _klv(key, "c", 1, len(b), b)


def _ints(key: str, typ: str, rows: np.ndarray) -> bytes:
    dt = {"s": ">i2", "l": ">i4", "L": ">u4", "S": ">u2"}[typ]
    a = np.atleast_2d(np.asarray(rows)).astype(dt)
    return _klv(key, typ, a.shape[1] * a.itemsize, a.shape[0], a.tobytes())


def _stmp(us: int) -> bytes:
    return _klv("STMP", "J", 8, 1, struct.pack(">Q", us))


def _payload(k: int, *, n_imu: int = 20, stmp: bool = True, fix: int = 3,
             gpsu: str | None = "auto", gps9: bool = False,
             extra: bytes = b"") -> bytes:
    """One ~1 s payload: upright camera (ACCL ORIN XzY), a small gyro rate, 4 GPS fixes;
    GPSU "auto" = 2023-01-01 12:00:0k UTC at the payload's first GPS sample (clock k + 0.045 s
    with STMP)."""
    if gpsu == "auto":
        gpsu = f"2301011200{k:02d}.000"
    accl = np.tile([0, -981, 50], (n_imu, 1))  # SCAL 100: 9.81 m/s^2 down channel 1
    gyro = np.tile([0, 10, 0], (n_imu, 1))  # SCAL 1000: 0.01 rad/s about channel 1
    base = 1_000_000 * k + 40_000
    imu = [_nest("STRM", *([_stmp(base)] if stmp else []), _text("STNM", "Accelerometer"),
                 _text("ORIN", "XzY"), _text("SIUN", "m/s\xb2"), _ints("SCAL", "s", [[100]]),
                 _klv("ZZZZ", "L", 4, 1, b"\0\0\0\1"),  # unknown keys are skipped
                 _ints("ACCL", "s", accl)),
           _nest("STRM", *([_stmp(base)] if stmp else []), _text("ORIN", "XzY"),
                 _ints("SCAL", "s", [[1000]]), _ints("GYRO", "s", gyro))]
    lat = 473_000_000 + 100 * k + np.arange(4) * 10
    rows = np.column_stack([lat, np.full(4, 85_000_000), np.full(4, 500_000),
                            np.full(4, 1500), np.full(4, 150)])
    if gps9:
        days, secs = 8401, (43200 + k) * 1000 + np.arange(4) * 250  # 2023-01-01 12:00:0k
        rec = np.zeros(4, dtype=[(f"f{i}", t) for i, t in
                                 enumerate([">i4"] * 7 + [">u2", ">u2"])])
        for i, col in enumerate([*rows.T, np.full(4, days), secs, np.full(4, 154),
                                 np.full(4, fix)]):
            rec[f"f{i}"] = col
        gps = _nest("STRM", *([_stmp(base + 5000)] if stmp else []), _text("TYPE", "lllllllSS"),
                    _ints("SCAL", "l", [[10_000_000, 10_000_000, 1000, 1000, 100, 1, 1000, 100,
                                        1]]),
                    _klv("GPS9", "?", 32, 4, rec.tobytes()))
    else:
        gps = _nest("STRM", *([_stmp(base + 5000)] if stmp else []),
                    _ints("GPSF", "L", [[fix]]),
                    *([_klv("GPSU", "U", 16, 1, gpsu.encode())] if gpsu else []),
                    _ints("GPSP", "S", [[154]]),
                    _ints("SCAL", "l", [[10_000_000, 10_000_000, 1000, 1000, 100]]),
                    _ints("GPS5", "l", rows))
    dev = _nest("DEVC", _ints("DVID", "L", [[1]]), _text("DVNM", "Test Cam"), *imu, gps, extra)
    return dev


def _box(typ: bytes, *parts: bytes) -> bytes:
    body = b"".join(parts)
    return struct.pack(">I4s", 8 + len(body), typ) + body


def _mp4(payloads: list[bytes], *, handler: bytes = b"meta", fmt: bytes = b"gpmd",
         co64: bool = False) -> bytes:
    """ftyp + moov (one metadata track, timescale 1000, 1 s per payload) + mdat: moov first."""

    def moov(offsets: list[int]) -> bytes:
        n = len(payloads)
        if co64:
            stco = _box(b"co64", struct.pack(">II", 0, n), *[struct.pack(">Q", o)
                                                               for o in offsets])
        else:
            stco = _box(b"stco", struct.pack(">II", 0, n), *[struct.pack(">I", o)
                                                               for o in offsets])
        stbl = _box(b"stbl",
                    _box(b"stsd", struct.pack(">II", 0, 1), struct.pack(">I4s", 16, fmt),
                         b"\0" * 8),
                    _box(b"stts", struct.pack(">IIII", 0, 1, n, 1000)),
                    _box(b"stsc", struct.pack(">IIIII", 0, 1, 1, 1, 1)),
                    _box(b"stsz", struct.pack(">III", 0, 0, n),
                         *[struct.pack(">I", len(p)) for p in payloads]), stco)
        mdia = _box(b"mdia", _box(b"mdhd", struct.pack(">IIIII", 0, 0, 0, 1000, 1000 * n),
                                  b"\0" * 4),
                    _box(b"hdlr", struct.pack(">II4s", 0, 0, handler), b"\0" * 13),
                    _box(b"minf", stbl))
        return _box(b"moov", _box(b"trak", mdia))

    ftyp = _box(b"ftyp", b"mp41", b"\0\0\0\0", b"mp41")
    size = len(moov([0] * len(payloads)))
    at = len(ftyp) + size + 8
    offsets = []
    for p in payloads:
        offsets.append(at)
        at += len(p)
    return ftyp + moov(offsets) + _box(b"mdat", *payloads)


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


def test_built_file_frames_units_and_utc(tmp_path):
    f = _write(tmp_path, "built.mp4", _mp4([_payload(k) for k in range(3)]))
    lg = read_log(f)
    assert lg.format == "gopro-gpmf" and lg.time_is_utc
    np.testing.assert_allclose(lg.accelerometer.xyz[0], [0.0, 9.81, 0.5])  # (-c0, -c1, c2)
    np.testing.assert_allclose(lg.gyroscope.xyz[0], [0.0, -0.01, 0.0])
    # STMP clock: 20 samples spread over each payload's 1 s to the next STMP
    np.testing.assert_allclose(np.diff(lg.accelerometer.t_s), 0.05, atol=1e-6)
    g = lg.gnss
    assert len(g) == 12 and g.lat_deg[0] == pytest.approx(47.3)
    assert g.t_s[0] == pytest.approx(datetime(2023, 1, 1, 12, tzinfo=UTC).timestamp(), abs=1e-6)
    assert lg.accelerometer.t_s[0] == pytest.approx(g.t_s[0] - 0.005, abs=1e-6)
    assert lg.accelerometer.t_s[0] < g.t_s[0]  # ACCL's STMP precedes the GPS one by 5 ms
    assert g.horizontal_accuracy_m[0] == pytest.approx(7.7)


def test_media_clock_without_stmp_and_co64(tmp_path):
    f = _write(tmp_path, "hero5.mp4", _mp4([_payload(k, stmp=False, gpsu=f"2301011200{k:02d}"
                                                     ".000") for k in range(3)], co64=True))
    tel = gpmf.read_telemetry(f)
    assert tel.clock == "media" and tel.stmp_minus_media_s == 0.0
    np.testing.assert_allclose(tel.streams["ACCL"].t_s[:3], [0.0, 0.05, 0.1])
    assert tel.utc_offset_s == pytest.approx(datetime(2023, 1, 1, 12, tzinfo=UTC).timestamp())
    assert tel.utc_fit["stale_dropped"] == 0


def test_gps9_per_sample_utc(tmp_path):
    f = _write(tmp_path, "hero11.mp4", _mp4([_payload(k, gps9=True) for k in range(3)]))
    lg = read_log(f)
    t0 = datetime(2023, 1, 1, 12, tzinfo=UTC).timestamp()
    assert len(lg.gnss) == 12
    # the first GPS sample (clock 0.045 s) is at 12:00:00.000 UTC
    assert lg.gnss.t_s[0] == pytest.approx(t0, abs=0.02)
    assert lg.gnss.h_m[0] == pytest.approx(500.0)
    assert lg.gnss.horizontal_accuracy_m[0] == pytest.approx(7.7)


def test_no_gps_lock_keeps_camera_time(tmp_path):
    f = _write(tmp_path, "nolock.mp4", _mp4([_payload(k, fix=0) for k in range(2)]))
    lg = read_log(f)
    assert not lg.time_is_utc and lg.gnss is None
    assert lg.rejected == {f"{f} [GPS5]: GPSF < 2 (no GPS lock)": 8}
    assert "not UTC" in lg.metadata["gpmf time"]
    assert lg.accelerometer.t_s[0] == pytest.approx(0.04)


def test_2d_fix_has_no_height_and_stale_gpsu_is_dropped(tmp_path):
    pls = [_payload(0, fix=2, gpsu="230101115950.000")]  # 10 s stale
    pls += [_payload(k, gpsu=f"2301011200{k:02d}.045") for k in range(1, 4)]
    lg = read_log(_write(tmp_path, "mixed.mp4", _mp4(pls)))
    assert np.isnan(lg.gnss.h_m[:4]).all() and np.isfinite(lg.gnss.h_m[4:]).all()
    # GPSU = UTC of the payload's first GPS sample (clock k + 0.045 s)
    assert lg.gnss.t_s[4] == pytest.approx(datetime(2023, 1, 1, 12, 0, 1, 45_000,
                                                    tzinfo=UTC).timestamp(), abs=1e-6)


def test_payload_past_the_end_is_counted(tmp_path):
    data = _mp4([_payload(k) for k in range(3)])
    f = _write(tmp_path, "cut.mp4", data[:-200])
    lg = read_log(f)
    assert lg.rejected[f"{f}: GPMF payload beyond the end of the file (truncated), skipped"] == 1
    assert len(lg.accelerometer) == 40


@pytest.mark.parametrize("make, match", [
    (lambda: _mp4([_payload(0)], handler=b"vide"), "without a GoPro GPMF telemetry track"),
    (lambda: _mp4([_payload(0)], fmt=b"tmcd"), "without a GoPro GPMF telemetry track"),
    (lambda: _mp4([]), "no payloads"),
    (lambda: _box(b"ftyp", b"mp41\0\0\0\0") + b"\x00\x00\x00\x01moov", "no 'moov' box"),
    (lambda: _box(b"ftyp", b"mp41\0\0\0\0") + _box(b"moov", b"\0\0\0\x30trak" + b"\0" * 8),
     "damaged MP4 box"),
    (lambda: _mp4([b"\xde\xad\xbe\xef" * 8]), "none of the 1 GPMF telemetry payloads"),
    (lambda: _mp4([_nest("DEVC", _nest("STRM", _text("STNM", "x")))]),
     "no ACCL, GYRO or GPS"),
])
def test_unusable_files_fail_in_one_line(tmp_path, make, match):
    f = _write(tmp_path, "bad.mp4", make())
    with pytest.raises(BadInputError, match=match) as e:
        read_log(f)
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and "; " in msg  # the file, then the fix


def test_phone_video_is_not_a_log(tmp_path):
    f = _write(tmp_path, "phone.mp4", _mp4([b"\0" * 8], handler=b"soun", fmt=b"mp4a"))
    assert gpmf.is_mp4(f) and not gpmf.has_gpmf_track(f)
    with pytest.raises(BadInputError, match="video/"):
        read_log(f)


def test_camera_from_stored():
    m = gpmf.camera_from_stored("XzY")
    np.testing.assert_array_equal(m @ [1.0, 2.0, 3.0], [1.0, 3.0, -2.0])  # X, Y, Z
    dev = gpmf.DEVICE_FROM_CAMERA @ m
    np.testing.assert_array_equal(dev, np.diag([-1.0, -1.0, 1.0]))
    assert np.linalg.det(gpmf.DEVICE_FROM_CAMERA) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        gpmf.camera_from_stored("XXY")
