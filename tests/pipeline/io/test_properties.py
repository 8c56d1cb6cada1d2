"""Property tests of every parser: random bytes and random mutations of real inputs give a valid
result or a one-line `BadInputError` naming the file, nothing else, and never hang.

Inputs (`reader_inputs`): the real phyphox, GnssLogger and Lund samples of tests/data/real (cut
to a few hundred rows), and a Sensor Logger export (folder, zip, JSON), GPX and NMEA tracks,
calibration.toml and fusemap.toml made by the project's writers.  Mutations: byte flips,
truncations, insertions, line swaps, duplications and deletions, and numbers replaced by NaN,
inf, huge, tiny, negative, zero, empty or 400-digit values.  A valid result must satisfy the
readers' promises (sorted finite times, values in range, ...).

Every test is derandomised (`EXAMPLES` per test).  A longer sweep: set
FUSEMAP_HYPOTHESIS_EXAMPLES to a factor ("10x") or to a count per test ("3000").
"""

from __future__ import annotations

import math
import os
import re
import zipfile
from collections import Counter
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import reader_inputs as ri
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.errors import BadInputError, FusemapError
from pipeline.io import SensorLog, read_log
from pipeline.io.screening import HEIGHT_RANGE_M, MAX_NORM, MAX_UNIX_S, MIN_UNIX_S
from pipeline.options import option_spec
from pipeline.photos import PhotoMeta, read_photo_meta
from pipeline.photos.exif import MAX_GRAVITY_G
from pipeline.stages.calibrate import Calibration, read_calibration

#: a reader is quiet on bad input: a numpy RuntimeWarning (overflow, invalid value) fails
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")
#: examples per test (the default run takes about 40 s on two cores)
EXAMPLES = {
    "sensorlogger-folder": 400, "sensorlogger-zip": 300, "sensorlogger-json": 250,
    "phyphox": 400, "gnsslogger": 500, "gpx": 700, "nmea": 700, "photo": 400,
    "calibration": 1000, "options": 1000, "random-bytes": 150,
}
#: hypothesis stops early when it runs out of distinct inputs; fewer than this share is a failure
MIN_SHARE_RUN = 0.8
#: one example may take this long (a reader that does not return by then hangs)
EXAMPLE_DEADLINE_S = 10.0
#: replacements for a number in the text
ODD_NUMBERS = ["NaN", "nan", "inf", "-inf", "1e308", "-1e308", "1e400", "1e-320", "-1", "0",
               "-0", "", "9" * 400, "0x1F", "1,5"]
NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def examples(name: str) -> int:
    n = EXAMPLES[name]
    sweep = os.environ.get("FUSEMAP_HYPOTHESIS_EXAMPLES", "").strip()
    if sweep.endswith("x"):
        return int(float(sweep[:-1]) * n)
    return int(sweep) if sweep else n


# ----------------------------------------------------------------------------- mutations
#: one mutation: (kind, a, b, c); a, b are positions in [0, 1), c picks a value
mutation = st.tuples(
    st.sampled_from(["flip", "truncate", "insert", "swap lines", "duplicate line",
                     "delete line", "number"]),
    st.floats(0.0, 1.0, exclude_max=True), st.floats(0.0, 1.0, exclude_max=True),
    st.integers(0, 255))
mutations = st.lists(mutation, min_size=1, max_size=4)


def mutate(data: bytes, ops: list[tuple[str, float, float, int]], span: int | None = None
           ) -> bytes:
    """`data` changed by `ops`; byte positions fall in the first `span` bytes (all if None)."""
    b = bytearray(data)
    for kind, u, v, c in ops:
        n = len(b) if span is None else min(len(b), span)
        at = int(u * (n + 1))
        if kind == "flip" and b:
            b[min(at, len(b) - 1)] = c
        elif kind == "truncate":
            b = b[:int(u * (len(b) + 1))]  # anywhere in the file
        elif kind == "insert":
            b[at:at] = bytes([c]) * (1 + int(v * 8)) if c % 2 else data[at:at + 1 + int(v * 64)]
        elif kind in ("swap lines", "duplicate line", "delete line"):
            lines = bytes(b).split(b"\n")
            i, j = int(u * len(lines)), int(v * len(lines))
            if kind == "swap lines":
                lines[i], lines[j] = lines[j], lines[i]
            elif kind == "duplicate line":
                lines.insert(j, lines[i])
            else:
                del lines[i]
            b = bytearray(b"\n".join(lines))
        elif kind == "number":
            found = [m for m in NUMBER.finditer(bytes(b)) if span is None or m.start() < span]
            if found:
                m = found[int(u * len(found))]
                b[m.start():m.end()] = ODD_NUMBERS[c % len(ODD_NUMBERS)].encode()
    return bytes(b)


# ----------------------------------------------------------------------------- promises
def check_log(log: Any, label: str) -> None:
    """A SensorLog as the readers promise it."""
    assert isinstance(log, SensorLog)
    assert log.streams() or log.gnss is not None
    for s in log.streams():
        assert len(s) > 0 and s.xyz.shape == (len(s), 3) and s.t_s.shape == (len(s),)
        assert np.isfinite(s.t_s).all() and np.isfinite(s.xyz).all()
        assert np.all(np.diff(s.t_s) > 0)
        assert np.all(np.linalg.norm(s.xyz, axis=1) <= MAX_NORM[s.name])
        if log.time_is_utc:
            assert np.all((s.t_s >= MIN_UNIX_S) & (s.t_s < MAX_UNIX_S))
    g = log.gnss
    if g is not None:
        assert len(g) > 0 and np.isfinite(g.t_s).all() and np.all(np.diff(g.t_s) > 0)
        assert np.all(np.abs(g.lat_deg) <= 90) and np.all(np.abs(g.lon_deg) <= 180)
        assert not np.any((g.lat_deg == 0) & (g.lon_deg == 0))
        assert not np.any(g.horizontal_accuracy_m <= 0)  # NaN (unknown) allowed
        h = g.h_m[np.isfinite(g.h_m)]
        assert np.all((h >= HEIGHT_RANGE_M[0]) & (h <= HEIGHT_RANGE_M[1]))
        if log.time_is_utc:
            assert np.all((g.t_s >= MIN_UNIX_S) & (g.t_s < MAX_UNIX_S))
    assert all(isinstance(v, int) and v > 0 for v in log.rejected.values())
    assert all(k.startswith(label) and "\n" not in k for k in log.rejected)


def check_photo(meta: Any, label: str) -> None:
    assert isinstance(meta, PhotoMeta)
    assert isinstance(meta.width, int) and meta.width > 0
    assert isinstance(meta.height, int) and meta.height > 0
    assert (meta.lat_deg is None) == (meta.lon_deg is None)
    if meta.lat_deg is not None and meta.lon_deg is not None:
        assert abs(meta.lat_deg) <= 90 and abs(meta.lon_deg) <= 180
        assert (meta.lat_deg, meta.lon_deg) != (0.0, 0.0)
    if meta.time_unix_s is not None:
        assert MIN_UNIX_S <= meta.time_unix_s < MAX_UNIX_S
    if meta.gps_accuracy_m is not None:
        assert meta.gps_accuracy_m > 0 and math.isfinite(meta.gps_accuracy_m)
    if meta.compass_deg is not None:
        assert 0.0 <= meta.compass_deg < 360.0
    if meta.accel_device_g is not None:
        assert math.hypot(*meta.accel_device_g) <= MAX_GRAVITY_G
    if meta.orientation is not None:
        assert 1 <= meta.orientation <= 8
    for f in ("alt_m", "focal_length_mm", "focal_px"):
        v = getattr(meta, f)
        assert v is None or math.isfinite(v), f
    assert all(isinstance(w, str) and "\n" not in w for w in meta.warnings)


def check_calibration(cal: Any, label: str) -> None:
    assert isinstance(cal, Calibration)
    assert cal.problems() == []


def check_options(opts: Any, label: str) -> None:
    for name, o in opts.items():
        for f in fields(o):
            v = getattr(o, f.name)
            if isinstance(v, float):
                assert math.isfinite(v), (name, f.name, v)
            rng = option_spec(f).range
            if rng is not None:
                assert rng.holds(v), (name, f.name, v)


def check_error(e: FusemapError, label: str) -> None:
    """fusemap's own error: one line, naming the input, saying what to do."""
    assert isinstance(e, BadInputError), repr(e)
    text = str(e)
    assert "\n" not in text and text == " ".join(text.split()), text
    assert e.path is not None and label in e.path, text
    assert e.fix and text.endswith("; " + e.fix), text


def run_property(name: str, read: Callable[[], Any], check: Callable[[Any, str], None],
                 label: str, outcomes: Counter[str]) -> None:
    """One example: read, then check the result or the error; anything else fails."""
    try:
        with ri.deadline(EXAMPLE_DEADLINE_S):
            result = read()
    except FusemapError as e:
        check_error(e, label)
        outcomes[type(e).__name__] += 1
        return
    except ri.Hang as e:
        pytest.fail(f"{name}: {e}")
    check(result, label)
    outcomes["valid"] += 1


def settle(name: str, outcomes: Counter[str], need_both: bool = True) -> None:
    """After a property: enough examples ran, and (for mutations) both outcomes occurred."""
    n = sum(outcomes.values())
    print(f"{name}: {n} examples, {dict(outcomes)}")
    assert n >= MIN_SHARE_RUN * examples(name.split(" ")[0]), outcomes
    if need_both:
        assert outcomes["valid"] > 0 and outcomes["BadInputError"] > 0, outcomes


def prop_settings(name: str) -> settings:
    return settings(max_examples=examples(name), deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def mutate_files(name: str, sample: ri.Sample, read: Callable[[Path], Any],
                 check: Callable[[Any, str], None], span: int | None = None) -> None:
    """Mutate one of the sample's files per example (restored afterwards) and read."""
    pristine = {n: p.read_bytes() for n, p in sample.files.items()}
    names = sorted(pristine)
    label = str(sample.path)
    outcomes: Counter[str] = Counter()

    @prop_settings(name)
    @given(which=st.sampled_from(names), ops=mutations)
    def prop(which: str, ops: list[tuple[str, float, float, int]]) -> None:
        p = sample.files[which]
        p.write_bytes(mutate(pristine[which], ops, span))
        try:
            run_property(name, lambda: read(sample.path), check, label, outcomes)
        finally:
            p.write_bytes(pristine[which])

    prop()
    settle(name, outcomes)


# ----------------------------------------------------------------------------- mutations
def test_sensorlogger_folder(tmp_path: Path) -> None:
    mutate_files("sensorlogger-folder", ri.sensorlogger_folder(tmp_path), read_log, check_log)


def test_sensorlogger_zip(tmp_path: Path) -> None:
    """A stored (uncompressed) zip, so that mutations reach the CSVs as well as the archive."""
    s = ri.sensorlogger_folder(tmp_path)
    z = ri.zip_dir(s.path, tmp_path / "Recording.zip", zipfile.ZIP_STORED)
    mutate_files("sensorlogger-zip", ri.Sample(z, {z.name: z}, z.name), read_log, check_log)


def test_sensorlogger_json(tmp_path: Path) -> None:
    mutate_files("sensorlogger-json", ri.sensorlogger_json(tmp_path), read_log, check_log)


def test_phyphox(tmp_path: Path) -> None:
    s = ri.phyphox_folder(tmp_path, rows=200)
    s.files["meta/time.csv"] = s.path / "meta" / "time.csv"
    mutate_files("phyphox", s, read_log, check_log)


def test_gnsslogger(tmp_path: Path) -> None:
    p = tmp_path / "gnss_log.txt"
    p.write_bytes(ri.gnsslogger_text(rows_per_kind=40))
    mutate_files("gnsslogger", ri.Sample(p, {p.name: p}, p.name), read_log, check_log)


def test_gpx(tmp_path: Path) -> None:
    mutate_files("gpx", ri.gpx(tmp_path), read_log, check_log)


def test_nmea(tmp_path: Path) -> None:
    mutate_files("nmea", ri.nmea(tmp_path), read_log, check_log)


def test_photo(tmp_path: Path) -> None:
    """The real Lund photo with phone EXIF; byte edits fall in its first 32 KiB (the headers;
    the image data is not parsed), truncations anywhere."""
    mutate_files("photo", ri.photo(tmp_path), read_photo_meta, check_photo, span=32 * 1024)


def test_calibration(tmp_path: Path) -> None:
    mutate_files("calibration", ri.calibration_file(tmp_path), read_calibration,
                 check_calibration)


def test_options(tmp_path: Path) -> None:
    mutate_files("options", ri.options_file(tmp_path), ri.read_options, check_options)


# ----------------------------------------------------------------------------- random bytes
RANDOM_INPUTS: dict[str, tuple[str, Callable[[Path], Any], Callable[[Any, str], None]]] = {
    # parser: (file name, reader, promise)
    "sensor log": ("log.csv", read_log, check_log),
    "Sensor Logger folder": ("Location.csv", lambda p: read_log(p.parent), check_log),
    "zip": ("log.zip", read_log, check_log),
    "photo": ("photo.jpg", read_photo_meta, check_photo),
    "calibration": ("calibration.toml", read_calibration, check_calibration),
    "options": ("fusemap.toml", ri.read_options, check_options),
}
#: a format's first bytes, so that random content gets past the format detection
PREFIXES = [b"", b"PK\x03\x04", b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00",
            b"time,seconds_elapsed,z,y,x\n", b'"Time (s)","X (m/s^2)"\n', b"# Fix,",
            b"<gpx>", b"$GPGGA,", b"[{", b"[fuse]\n"]


@pytest.mark.parametrize("parser", list(RANDOM_INPUTS))
def test_random_bytes(parser: str, tmp_path: Path) -> None:
    name, read, check = RANDOM_INPUTS[parser]
    folder = tmp_path / "in"
    folder.mkdir()
    path = folder / name
    outcomes: Counter[str] = Counter()

    @prop_settings("random-bytes")
    @given(prefix=st.sampled_from(PREFIXES), body=st.binary(max_size=2048))
    def prop(prefix: bytes, body: bytes) -> None:
        path.write_bytes(prefix + body)
        run_property(parser, lambda: read(path), check, str(folder), outcomes)

    prop()
    settle(f"random-bytes ({parser})", outcomes, need_both=False)
    assert outcomes["BadInputError"] > 0
